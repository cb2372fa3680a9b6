"""One episode of a refinement env under a given policy: the rollout that training (the
actor), validation, evaluation and few-shot refinement share."""
from __future__ import annotations


# the running count (cbl_core.wire.EPISODE_COUNTS) each of run_episode's outcomes adds to
OUTCOME_COUNTS = (("successes", "success"), ("collisions", "collision"), ("arm_collisions", "arm_collision"),
                  ("violations", "violation"), ("branch_switches", "branch_switches"))


def count_episode(counts: dict, rollout: dict) -> None:
    """Add one rollout of `run_episode` to an actor's running counts (its episode too)."""
    counts["episodes"] += 1
    for k, n in OUTCOME_COUNTS:
        counts[k] += int(rollout[n])


def run_episode(env, seed: int, act, options: dict | None = None, on_step=None, stop=None) -> dict:
    """Roll `act(obs) -> action` out on the IC of `seed` (entries of `options` override it).
    `on_step(obs, action, reward, next_obs, done, info)` sees every step as it happens;
    `stop()`, where given, ends the episode early when it turns true.
    Returns the return, the outcome flags of the last step (`arm_collision`: the
    collision touched an arm link, not only the tool), the IK branch switches summed over
    the steps, and the transitions (obs, action, reward, next obs, done) with done =
    terminated."""
    obs, _ = env.reset(seed=seed, options=options)
    ret, done, info, transitions, switches = 0.0, False, {}, [], 0
    while not done and not (stop is not None and stop()):
        a = act(obs)
        nxt, r, term, trunc, info = env.step(a)
        transitions.append((obs, a, r, nxt, float(term)))
        if on_step is not None:
            on_step(obs, a, r, nxt, float(term), info)
        ret += r
        switches += int(info.get("branch_switches", 0))
        obs, done = nxt, term or trunc
    collision = bool(info.get("collision"))
    return {"return": ret, "success": bool(info.get("success")), "collision": collision,
            "arm_collision": collision and bool(info.get("collision_arm")),
            "violation": bool(info.get("violation")), "branch_switches": switches, "transitions": transitions}
