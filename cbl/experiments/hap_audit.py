"""`cbl hap audit`: does each pose constraint catch the batches that would fail, and only
those?

The audit runs refinement episodes with no constraint at all, so every batch executes,
under two explorations:
- `uniform`: delta theta uniform in [-1, 1] at every decision, the widest there is;
- `initial`: the learner's own policy before any update (zero mean, SAC-GMM's initial
  std), i.e. the exploration training starts with.
Before each batch runs it asks every constraint what it would have said about each of
the batch's predicted poses, and the poses the arm will reach tracking them, as the skill
episode asks it (`SkillRefinementEnv.track`). After the batch it records the outcome: `collision` (the
episode's collision latched during this batch), `success` (the batch belongs to an
episode that succeeded) or `neither`. A constraint `flagged` the batch when it refused a
pose the batch went on to execute: the skill episode runs a batch up to the first refused
pose (`SkillRefinementEnv.step`), so that is when the constraint would have stopped it,
before the collision or the success. `whole_batch` scores the verdict on every predicted
pose instead, also those after a success or a collision that never ran.

Scores, per constraint:
- `recall`: flagged colliding batches / colliding batches;
- `false_alarm`: flagged batches of successful episodes / batches of successful episodes;
- `demo_flagged`: demonstration poses flagged, each against its own IC's obstacles;
- `base_flagged`: poses of the GMM's own trajectory f_theta flagged in the static scene
  the roadmap was built for (f_theta does not depend on the IC); `base_flagged_on_ics`
  the same against each audit IC's obstacles as well, where the GMM itself may collide;
- `allowed_poses`: the size of the constraint's pose set.

HAP against the baseline (where the paper says they differ): the baseline admits a pose
if any IK branch is valid; the tracking controller follows the branch continuing from the
current configuration. Each batch therefore also records whether the tracked joint
targets (`pose_controller.track_poses`, the controller's own choice) collide in the
analytic model or jump (a joint step above HAP's epsilon between two control steps), and
the audit counts how many admitted batches each constraint lets through that way:
`arm_collisions` counts those whose arm links (the tool left out) collide, and
`disagree_with_baseline` is the fraction of batches on which a constraint's verdict
differs from the baseline's of the same mode. Both are given over every batch and, in
`by_exploration`, over each exploration's own: the initial policy hardly leaves the
demonstrations, so the pooled figures are about half the uniform exploration's.

The default constraints are the roadmap's `baseline` and `hap` in both modes
(`hap.roadmap.CONSTRAINT_MODES`): this project's, with the tool check, under those names,
and the paper's as `baseline-paper` and `hap-paper`; and `hap-paper-branch`, the paper's
HAP that also holds the tracked configuration to the roadmap's (`Roadmap.constraint(branch=
True)`), compared with `baseline-paper`. Each is asked with the batch's joint targets, and
the demonstrations with their recorded joint paths; `base_flagged` asks about poses alone,
so the branch check does not apply to it.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from cbl_core.errors import CBLError
from cbl_core.names import MAX_SEED
from cbl_core.ur5_collision import UR5CollisionModel, tool_clearance
from cbl_core.ur5_model import CAPSULES, TOOL_LINK

from actors.envs import check_seed, check_task
from actors.skill_episode import SkillRefinementEnv, default_config
from actors.skills import base_skill_model, demos_dir

EXPLORATIONS = ("uniform", "initial")
OUTCOMES = ("collision", "success", "neither")
AUDIT_ICS = 90_000_000  # + 1_019 x seed + i: the audit's own ICs (cbl_core.names' streams)


def audit_ic_seed(seed: int, i: int) -> int:
    return (AUDIT_ICS + 1_019 * int(seed) + int(i)) % (MAX_SEED + 1)


@dataclass
class BatchRecord:
    exploration: str
    episode: int
    batch: int
    outcome: str  # one of OUTCOMES
    flagged: dict  # constraint name -> it refused a pose the batch executed (module docstring)
    flagged_whole: dict  # constraint name -> it refused some predicted pose
    steps: int  # control steps the batch executed
    tool_clearance: float | None  # m: the tool's smallest clearance over the executed poses (None: > 10 cm)
    reached_clearance: float | None  # the same at the poses the arm was predicted to reach
    tracked_collides: bool  # the controller's joint targets collide in the analytic model
    tracked_arm_collides: bool  # the same for the arm without the tool (or with itself)
    tracked_jump: float  # rad: the largest joint step between consecutive targets


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None  # JSON has no infinity


def score(batches: list, name: str, whole_batch: bool = False) -> dict:
    """recall and false_alarm of constraint `name` over audit batches (module docstring);
    None where there is nothing to score (no colliding, or no successful, batch)."""
    def rate(rows):
        flags = [(b.flagged_whole if whole_batch else b.flagged)[name] for b in rows]
        return float(np.mean(flags)) if rows else None

    colliding = [b for b in batches if b.outcome == "collision"]
    successful = [b for b in batches if b.outcome == "success"]
    return {"recall": rate(colliding), "false_alarm": rate(successful),
            "colliding_batches": len(colliding), "successful_batches": len(successful)}


def tracked_bad(batches: list, name: str, epsilon: float) -> dict:
    """Of the batches constraint `name` admits, those whose tracked targets collide in
    the model or jump by more than epsilon: what a branch-aware constraint could exclude."""
    admitted = [b for b in batches if not b.flagged[name]]
    bad = [b for b in admitted if b.tracked_arm_collides or b.tracked_jump > epsilon]
    return {"admitted_batches": len(admitted), "tracked_arm_collides_or_jumps": len(bad),
            "tracked_arm_collides": sum(b.tracked_arm_collides for b in admitted),
            "tracked_jumps": sum(b.tracked_jump > epsilon for b in admitted),
            "tracked_collides_tool_included": sum(b.tracked_collides for b in admitted),
            "fraction": float(len(bad) / len(admitted)) if admitted else None}


def arm_collisions(batches: list, name: str) -> dict:
    """Of the batches constraint `name` admits, those whose tracked joint targets put an arm
    link (not the tool) into an obstacle or into the arm itself, in the analytic model."""
    admitted = [b for b in batches if not b.flagged[name]]
    n = sum(b.tracked_arm_collides for b in admitted)
    return {"admitted_batches": len(admitted), "batches": n,
            "fraction": float(n / len(admitted)) if admitted else None}


def disagree_with_baseline(batches: list, name: str, baseline: str) -> float | None:
    """The fraction of batches on which `name` and `baseline` differ in whether they would
    have stopped the batch (None: no batches)."""
    if not batches:
        return None
    return float(np.mean([b.flagged[name] != b.flagged[baseline] for b in batches]))


def default_constraints(roadmap) -> dict:
    """name -> PoseConstraint: the roadmap's baseline and HAP, this project's mode and the
    paper's, and the paper's HAP holding the arm to the roadmap's configurations."""
    out = {k: roadmap.constraint(k) for k in ("baseline", "hap")}
    out.update({f"{k}-paper": roadmap.constraint(k, mode="paper") for k in ("baseline", "hap")})
    out["hap-paper-branch"] = roadmap.constraint("hap", mode="paper", branch=True)
    return out


