"""`cbl hap ...`: build, inspect, plot, audit and probe a task's HAP roadmap (parsers and handlers)."""
from __future__ import annotations

import json

from cbl_core.errors import CBLError

from . import args as a


def add_parsers(sub) -> None:
    hap = sub.add_parser("hap", help="HAP roadmaps: build, inspect, plot, check coverage",
                         description="The Hausdorff approximation planner's task-space subspaces; the "
                         "largest one is the roadmap that constrains exploration.")
    hap_sub = hap.add_subparsers(dest="hap_command", metavar="SUBCOMMAND", required=True,
                                 parser_class=a.Parser)
    hb = hap_sub.add_parser("build", help="build (or take from the cache) a task's roadmap")
    hb.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    hb.add_argument("--out", required=True, help="output .npz")
    hb.add_argument("--resolution", type=a.finite_float, default=None, help="grid spacing in m (task default 0.04)")
    hb.add_argument("--epsilon", type=a.finite_float, default=1.0, help="max L-inf joint change between neighbours (rad)")
    hb.add_argument("--radius", type=a.finite_float, default=None, help="neighbour radius in the pose metric (m; default 1.5 x resolution)")
    hb.add_argument("--threshold", type=a.finite_float, default=None, help="constraint distance (m; default = resolution)")
    hb.add_argument("--roots", type=a.positive_int, default=3, help="random roots per subspace")
    hb.add_argument("--max-subspaces", type=a.positive_int, default=5)
    hb.add_argument("--seed", type=a.seed, default=0)
    hb.add_argument("--force", action="store_true", help="rebuild even if the cache holds it")
    hb.add_argument("--json", action="store_true")
    hb.set_defaults(func=cmd_hap_build)
    hi = hap_sub.add_parser("info", help="poses, subspaces, coverage, parameters of a roadmap")
    hi.add_argument("roadmap", help="roadmap .npz")
    hi.add_argument("--json", action="store_true")
    hi.set_defaults(func=cmd_hap_info)
    hp = hap_sub.add_parser("plot", help="3D picture of a roadmap coloured by subspace, with obstacles")
    hp.add_argument("roadmap", help="roadmap .npz")
    hp.add_argument("--out", required=True, help="output .png")
    hp.set_defaults(func=cmd_hap_plot)
    hc = hap_sub.add_parser("coverage", help="fraction of demonstration poses on the roadmap")
    hc.add_argument("--roadmap", required=True)
    hc.add_argument("--demos", required=True, help="trajectory .h5 or its directory")
    hc.add_argument("--json", action="store_true")
    hc.set_defaults(func=cmd_hap_coverage)
    ha = hap_sub.add_parser(
        "audit", help="does each constraint flag the batches that collide, and only those?",
        description="Runs refinement episodes with no constraint (every batch executes) under two "
        "explorations, uniform random delta theta and the learner's initial policy, and scores what "
        "the baseline and HAP constraints would have said before each batch: recall (colliding "
        "batches flagged), false_alarm (batches of successful episodes flagged), demo_flagged, "
        "base_flagged (the GMM's own trajectory) and allowed_poses.")
    ha.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    ha.add_argument("--episodes", type=a.positive_int, default=50, help="episodes per exploration (default 50)")
    ha.add_argument("--seed", type=a.seed, default=0, help="IC and exploration seed (default 0)")
    ha.add_argument("--roadmap", default=None, help="a roadmap .npz of the task (default: the cached one, built if needed)")
    ha.add_argument("--out", default=None, help="also write the audit with every batch's record to this .json")
    ha.add_argument("--settings", choices=a.SETTINGS, default="project",
                    help="the delta-theta scale the explorations act in: project (default) or paper (15 cm, 0.8 rad)")
    ha.add_argument("--json", action="store_true")
    ha.set_defaults(func=cmd_hap_audit)
    hq = hap_sub.add_parser(
        "probe", help="would an added obstacle give HAP something to do? (seconds, no roadmap, no simulator)",
        description="Tracks the skill's poses under uniform delta theta exploration with the analytic UR5 "
        "model, in the task's HAP scene plus the boxes given, and counts the batches the exact-pose baseline "
        "admits whose tracked arm collides or jumps (the audit's checks 2 and 3, estimated), with the "
        "clearance of the demonstrations and of the GMM from each obstacle. See actors/scene_probe.py.")
    hq.add_argument("--task", type=a.task, required=True, help=a.TASK_HELP)
    hq.add_argument("--add-box", action="append", metavar="CX,CY,CZ,HX,HY,HZ",
                    help="an obstacle box added to the scene: centre and half sizes in m, UR base frame (repeatable; "
                         "write --add-box=-0.1,... for a value that starts with a minus)")
    hq.add_argument("--episodes", type=a.positive_int, default=150, help="explored episodes (default 150)")
    hq.add_argument("--seed", type=a.seed, default=0, help="exploration seed (default 0)")
    hq.add_argument("--settings", choices=a.SETTINGS, default="paper",
                    help="the delta-theta scale explored: paper (default, 15 cm, 0.8 rad) or project")
    hq.add_argument("--json", action="store_true")
    hq.set_defaults(func=cmd_hap_probe)


