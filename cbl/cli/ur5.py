"""`cbl ur5 fk|ik|urdf`: the UR5's closed-form kinematics and its generated model."""
from __future__ import annotations

import json

from cbl_core.errors import CBLError

from . import args as a


def add_parsers(sub) -> None:
    ur5 = sub.add_parser("ur5", help="UR5 closed-form kinematics and model",
                         description="UR5 kinematics in the UR controller's base frame, tool flange "
                         "(tool0), metres and axis-angle radians.")
    ur5_sub = ur5.add_subparsers(dest="ur5_command", metavar="SUBCOMMAND", required=True, parser_class=a.Parser)
    fk = ur5_sub.add_parser("fk", help="forward kinematics: joint angles -> tool0 pose")
    fk.add_argument("--q", nargs=6, type=a.finite_float, required=True, metavar="Q",
                    help="six joint angles in radians (shoulder pan .. wrist 3)")
    fk.add_argument("--json", action="store_true", help='print {"pose": [x, y, z, rx, ry, rz]}')
    fk.set_defaults(func=cmd_ur5_fk)
    ik = ur5_sub.add_parser("ik", help="inverse kinematics: tool0 pose -> up to 8 solutions")
    ik.add_argument("--pose", nargs=6, type=a.finite_float, required=True,
                    metavar=("X", "Y", "Z", "RX", "RY", "RZ"), help="tool0 pose: metres and axis-angle")
    ik.add_argument("--json", action="store_true",
                    help='print {"solutions": [[q1..q6], ...]} (only those inside the joint limits)')
    ik.set_defaults(func=cmd_ur5_ik)
    urdf = ur5_sub.add_parser("urdf", help="write the generated UR5 + pusher URDF")
    urdf.add_argument("--out", required=True, help="output .urdf path")
    urdf.set_defaults(func=cmd_ur5_urdf)


def cmd_ur5_fk(args) -> int:
    import numpy as np
    from cbl_core import ur5_kinematics as kin

    q = np.asarray(args.q, float)
    lo, hi = kin.JOINT_LOWER, kin.JOINT_UPPER
    if np.any(q < lo) or np.any(q > hi):
        raise CBLError(f"--q outside the joint limits (elbow +-pi, others +-2pi): {args.q}")
    pose = kin.fk(q).tolist()
    a.print_result({"pose": pose}, args.json, "tool0 pose [x y z rx ry rz] (m, axis-angle rad): "
                   + " ".join(f"{v:.6f}" for v in pose))
    return 0


def cmd_ur5_ik(args) -> int:
    from cbl_core import ur5_kinematics as kin

    sols = kin.ik_solutions(args.pose)
    result = {"solutions": [s.tolist() for s in sols]}
    if args.json:
        print(json.dumps(result))
    else:
        if not sols:
            print("unreachable: no IK solution inside the joint limits")
        for s in sols:
            print(" ".join(f"{v:+.6f}" for v in s))
    return 0


def cmd_ur5_urdf(args) -> int:
    from cbl_core import ur5_model
    from cbl_core.atomic import atomic_write_text

    atomic_write_text(args.out, ur5_model.urdf_text())
    print(f"wrote {args.out}")
    return 0
