"""`cbl certs`: a run's certificate authority, per-role certificates and mutual-TLS Zenoh
profiles (cbl/certs.py; docs/security.md)."""
from __future__ import annotations

import json
from pathlib import Path

from cbl_core.errors import CBLError

from . import args as a


def add_parsers(sub) -> None:
    ce = sub.add_parser(
        "certs", help="a run's CA, per-role certificates and mutual-TLS Zenoh profiles",
        description="Writes into DIR the run's certificate authority (ca.pem, ca-key.pem), a certificate and "
        "key per role (router, learner, actor, bridge, observer: <role>.pem, <role>-key.pem; common name "
        "cbl-<role>) and ready Zenoh profiles DIR/zenoh/<role>.json5: the router's with mutual TLS and the "
        "access-control rules of docs/security.md, and one client profile per role. Start the router with "
        "cbl router --zenoh-config DIR/zenoh/router.json5 and give each role its own with --zenoh-config. "
        "Refuses a DIR that already holds a CA.")
    ce.add_argument("--out", required=True, help="directory for the PEM files and profiles")
    ce.add_argument("--host", action="append", default=None,
                    help="a name or address the router is reached at (repeatable; default localhost and 127.0.0.1)")
    ce.add_argument("--listen", default="tls/localhost:7447", help="the router's endpoint (default tls/localhost:7447)")
    ce.add_argument("--connect", default=None, help="the endpoint the roles connect to (default: --listen)")
    ce.add_argument("--days", type=a.positive_int, default=365, help="validity (default 365)")
    ce.add_argument("--json", action="store_true")
    ce.set_defaults(func=cmd_certs)


def cmd_certs(args) -> int:
    from cbl.certs import make_certs, write_profiles

    for ep in (args.listen, args.connect or args.listen):
        if not ep.startswith("tls/"):
            raise CBLError(f"the secured profile speaks TLS only: give a tls/HOST:PORT endpoint, not {ep!r}")
    files = make_certs(args.out, hosts=args.host or ("localhost", "127.0.0.1"), days=args.days)
    files.update({f"zenoh-{k}": v for k, v in write_profiles(args.out, args.listen, args.connect or args.listen).items()})
    if args.json:
        print(json.dumps(files))
    else:
        print(f"CA and certificates for {', '.join(r for r in files if '-' not in r and r != 'ca')} in {args.out}; "
              f"profiles in {Path(args.out) / 'zenoh'}. Keep ca-key.pem off the robot and actor hosts.")
    return 0