class _StageBars:
    """One tqdm bar per build stage, fed by hap's progress callback."""

    def __init__(self, enabled: bool):
        self.enabled, self.bar, self.stage = enabled, None, None

    def __call__(self, stage: str, done: int, total: int):
        if not self.enabled:
            return
        from tqdm import tqdm

        if stage != self.stage:
            self.close()
            self.stage, self.bar = stage, tqdm(total=total, desc=stage, unit="step", leave=True)
        self.bar.total = max(self.bar.total, done)
        self.bar.n = done
        self.bar.refresh()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _hap_space_and_params(args):
    from dataclasses import replace

    from actors.hap_spaces import task_space
    from hap.build import HAPParams

    space = task_space(args.task)
    if args.resolution is not None:
        if args.resolution <= 0.005:
            raise CBLError(f"--resolution must be above 0.005 m, got {args.resolution}")
        space = replace(space, resolution=args.resolution)
    params = HAPParams(epsilon=args.epsilon, radius=args.radius, roots=args.roots,
                       max_subspaces=args.max_subspaces, threshold=args.threshold, seed=args.seed)
    return space, params


def cmd_hap_build(args) -> int:
    from hap.build import load_or_build

    out = args.out
    if not str(out).endswith(".npz"):
        raise CBLError(f"--out must end in .npz, got {out}")
    space, params = _hap_space_and_params(args)
    bars = _StageBars(not args.json)
    try:
        rm, cached = load_or_build(space, params, force=args.force, progress=bars)
    finally:
        bars.close()
    rm.save(out)
    info = dict(rm.info(), out=str(out), from_cache=cached)
    cov = info["coverage"][rm.roadmap_subspace]
    a.print_result(info, args.json, f"{rm.task}: {info['poses']} poses with valid IK of {info['grid_poses']}, "
           f"{info['subspaces']} subspaces, roadmap covers {cov['poses']} ({cov['fraction']:.1%}); "
           f"built in {info['build_time_s']} s{' (from cache)' if cached else ''} -> {out}")
    return 0


def cmd_hap_info(args) -> int:
    from hap.roadmap import Roadmap

    info = Roadmap.load(args.roadmap).info()
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"{info['task']}: {info['poses']} poses ({info['grid_poses']} in the grid), {info['edges']} edges, "
          f"eps {info['epsilon']} rad, radius {info['radius']} m, resolution {info['resolution']} m, "
          f"built in {info['build_time_s']} s")
    for k, c in info["coverage"].items():
        mark = "  <- roadmap" if k == info["roadmap_subspace"] else ""
        print(f"  subspace {k}: {c['poses']} poses ({c['fraction']:.1%}){mark}")
    print(f"  the roadmap holds {info['roadmap_fraction']:.1%} of the baseline poses; "
          f"{info['subspaces_over_5_percent']} subspace(s) hold over 5% each")
    return 0


