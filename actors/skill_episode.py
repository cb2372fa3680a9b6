"""The SAC-GMM episode of the paper (section IV-A) as a gymnasium environment.

    s = {x_o, x_g}  ->  policy  ->  a = delta theta  ->  GMR of f_(theta + delta theta)
      ->  poses of the next N control steps  ->  constraint check  ->  IK tracking
      ->  new s and the reward, for nu batches or until success, collision or violation.

`gym`'s view: observation s = [x_o, x_g] (TCP to obstacle, TCP to target, with
Gaussian noise of `obs_noise_std` in training), then, with `progress_obs` (every task's
default), the batch index and the accumulated delta theta: (6 + 1 + 7K,); action delta
theta in [-1, 1]^(7K) (cbl_core.refinement). One step of this env is one batch of N
control steps of the underlying ManiSkill task (tracking below). theta resets to the
base model at every reset. The constraint hook, if any, is asked about the batch's
predicted tool0 poses before they run (`passes(poses, reached)`, with the poses the arm
will reach tracking them, `pose_controller.predict_tracking`): the batch runs up to the
first pose it refuses, and the episode ends there with a violation (counted apart from
collisions); that pose and the rest are never executed. A hook with
`set_ic_obstacles` (hap.roadmap.PoseConstraint) is told at every reset where the IC put the
obstacles that move (the task's `ic_obstacles`).

Tracking: the batch's poses become joint targets through the closed-form IK, each the
solution nearest the previous one (`pose_controller.track_poses`, the choice the
`pd_ee_pose_ik` controller makes, in one vectorised IK call per batch), run with
`pd_joint_pos`. The noise on x_o and x_g comes from the env's own generator, seeded by
`reset(seed=...)`.

Reward (per batch, `reward="shaped"`, the default): the mean of ManiSkill's normalised
dense reward over the batch's control steps, plus `success_reward` on success, minus
`collision_penalty` or `violation_penalty`, minus `action_penalty * mean(a^2)` (it keeps
the refinement from wandering far from the demonstrations). `reward="sparse"`
drops the dense term.

Create it with `make_skill_env(task, model, constraint=..., config=...)`, or through gym:
`gym.make("CBL-CubePushSimple-v0", ...)` wrapped as
`SkillRefinementEnv(task, model, env=that_env)`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Callable

import gymnasium as gym
import numpy as np

from cbl_core import ur5_kinematics as kin
from cbl_core.names import CONSTRAINT_MODES, EXECUTIONS, SETTINGS, noise_seed
from cbl_core.refinement import SCENE_OBS_DIM, DeltaThetaConfig, ThetaRefinement
from cbl_core.skill_model import SkillModel

from .envs import make_env
from .pose_controller import predict_tracking, track_poses


@dataclass
class EpisodeConfig:
    batch_steps: int = 40  # N: control steps per decision
    batches: int = 3  # nu: decisions per episode
    obs_noise_std: float = 0.0  # m, on x_o and x_g
    reward: str = "shaped"  # or "sparse"
    success_reward: float = 5.0
    collision_penalty: float = 2.0
    violation_penalty: float = 2.0
    # times mean(a^2): a cost on every change the IC does not pay for, so the critic, not
    # only the actor's regulariser, keeps the refinement near the demonstrations
    action_penalty: float = 0.5
    # s also holds the episode's progress: the batch index over nu and the accumulated delta
    # theta (each entry over its bound), both times 0.1 to sit on the metre scale of x_o and
    # x_g. Without them the value of s depends on what s does not show. A stored config
    # from before this field trained without it (from_dict).
    progress_obs: bool = True
    # s also holds x_goal, the goal from the target (3), after x_o and x_g, with their noise:
    # for a task whose goal is not fixed relative to its target (the shelf push draws the
    # push's direction and distance apart from the cube's start), without it no s could
    # tell where to push. False for the other tasks: their goal lies a fixed offset away.
    goal_obs: bool = False
    # Control steps over which a batch eases from the skill before this decision's delta
    # theta to the skill after it (smoothstep in position and rotation); 0: the new skill
    # from the batch's first step. A real arm cannot jump where delta theta moves the
    # trajectory: the hardware bridge's mirror refines with the eased batches it executes.
    junction_steps: int = 0
    # Training samples its ICs over the task's ranges widened by the task's
    # `training_margin` (a cabinet placed, or a base standing, a little off the nominal
    # range must still be a trained-for IC: the bridge's twin puts the drawer's cabinet
    # 1.8 cm off its sampled place). Evaluation stays on the nominal ranges
    # (`evaluation_config`). False here so that checkpoints from before it load as trained.
    training_ics: bool = False
    # The constraint of the paper's constrained methods (sac-gmm-baseline-poses, sac-gmm-hap),
    # one of hap.roadmap.CONSTRAINT_MODES: "clearance", within the roadmap's threshold of an
    # allowed pose with the tool clear of the obstacles (this project's settings), or
    # "paper", the nearest grid pose allowed and nothing else. sac-gmm-hap-clearance always
    # checks the tool.
    constraint_mode: str = "clearance"
    # Whether evaluation, validation and refinement also run under the constraint. The
    # paper's constraint shapes exploration only (its settings: False).
    constrain_evaluation: bool = True
    # HAP's execution (issue 29): every method tracks each pose with the IK solution nearest
    # the arm's configuration; with this, HAP also refuses a pose tracked more than epsilon
    # from its roadmap's configuration there, i.e. outside the roadmap's IK branch
    # (hap.roadmap, `branch`). It needs the task to start in its roadmap's posture, as the
    # shelf does (TASK_DEFAULTS); the other tasks start in the agent's rest keyframe, the
    # other shoulder family, where it would refuse every demonstrated pose (docs/hap.md).
    hap_branch: bool = False
    # How the predicted poses become joint targets (cbl_core.names.EXECUTIONS): "nearest-ik",
    # each the IK solution nearest the arm's configuration, for every method; "roadmap",
    # HAP's methods take the solution nearest the roadmap's configuration at the roadmap
    # pose nearest each pose, the roadmap's IK branch, as the paper executes inside its
    # subspace (actors.methods attaches the roadmap, `SkillRefinementEnv.branch_reference`).
    execution: str = "nearest-ik"
    delta: DeltaThetaConfig = None

    def __post_init__(self):
        if self.delta is None:
            self.delta = DeltaThetaConfig()
        if isinstance(self.delta, dict):
            self.delta = DeltaThetaConfig(**self.delta)
        if self.reward not in ("shaped", "sparse"):
            raise ValueError(f"reward must be 'shaped' or 'sparse', got {self.reward!r}")
        if self.batch_steps < 1 or self.batches < 1:
            raise ValueError("batch_steps and batches must be at least 1")
        if not 0 <= self.junction_steps <= self.batch_steps:
            raise ValueError(f"junction_steps must be in [0, batch_steps], got {self.junction_steps}")
        if self.constraint_mode not in CONSTRAINT_MODES:
            raise ValueError(f"constraint_mode must be one of {CONSTRAINT_MODES}, got {self.constraint_mode!r}")
        if self.execution not in EXECUTIONS:
            raise ValueError(f"execution must be one of {EXECUTIONS}, got {self.execution!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["delta"] = self.delta.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EpisodeConfig":
        """A stored config (a run's `run_config`, a checkpoint); one without `progress_obs`
        dates from before it and trained without it."""
        return cls(**{"progress_obs": False, **d})


# Per task: N x nu covers the demonstrations' length (push 108 steps, drawer 126). Three
# decisions per episode (before progress_obs, nu = 6 and nu = 2 were less stable). The
# progress in s: without it the difficult push's final weights fell to 74% and 90% in two
# seeds that held 100% with it (docs/results.md measures it on every task).
TASK_DEFAULTS = {
    "CBL-DrawerPull-v0": EpisodeConfig(batch_steps=50, batches=3),
    "CBL-CubePushSimple-v0": EpisodeConfig(batch_steps=40, batches=3),
    "CBL-CubePushDifficult-v0": EpisodeConfig(batch_steps=40, batches=3),
    "CBL-CubePushShelf-v0": EpisodeConfig(batch_steps=40, batches=3, goal_obs=True,
                                          hap_branch=True),
}
TRAIN_NOISE = 0.005  # m: observation noise while training (paper section IV-A)

# The paper's settings (`--settings paper`, cbl_core.names.SETTINGS): exploration wide
# enough for unconstrained SAC-GMM to leave the demonstrated trajectory space, as the paper
# explains its collapse. Every mean may move 15 cm and 0.8 rad from the base model, a third
# of that per decision (nu = 3 decisions reach the bound) in x, y and rotation and 1 cm in
# height (at 5 cm the shelf's SAC-GMM never rose above the GMM's 10%; at 1 cm it reached
# 24% best and 34% final on 50 held-out ICs, docs/results.md), with no cost on the action; a
# violation or a collision ends the episode and costs only the reward it loses (the paper
# names no penalty for either; with a collision at -2 and a violation at 0, the baseline
# constraint's policy learned to end 95% of its episodes on a violation, docs/results.md);
# the constraint is the paper's and acts in training only. "project" is every default above.
PAPER_DELTA = DeltaThetaConfig(mean_scale="fixed", position_step=0.05, rotation_step=0.27,
                               position_bound=0.15, rotation_bound=0.8, position_step_z=0.01)
PAPER_EPISODE = {"action_penalty": 0.0, "violation_penalty": 0.0, "collision_penalty": 0.0,
                 "constraint_mode": "paper", "constrain_evaluation": False}


def default_config(task: str, training: bool = False, settings: str = "project") -> EpisodeConfig:
    """The task's episode settings under `settings` ("project" or "paper"), for training
    (observation noise, the widened IC ranges) or evaluation."""
    if settings not in SETTINGS:
        raise ValueError(f"settings must be one of {SETTINGS}, got {settings!r}")
    cfg = replace(TASK_DEFAULTS[task], delta=DeltaThetaConfig())
    if settings == "paper":
        cfg = replace(cfg, delta=replace(PAPER_DELTA), **PAPER_EPISODE)
    if training:
        cfg.obs_noise_std, cfg.training_ics = TRAIN_NOISE, True
    return cfg


def evaluation_config(config: EpisodeConfig) -> EpisodeConfig:
    """A training config as evaluation, validation and refinement run it: no observation
    noise, ICs from the task's nominal ranges."""
    return replace(config, obs_noise_std=0.0, training_ics=False)


def task_reset_options(config: EpisodeConfig, options: dict | None) -> dict | None:
    """The options of the task env's reset: `training_ics` asks the task for its widened
    ranges (an IC given in `options` is used as it is)."""
    if not config.training_ics:
        return options
    return {**(options or {}), "training_ics": True}


def scene_dim(config: EpisodeConfig) -> int:
    """The scene part of s: x_o and x_g, and x_goal with `goal_obs`."""
    return SCENE_OBS_DIM + (3 if config.goal_obs else 0)


def scene_obs(info: dict, config: EpisodeConfig) -> np.ndarray:
    """The scene part of s from the task's info, first env, before observation noise."""
    parts = [info["x_o"], info["x_g"]] + ([info["x_goal"]] if config.goal_obs else [])
    return np.concatenate([p[0].cpu().numpy() for p in parts]).astype(np.float64)


def observation_dim(config: EpisodeConfig, theta_dim: int) -> int:
    """|s|: the scene part, plus the batch index and theta's change with `progress_obs`."""
    return scene_dim(config) + (1 + theta_dim if config.progress_obs else 0)


Constraint = Callable[[np.ndarray], bool]


class SkillRefinementEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str, model: SkillModel, constraint: Constraint | None = None,
                 config: EpisodeConfig | None = None, env=None, render_mode=None):
        self.task = task
        self.model = model
        self.constraint = constraint
        self.config = config or default_config(task)
        # Observations come from evaluate()'s info (noise-free x_o, x_g); ManiSkill's own
        # observation is not needed, which saves a third of the step time.
        self.env = env or make_env(task, control_mode="pd_joint_pos", obs_mode="none",
                                   render_mode=render_mode)
        self._noise = np.random.default_rng(0)
        self.refinement = ThetaRefinement(model, self.config.delta)
        n = self.config.batch_steps * self.config.batches
        self._phases = np.linspace(0.0, 1.0, n)
        obs_dim = observation_dim(self.config, self.refinement.action_dim)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.refinement.action_dim,), np.float32)
        self.render_mode = render_mode
        # With execution "roadmap": the HAP roadmap's constraint with its configurations
        # (hap.roadmap.PoseConstraint), whose branch the joint targets follow.
        self.branch_reference = None

    # ------------------------------------------------------------------ helpers
    def _obs(self, info) -> np.ndarray:
        s = scene_obs(info, self.config)
        if self.config.obs_noise_std > 0:
            s = s + self._noise.normal(0.0, self.config.obs_noise_std, size=len(s))
        if self.config.progress_obs:
            s = np.concatenate([s, self.progress_features(self.batch, self.refinement.progress())])
        return s.astype(np.float32)

    def progress_features(self, batch: int, theta_progress: np.ndarray) -> np.ndarray:
        """The `progress_obs` part of s: the batch index over nu and theta's accumulated
        change (ThetaRefinement.progress), both times 0.1."""
        return np.concatenate([[0.1 * batch / self.config.batches], 0.1 * np.asarray(theta_progress, float)])

    def qpos(self) -> np.ndarray:
        """The arm's configuration now (radians)."""
        return self.env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def next_batch_poses(self, action) -> np.ndarray:
        """The poses the next batch would predict under `action`, as `step` would compute
        them; nothing changes (the constraint audit asks before each step)."""
        return self.junction_poses(self.batch, self.refinement.preview(action), self.refinement.theta)

    def branch_references(self, poses: np.ndarray) -> np.ndarray | None:
        """(N, 6) the roadmap's configuration at the roadmap pose nearest each pose, which
        execution "roadmap" tracks; None for nearest-IK tracking."""
        ref = self.branch_reference
        if self.config.execution != "roadmap" or ref is None:
            return None
        _, idx = ref.distance(poses)
        return ref.configurations[np.maximum(idx, 0)]

    def track(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(joint targets, reachable, reached tool0 poses) of a batch's poses from the arm's
        state now: the targets the controller will be given and where the arm will be at
        the end of each control step (free motion, `pose_controller.predict_tracking`)."""
        q = self.qpos()
        targets, reachable = track_poses(poses, q, self.branch_references(poses))
        return targets, reachable, kin.fk(predict_tracking(targets, q))

    def batch_poses(self, batch: int, theta: np.ndarray | None = None) -> np.ndarray:
        """tool0 poses (N, 6) the skill predicts for `batch` under theta."""
        n = self.config.batch_steps
        ph = self._phases[batch * n:(batch + 1) * n]
        return self.model.to_poses(self.model.regress(ph, self.refinement.theta if theta is None else theta))

    # ------------------------------------------------------------------ gym API
    def junction_poses(self, batch: int, theta: np.ndarray, theta_before: np.ndarray) -> np.ndarray:
        """The batch's poses under theta, eased over `junction_steps` from those under
        theta_before (where the arm is heading when the decision comes)."""
        new = self.batch_poses(batch, theta)
        j = min(self.config.junction_steps, len(new))
        if j == 0:
            return new
        old = self.batch_poses(batch, theta_before)[:j]
        t = np.arange(1, j + 1) / j
        new[:j] = kin.interpolate_poses(old, new[:j], t * t * (3.0 - 2.0 * t))
        return new

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._noise = np.random.default_rng(noise_seed(seed))
        _, info = self.env.reset(seed=seed, options=task_reset_options(self.config, options))
        if hasattr(self.constraint, "set_ic_obstacles"):
            self.constraint.set_ic_obstacles(self.env.unwrapped.ic_obstacles())
        self.refinement.reset()
        self.batch = 0
        self._last = self._obs(info)
        return self._last.copy(), {"theta": self.refinement.theta.copy()}

    def _pose_verdicts(self, poses: np.ndarray, reached: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(N,) does each predicted pose pass the constraint? A hook with
        `passes(poses, reached, q)` answers per pose (q: the joint targets the controller
        will track them with); a plain callable for the whole batch."""
        passes = getattr(self.constraint, "passes", None)
        if passes is not None:
            return np.asarray(passes(poses, reached, q=targets), bool).reshape(len(poses))
        return np.full(len(poses), bool(self.constraint(poses)))

    def step(self, action):
        cfg = self.config
        theta_before = self.refinement.theta.copy()
        self.refinement.apply(action)
        poses = self.junction_poses(self.batch, self.refinement.theta, theta_before)
        info = {"success": False, "collision": False, "violation": False, "batch": self.batch,
                "steps": 0, "collision_arm": False, "branch_switches": 0}
        # The constraint is asked about every pose before the batch runs (paper section
        # IV-B: each pose predicted at time step t, before continuing). The batch runs up
        # to the first pose that fails, which never becomes a target: the episode ends
        # there as a violation. What it says of poses after a success or a collision
        # does not matter: they never run.
        if self.constraint is None:  # the reached poses only matter to a constraint
            targets, reachable = track_poses(poses, self.qpos(), self.branch_references(poses))
            ok = None
        else:
            targets, reachable, reached = self.track(poses)
            ok = self._pose_verdicts(poses, reached, targets)
        allowed = len(poses) if ok is None or ok.all() else int(np.argmin(ok))
        dense = []
        if allowed:
            info["unreachable"] = int((~reachable[:allowed]).sum())
            # the IK branch of the arm now and of each target, for the switches of those executed
            branches = kin.branch_of(np.vstack([self.qpos(), targets[:allowed]]))
            for q in targets[:allowed]:
                _, r, _, _, ms_info = self.env.step(q.astype(np.float32))
                info["steps"] += 1
                dense.append(float(r))
                if bool(ms_info["collision"]) or bool(ms_info["success"]):
                    break
            info["branch_switches"] = int(np.count_nonzero(np.diff(branches[:info["steps"] + 1])))
            info["success"] = bool(ms_info["success"])
            info["collision"] = bool(ms_info["collision"])
            info["collision_arm"] = bool(ms_info["collision_arm"])
        info["violation"] = allowed < len(poses) and not (info["success"] or info["collision"])
        self.batch += 1
        if allowed:
            self._last = self._obs(ms_info)
        reward = float(np.mean(dense)) if (cfg.reward == "shaped" and dense) else 0.0
        reward -= cfg.action_penalty * float(np.mean(np.square(np.clip(action, -1, 1))))
        reward += cfg.success_reward * info["success"] - cfg.collision_penalty * info["collision"]
        reward -= cfg.violation_penalty * info["violation"]
        # The skill's last batch is a terminal state of this MDP, not a time limit: the
        # paper's objective (eq. 2) sums over the nu batches only, and after the last one
        # the trajectory is over. Marked as a truncation, SAC would bootstrap past it, and an
        # episode that merely ran out would be worth about r / (1 - gamma) = 100 x its dense
        # reward, more than a success: measured so, the policy learned to park the tool away
        # from the cube and avoid every termination.
        terminated = (info["success"] or info["collision"] or info["violation"]
                      or self.batch >= cfg.batches)
        return self._last.copy(), reward, terminated, False, info

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


def make_skill_env(task: str, model: SkillModel, constraint: Constraint | None = None,
                   config: EpisodeConfig | None = None, render_mode=None) -> SkillRefinementEnv:
    return SkillRefinementEnv(task, model, constraint, config, render_mode=render_mode)
