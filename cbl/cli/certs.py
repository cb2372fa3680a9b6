"""`cbl certs`: a run's certificate authority, certificates per role or per process, and
mutual-TLS Zenoh profiles with generated access control (cbl/certs.py; docs/security.md)."""
from __future__ import annotations

import json
from pathlib import Path

from cbl_core.errors import CBLError

from . import args as a


def add_parsers(sub) -> None:
    ce = sub.add_parser(
        "certs", help="a run's CA, per-role certificates and mutual-TLS Zenoh profiles",
        description="Writes into DIR the run's certificate authority (ca.pem, ca-key.pem), a certificate and "
        "key per identity (<name>.pem, <name>-key.pem) and ready Zenoh profiles DIR/zenoh/<name>.json5: the "
        "router's with mutual TLS and access-control rules generated for these identities (docs/security.md), "
        "and one client profile per identity. The router, the learner and the observer (cbl status) get one "
        "each (common name cbl-<role>). With --actors N every actor process gets its own (actor-<i>, common "
        "name cbl-actor-<i>), which may speak only as actor<i> and its restarts: give cbl actors one "
        "--zenoh-config per actor. Without it, one shared actor certificate speaks for any actor id. "
        "--bridges M does the same for bridges (bridge-<j>, id bridge<j>). Start the router with "
        "cbl router --zenoh-config DIR/zenoh/router.json5. Refuses a DIR that already holds a CA.")
    ce.add_argument("--out", required=True, help="directory for the PEM files and profiles")
    ce.add_argument("--host", action="append", default=None,
                    help="a name or address the router is reached at (repeatable; default localhost and 127.0.0.1)")
    ce.add_argument("--listen", default="tls/localhost:7447", help="the router's endpoint (default tls/localhost:7447)")
    ce.add_argument("--connect", default=None, help="the endpoint the roles connect to (default: --listen)")
    ce.add_argument("--actors", type=a.positive_int, default=None, metavar="N",
                    help="one certificate and profile per actor process, actor-0 .. actor-<N-1> "
                    "(default: one shared actor certificate)")
    ce.add_argument("--bridges", type=a.positive_int, default=None, metavar="M",
                    help="one certificate and profile per bridge, bridge-0 .. bridge-<M-1> (default: one shared)")
    ce.add_argument("--days", type=a.positive_int, default=365, help="validity (default 365)")
    ce.add_argument("--json", action="store_true")
    ce.set_defaults(func=cmd_certs)


def cmd_certs(args) -> int:
    from cbl.certs import make_certs, write_profiles

    for ep in (args.listen, args.connect or args.listen):
        if not ep.startswith("tls/"):
            raise CBLError(f"the secured profile speaks TLS only: give a tls/HOST:PORT endpoint, not {ep!r}")
    files = make_certs(args.out, hosts=args.host or ("localhost", "127.0.0.1"), days=args.days,
                       actors=args.actors, bridges=args.bridges)
    profiles = write_profiles(args.out, args.listen, args.connect or args.listen, actors=args.actors,
                              bridges=args.bridges)
    files.update({f"zenoh-{k}": v for k, v in profiles.items()})
    if args.json:
        print(json.dumps(files))
    else:
        print(f"CA and certificates for {', '.join(profiles)} in {args.out}; profiles in "
              f"{Path(args.out) / 'zenoh'}. Keep ca-key.pem off the robot and actor hosts.")
    return 0
