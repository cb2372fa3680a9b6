"""Every bench's target in one table: what `cbl bench ...` prints "ok" or "MISSED" against
(each compared in one run, as a ratio where the machine's load would move an absolute)."""
TARGETS = {
    "sim": {"min_steps_per_s": 600, "min_ratio": 0.8},  # control steps/s, and x ManiSkill's own reference task
    "gmr": {"max_trajectory_200_us": 100},  # one 200-step trajectory, K <= 8
    "hap": {"min_query_poses_per_s": 100_000},  # constraint queries on one core
    "pipeline": {"min_actor_overhead_ratio": 0.95,  # an actor's steps/s over the bare environment's
                 "min_learner_over_sb3": 1.3},  # SAC updates/s over stable-baselines3's, same sizes
}
