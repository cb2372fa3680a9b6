"""The sim mirror: the bridge's own SAPIEN scene, set from what perception sees.

Before each refinement the perceived bodies (in the robot's base frame) become the mirror's
initial condition, as the task's scene layout says (bridge.scenes): on the pushing tasks
the wall, which the mirror's scene holds at its nominal place, fixes where the robot's base
stands (`robot_base`, a translation: the mirror models a base that is off its place, not
one that is turned) and the cube goes where it was seen; on the drawer the cabinet goes
where it was seen, with the drawer's opening. The robot's joints are the robot's own
readings. The few-shot refinement (bridge.few_shot) then runs on that IC, and the
observation s of every batch comes from the same scene set to the state of that moment.

The constraint of a refining method is asked about poses in the scene's frame, so the
mirror shifts the base-frame poses by the perceived base (`BaseShiftedConstraint`); the
bridge's safety monitor uses the same shifted envelope.
"""
from __future__ import annotations

import numpy as np

from actors.skill_episode import scene_dim
from cbl_core.errors import CBLError

from .few_shot import FewShotConfig, FewShotRefiner
from .scenes import scene_for

# m: the kept skill must also succeed with the object (the cube, the cabinet) this far off
# its perceived place, along x and y (the twin's cube is perceived 5 mm off, median;
# docs/results.md).
PERCEPTION_MARGIN = 0.005


class BaseShiftedConstraint:
    """A pose constraint of the scene's frame, asked about base-frame poses of a robot whose
    base stands at `base` (x, y, z) in that frame."""

    def __init__(self, constraint, base=(0.0, 0.0, 0.0)):
        self.constraint, self.base = constraint, np.asarray(base, float).reshape(3)

    def _shift(self, poses) -> np.ndarray:
        P = np.array(poses, float, copy=True)
        P[..., :3] += self.base
        return P

    def passes(self, poses, reached=None, q=None) -> np.ndarray:
        # q, the joint targets, are the robot's own: they need no shift
        check = getattr(self.constraint, "passes", None)
        if check is None:
            return np.asarray(self.constraint(self._shift(poses)), bool)
        return np.asarray(check(self._shift(poses), None if reached is None else self._shift(reached), q=q), bool)

    def __call__(self, poses) -> bool:
        return bool(np.all(self.passes(poses)))

    def set_ic_obstacles(self, boxes) -> None:
        if hasattr(self.constraint, "set_ic_obstacles"):
            self.constraint.set_ic_obstacles(boxes)


class SimMirror:
    """The mirrored scene and the refinement that runs in it. `checkpoint` None with method
    "gmm": the GMM alone (no policy, nothing to refine). With `link` (a
    bridge.learner_link.LearnerLink) the refinement starts from the live run's newest agent,
    asked for again before every refinement, and publishes its rollouts to that run."""

    def __init__(self, task: str, checkpoint=None, method: str = "sac-gmm-hap",
                 config: FewShotConfig | None = None, junction_steps: int = 15, seed: int = 0, link=None):
        self.task, self.layout, self.link = task, scene_for(task), link
        self.refiner = FewShotRefiner(task, checkpoint, "sac-gmm" if method == "gmm" else method, config, seed,
                                      episode_overrides={"junction_steps": junction_steps},
                                      agent=None if link is None else link.newest_agent())
        if link is not None:
            self.refiner.on_rollout = link.publish_rollout
        self.method = "gmm" if method == "gmm" else self.refiner.method
        self.env = self.refiner.env
        self._constraint = self.env.constraint
        self.policy = None if self.method == "gmm" else self.refiner.starting_agent()
        self.base = np.zeros(3)

    @property
    def constraint(self):
        """The method's constraint on base-frame poses (None for the unconstrained methods)."""
        return None if self._constraint is None else BaseShiftedConstraint(self._constraint, self.base)

    # ------------------------------------------------------------------ the scene
    def scene_ic(self, bodies: dict, q, first: dict | None = None) -> dict:
        """The mirror's IC from perceived bodies ({role: 4x4 in the base frame}) and joints;
        `first`, the episode's first IC, keeps what stays fixed over an episode (the goal)."""
        missing = [r for r in ("obstacle", "object") if r not in bodies]
        if missing:
            raise CBLError(f"the mirror needs the {' and '.join(missing)} in view")
        ic = self.layout.scene_ic(bodies, q, first)
        self.base = np.asarray(ic.get("robot_base", (0.0, 0.0, 0.0)), float)
        self.env.constraint = self.constraint
        return ic

    def observe(self, ic: dict, batch: int = 0, theta_progress=None) -> np.ndarray:
        """s of the mirrored scene in the state `ic`, at `batch` of the skill with theta's
        change so far (ThetaRefinement.progress; where the policy's s holds the episode's
        progress, EpisodeConfig.progress_obs)."""
        obs, _ = self.env.reset(seed=0, options={"initial_condition": ic})
        if self.env.config.progress_obs:
            if theta_progress is None:
                theta_progress = np.zeros(self.env.action_space.shape)
            obs = np.concatenate([obs[:scene_dim(self.env.config)], self.env.progress_features(batch, theta_progress)]).astype(np.float32)
        return obs

    # ------------------------------------------------------------------ the refinement
    def refine(self, ic: dict, episodes: int) -> dict | None:
        """Few-shot refinement on the mirrored IC, from the starting policy every time (a new
        scene is a new IC); the refined policy is the one the batches then come from. A skill
        is kept when it succeeds on the IC and with the object PERCEPTION_MARGIN off it."""
        if self.method == "gmm" or episodes <= 0:
            return None
        if self.link is not None:
            self.refiner.set_start(self.link.newest_agent()["sac"])
        key = self.layout.object_key
        x, y = ic[key]
        variants = [{**ic, key: [x + dx * PERCEPTION_MARGIN, y + dy * PERCEPTION_MARGIN]}
                    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        result = self.refiner.run(0, episodes, initial_condition=ic, variants=variants)
        self.policy = self.refiner.agent
        return result

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.policy is None:
            return np.zeros(self.env.action_space.shape, np.float32)
        return self.policy.act(obs, deterministic=True)

    def close(self) -> None:
        self.refiner.close()