def _baseline_of(name: str, names) -> str | None:
    """The baseline of the same mode as constraint `name` (None where the audit has none)."""
    other = name.replace("hap", "baseline", 1).removesuffix("-branch")
    return other if other in names else None


def _demo_poses_flagged(task: str, constraints: dict, env) -> dict:
    """Fraction of the cached demonstrations' tool0 poses each constraint flags, each
    demonstration against the obstacles of its own IC."""
    from actors.demo_recording import load_demos

    _, demos = load_demos(demos_dir(task))
    flagged = {name: 0 for name in constraints}
    total = 0
    for d in demos:
        env.env.reset(seed=d.seed)
        boxes = env.env.unwrapped.ic_obstacles()
        for name, c in constraints.items():
            c.set_ic_obstacles(boxes)
            flagged[name] += int(np.sum(~c.passes(d.tool0_poses, q=d.qpos)))
        total += len(d.tool0_poses)
    return {name: flagged[name] / total for name in constraints}


def _explore(exploration: str, env, seed: int):
    """act(obs) for an exploration, seeded."""
    act_dim = env.action_space.shape[0]
    if exploration == "uniform":
        rng = np.random.default_rng(seed)
        return lambda obs: rng.uniform(-1.0, 1.0, act_dim)
    import torch

    from cbl_core.policy import TanhGaussianPolicy
    from learner.configs import SAC_GMM

    torch.manual_seed(seed)
    policy = TanhGaussianPolicy(env.observation_space.shape[0], act_dim, SAC_GMM.hidden,
                                SAC_GMM.input_scale, SAC_GMM.init_std)
    return lambda obs: policy.act(obs, deterministic=False)