def cmd_hap_plot(args) -> int:
    from hap.plot import plot_roadmap
    from hap.roadmap import Roadmap

    if not str(args.out).endswith(".png"):
        raise CBLError(f"--out must end in .png, got {args.out}")
    plot_roadmap(Roadmap.load(args.roadmap), args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_hap_coverage(args) -> int:
    from cbl.experiments.demo_coverage import demo_coverage
    from hap.roadmap import Roadmap

    res = demo_coverage(Roadmap.load(args.roadmap), args.demos)
    a.print_result(res, args.json, f"{res['task']}: {res['poses']} demonstration poses; within "
           f"{res['hap']['threshold']} m of the HAP roadmap: {res['hap']['fraction_within']:.1%} "
           f"(max {res['hap']['max_distance']:.3f}); of the baseline poses: "
           f"{res['baseline']['fraction_within']:.1%}")
    return 0


def cmd_hap_audit(args) -> int:
    from cbl.experiments.hap_audit import default_constraints, run_audit
    from cbl_core.atomic import atomic_write_text

    constraints = epsilon = None
    if args.roadmap is not None:
        from hap.roadmap import Roadmap

        rm = Roadmap.load(args.roadmap, task=args.task)
        constraints = default_constraints(rm)
        epsilon = float(rm.meta["params"]["epsilon"])
    res = run_audit(args.task, args.episodes, args.seed, constraints, epsilon, progress=not args.json,
                    settings=args.settings)
    if args.out:
        atomic_write_text(args.out, json.dumps(res, indent=1))
    res.pop("records")
    lines = [f"{res['task']}: {res['episodes']} episodes x {len(res['explorations'])} explorations, "
             f"{res['batches']} batches ({res['seconds']:.0f} s)"]
    for name, c in res["constraints"].items():
        def pct(x):
            return "n/a" if x is None else f"{x:.1%}"
        lines.append(f"  {name:14s} recall {pct(c['recall'])} of {c['colliding_batches']}, false alarms "
                     f"{pct(c['false_alarm'])} of {c['successful_batches']}, demos flagged "
                     f"{pct(c['demo_flagged'])}, base flagged {pct(c['base_flagged'])}, "
                     f"{c['allowed_poses']} allowed poses; admitted with an arm collision "
                     f"{pct(c['arm_collisions']['fraction'])}, disagrees with the baseline on "
                     f"{pct(c['disagree_with_baseline'])} (uniform exploration alone: "
                     f"{pct(c['by_exploration']['uniform']['arm_collisions']['fraction'])}, "
                     f"{pct(c['by_exploration']['uniform']['disagree_with_baseline'])})")
    a.print_result(res, args.json, "\n".join(lines))
    return 0


def cmd_hap_probe(args) -> int:
    from actors.scene_probe import parse_box, probe_scene

    extra = [parse_box(t, f"added_{i}") for i, t in enumerate(args.add_box or [])]
    res = probe_scene(args.task, extra, args.episodes, args.seed, args.settings)

    def pct(x):
        return "n/a" if x is None else f"{x:.1%}"
    lines = [f"{res['task']}: {res['batches']} batches of uniform exploration ({res['settings']} settings, "
             f"{res['seconds']:.0f} s), {res['admitted_batches']} admitted by the baseline",
             f"  of those, the tracked arm collides in {res['tracked_arm_collides']} and jumps more than "
             f"{res['epsilon']} rad in {res['tracked_jumps']}: {pct(res['bad_fraction_of_admitted'])} "
             f"(check 3), {pct(res['bad_fraction_of_all'])} of all batches (check 2, from above)",
             "  clearance of the demonstrations' arm / of the GMM's tracked trajectory, per obstacle (m):"]
    lines += [f"    {k:14s} {v:7.3f} / {res['gmm_clearance'][k]:7.3f}" for k, v in res["demo_clearance"].items()]
    a.print_result(res, args.json, "\n".join(lines))
    return 0
