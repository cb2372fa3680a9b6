"""The `cbl` command line: one module per command group, each holding its parsers and its
handlers; the work lives in the roles and studies they call.

| group | module |
|---|---|
| ur5 fk, ik, urdf | ur5.py |
| demos, render, replay | demos.py |
| train, eval, refine | train.py |
| learner, actors, router, status | roles.py |
| hap build, info, plot, coverage, audit, probe | hap.py |
| bench sim, gmr, hap, pipeline, robot | bench.py |
| experiment bootstrap, table1, table2, exploration | experiment.py |
| aruco detect, calibrate, board | aruco.py |
| bridge | bridge.py |
| chaos, soak | chaos.py |
| certs | certs.py |
| ursim | cbl/ursim/cli.py (the emulator starts without the rest of the CLI) |

Every failure the user can cause (bad values, missing or corrupt files) ends with one line
on stderr and a non-zero exit, never a traceback (set CBL_DEBUG=1 to see one).
"""
from __future__ import annotations

import argparse
import os
import sys

from cbl_core.errors import CBLError

from cbl.ursim.cli import add_ursim_parser

from . import args, aruco, bench, bridge, certs, chaos, demos, experiment, hap, roles, train, ur5

GROUPS = (ur5, demos, train, experiment, aruco, bridge, chaos, certs)  # in --help's order
LATER_GROUPS = (roles, hap, bench)


def build_parser() -> argparse.ArgumentParser:
    p = args.Parser(
        prog="cbl", description="Constrained Bootstrapped Learning: few-shot UR5 skill adaptation "
        "(GMM skill models refined by SAC, HAP-constrained exploration, Zenoh actor-learner).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=args.Parser)
    for group in GROUPS:
        group.add_parsers(sub)
    add_ursim_parser(sub, args)
    for group in LATER_GROUPS:
        group.add_parsers(sub)
    return p


def main(argv=None) -> int:
    parsed = build_parser().parse_args(argv)
    if parsed.command == "bench":
        # One thread per process, as in an actor: OpenMP threads of several processes fight over 2 cores.
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return parsed.func(parsed)
    except CBLError as e:
        print(f"cbl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cbl: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the promise is one line, never a traceback
        if os.environ.get("CBL_DEBUG"):
            raise
        print(f"cbl: error: {e.__class__.__name__}: {e} (set CBL_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