def run_audit(task: str, episodes: int, seed: int, constraints: dict | None = None,
              epsilon: float | None = None, progress: bool = False, settings: str = "project") -> dict:
    """The audit of `constraints` (name -> PoseConstraint; default: `default_constraints`)
    over `episodes` episodes per exploration, in the delta-theta scale of `settings`
    (cbl_core.names.SETTINGS: the paper's lets uniform exploration leave the demonstrations)."""
    from tqdm import tqdm

    check_task(task), check_seed(seed)
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    t0 = time.perf_counter()
    if constraints is None or epsilon is None:
        from hap.build import load_or_build

        from actors.hap_spaces import task_space

        roadmap, _ = load_or_build(task_space(task))
        constraints = constraints or default_constraints(roadmap)
        epsilon = float(roadmap.meta["params"]["epsilon"]) if epsilon is None else epsilon
    model = base_skill_model(task, progress=progress)
    cfg = default_config(task, settings=settings)
    env = SkillRefinementEnv(task, model, None, cfg)  # no constraint: every batch runs
    collision_model = UR5CollisionModel()
    arm_model = UR5CollisionModel([c for c in CAPSULES if c.link != TOOL_LINK])
    static = next(iter(constraints.values())).static_obstacles
    batches: list[BatchRecord] = []
    base_flagged = {name: [] for name in constraints}
    base = np.concatenate([env.batch_poses(b, env.refinement.base) for b in range(cfg.batches)])
    base_static = {}
    for name, c in constraints.items():
        c.set_ic_obstacles([])
        base_static[name] = float(np.mean(~c.passes(base)))
    bar = tqdm(total=episodes * len(EXPLORATIONS), desc=f"audit {task}", disable=not progress)
    for e_i, exploration in enumerate(EXPLORATIONS):
        act = _explore(exploration, env, seed * 7 + e_i)
        for ep in range(episodes):
            obs, _ = env.reset(seed=audit_ic_seed(seed, ep))
            boxes = env.env.unwrapped.ic_obstacles()
            for c in constraints.values():
                c.set_ic_obstacles(boxes)
            if e_i == 0:  # the base trajectory on this IC, once
                for name, c in constraints.items():
                    base_flagged[name].append(np.mean(~c.passes(base)))
            rows, done, info = [], False, {}
            while not done:
                q_now = env.qpos()
                a = act(obs)
                poses = env.next_batch_poses(a)
                targets, _, reached = env.track(poses)  # what env.step will ask its constraint
                refused = {name: np.flatnonzero(~c.passes(poses, reached, q=targets))
                           for name, c in constraints.items()}
                obs, _, term, trunc, info = env.step(a)
                done = term or trunc
                n = info["steps"]
                robot = collision_model.in_collision(targets[:n], static + boxes)
                arm = arm_model.in_collision(targets[:n], static + boxes)
                rows.append(BatchRecord(
                    exploration, ep, len(rows), "collision" if info["collision"] else "neither",
                    {k: bool(len(i) and i[0] < n) for k, i in refused.items()},
                    {k: bool(len(i)) for k, i in refused.items()}, n,
                    _finite_or_none(tool_clearance(poses[:n], static + boxes).min(initial=np.inf)),
                    _finite_or_none(tool_clearance(reached[:n], static + boxes).min(initial=np.inf)), bool(robot.any()),
                    bool(arm.any()),
                    float(np.abs(np.diff(np.vstack([q_now, targets[:n]]), axis=0)).max())))
            if info.get("success"):
                for r in rows:
                    r.outcome = "success"
            batches += rows
            bar.update(1)
    bar.close()
    demo = _demo_poses_flagged(task, constraints, env)
    env.close()
    out = {"task": task, "episodes": episodes, "seed": seed, "settings": settings, "explorations": list(EXPLORATIONS),
           "batches": len(batches), "epsilon": epsilon, "constraints": {}}
    for name, c in constraints.items():
        base_name = _baseline_of(name, constraints)

        def checks(rows):
            # the figures of checks 2 and 3 over `rows`: the whole audit, or one exploration's batches
            return {"arm_collisions": arm_collisions(rows, name), "tracked": tracked_bad(rows, name, epsilon),
                    "disagree_with_baseline": (disagree_with_baseline(rows, name, base_name)
                                               if base_name is not None else None)}

        entry = score(batches, name)
        entry.update(whole_batch=score(batches, name, whole_batch=True), demo_flagged=demo[name],
                     base_flagged=base_static[name], base_flagged_on_ics=float(np.mean(base_flagged[name])),
                     allowed_poses=int(len(c.allowed)), threshold=c.threshold, tool_margin=c.tool_margin,
                     by_exploration={x: dict(score(rows, name), **checks(rows))
                                     for x in EXPLORATIONS
                                     for rows in [[b for b in batches if b.exploration == x]]},
                     mode=getattr(c, "mode", None), **checks(batches))
        out["constraints"][name] = entry
    out["outcomes"] = {x: {o: sum(b.outcome == o for b in batches if b.exploration == x) for o in OUTCOMES}
                       for x in EXPLORATIONS}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["records"] = [asdict(b) for b in batches]
    return out
