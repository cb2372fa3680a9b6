"""`cbl ursim`: run the UR controller emulator until SIGINT/SIGTERM (parser and handler).

`python -m cbl.ursim.cli ...` runs the same command without the rest of the `cbl` CLI; the
tests start it so, in a child process, because ur-rtde's pybind11 calls hold the GIL while
they block (a client's constructor would starve an emulator in its own process).
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from cbl_core.errors import CBLError

START_JOINTS = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]  # rad: the arm upright, tool pointing down
# Pictures/s of the scene's camera. The bridge looks at 10 Hz; every picture is rendered on
# this host's CPU and its state taken under the plant's lock, which the servo period waits on.
CAMERA_FPS = 15.0

DESCRIPTION = """\
Runs an emulated UR controller that the genuine ur-rtde client (RTDEReceiveInterface,
RTDEControlInterface, DashboardClient) drives, on --host only (a loopback address such as
127.0.0.2 lets several run side by side). Ports: RTDE 30004 (the binary protocol,
protocol version 2, output recipes up to the model's frequency), dashboard 29999, script
30003 (ur-rtde's control script is recognised and emulated; other URScript is ignored);
with --task, the camera 30100 (raw BGR frames with their capture times, for
`cbl bridge --camera ursim`).
Models: ur5 (CB-series, 125 Hz, controller 3.15.8, UR5 kinematics) and ur5e (e-Series,
500 Hz, controller 5.11.0, UR5e kinematics). servoJ/servoL: a first-order lookahead
smoother (tau = lookahead_time) and a tracker of bandwidth `gain`, clipped to 3.14 rad/s.
Faults, injected through the dashboard port (emulator-only commands, not on a real UR):
  ursim protective-stop         protective stop (the program ends; unlock, then reupload)
  ursim safeguard-stop on|off   safeguard stop (the program pauses; off resumes it)
  ursim estop on|off            robot emergency stop (then power on, brake release)
  ursim freeze-rtde SECONDS     RTDE output packages stop for SECONDS, connections kept
  ursim drop-program            the running program ends
  ursim reset SEED              the plant's scene to IC SEED (with --task), JSON answer
  ursim scene                   the plant's scene status as JSON
  ursim stats                   JSON: periods, overruns, largest TCP step per period (mm),
                                servo commands, watchdog expiries, program state
An arm contact of the plant (--task) is a protective stop; the RTDE watchdog
(setWatchdog) stops the program when the client goes quiet. docs/ursim.md has the rest."""


def _tcp_offset(text: str) -> list:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z,RX,RY,RZ, got {text!r}") from None
    if len(values) != 6:
        raise argparse.ArgumentTypeError(f"expected 6 comma-separated numbers (X,Y,Z,RX,RY,RZ), got {len(values)}")
    return values


def _host(text: str) -> str:
    import ipaddress
    try:
        ipaddress.IPv4Address(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an IPv4 address such as 127.0.0.1, got {text!r}") from None
    return text


def add_ursim_parser(sub, t) -> None:
    p = sub.add_parser("ursim", help="a UR controller emulator the genuine ur-rtde client drives",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p, t)
    p.set_defaults(func=cmd_ursim)


def _add_arguments(p, t) -> None:
    p.add_argument("--host", type=_host, default="127.0.0.1", help="the address every port binds (default 127.0.0.1)")
    p.add_argument("--model", choices=("ur5", "ur5e"), default="ur5", help="ur5 (CB-series, 125 Hz; default) or ur5e (e-Series, 500 Hz)")
    p.add_argument("--task", type=t.task, default=None,
                   help="the plant: the task's twin scene (cbl.ursim.twin_plant); default a kinematic arm at the start joints")
    p.add_argument("--discrepancy", choices=("table2", "none"), default="table2", help="the twin's discrepancies (with --task)")
    p.add_argument("--seed", type=t.seed, default=0, help="the twin's IC stream (with --task; default 0)")
    p.add_argument("--camera-port", type=t.positive_int, default=30100,
                   help="with --task: the port of the scene's camera (rendered in a child process; default 30100), "
                   "which `cbl bridge --camera ursim` reads")
    p.add_argument("--tcp-offset", type=_tcp_offset, default=None, metavar="X,Y,Z,RX,RY,RZ",
                   help="the TCP offset (m, rad) getTCPOffset reports and poses include (default 0)")
    p.add_argument("--json", action="store_true", help="print the ready line and the final stats as JSON")


def _plant(args, frequency: float):
    if args.task is None:
        from .plant import KinematicPlant
        return KinematicPlant(START_JOINTS)
    try:
        from .twin_plant import TwinPlant
    except ImportError as e:
        raise CBLError(f"--task needs cbl.ursim.twin_plant.TwinPlant, which is not available ({e})") from None
    return TwinPlant(args.task, args.discrepancy, args.seed, frequency)


def cmd_ursim(args) -> int:
    from .kinematics import MODELS
    from .server import URSim

    model = MODELS[args.model]
    plant = _plant(args, model.frequency)
    camera = None
    try:
        if args.task is not None:
            from .camera_server import TwinCameraProcess
            camera = TwinCameraProcess(plant, host=args.host, port=args.camera_port, fps=CAMERA_FPS)
        sim = URSim(plant, host=args.host, model=args.model, tcp_offset=args.tcp_offset)
    except OSError as e:
        if camera is not None:
            camera.close()
        plant.close()
        raise CBLError(f"cannot bind {args.host}: {e.strerror or e}") from None
    except BaseException:
        if camera is not None:
            camera.close()
        plant.close()
        raise
    from cbl_core.realtime import freeze_heap

    freeze_heap()
    done = threading.Event()
    previous = {s: signal.signal(s, lambda *_: done.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ports = sim.ports
        if args.json:
            print(json.dumps({"ready": True, "model": model.name, "series": model.series, "frequency": model.frequency,
                              "host": args.host, "ports": {**ports, **({"camera": camera.port} if camera else {})}}),
                  flush=True)
        else:
            print(f"ursim {model.name} ({model.series}, {model.frequency:g} Hz) on {args.host}: RTDE {ports['rtde']}, "
                  f"dashboard {ports['dashboard']}, script {ports['script']}"
                  + (f", camera {camera.port}" if camera else ""), flush=True)
        while not done.wait(0.2):
            pass
    finally:
        stats = sim.stats()
        if camera is not None:
            stats["camera"] = camera.stats()
        sim.close()
        if camera is not None:
            camera.close()
        plant.close()
        for s, h in previous.items():
            signal.signal(s, h)
    print(json.dumps(stats, sort_keys=True) if args.json else
          f"ursim stopped: {stats['periods']} periods, {stats['overruns']} overruns", flush=True)
    return 0


def main(argv=None) -> int:
    from ..cli import args as arg_types

    p = argparse.ArgumentParser(prog="cbl ursim", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p, arg_types)
    args = p.parse_args(argv)
    try:
        return cmd_ursim(args)
    except CBLError as e:
        print(f"cbl: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
