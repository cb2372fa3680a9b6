"""`cbl certs --out DIR`: a run's certificate authority, one certificate per role or per
process, and the Zenoh profiles of the mutual-TLS setup in deploy/zenoh/secure/ with the
router's access-control rules generated for those identities (docs/security.md).

DIR gets `ca.pem` (the run's CA certificate: every node trusts it and only it),
`ca-key.pem` (keep it off the robot and the actor hosts: it mints new identities), and a
certificate and key per identity (`<name>.pem`, `<name>-key.pem`):
- the router, the learner and the observer (`cbl status`): one each, common name `cbl-<role>`;
- actors: with `actors=N`, one per actor process (`actor-<i>`, common name `cbl-actor-<i>`,
  wire id `actor<i>`, cbl_core.identity); without, one shared `actor` certificate that
  speaks for any actor id. Bridges the same with `bridges=M`.
Certificates carry the host names and addresses they may listen on (`hosts`: localhost
and 127.0.0.1 by default). Keys are ECDSA P-256; certificates last `days` days.

Existing files are never overwritten: a DIR that already holds a CA is refused, so a
run's identities cannot be replaced by accident.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import json
from pathlib import Path

from cbl_core.atomic import atomic_write_bytes
from cbl_core.errors import CBLError
from cbl_core.identity import common_name, wire_id

ROLES = ("router", "learner", "actor", "bridge", "observer")
MAX_IDENTITIES = 4096  # per role: each is a rule and a subject the router matches


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cbl"), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _san(hosts):
    from cryptography import x509

    names = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def identities(roles=ROLES, actors: int | None = None, bridges: int | None = None) -> dict:
    """{file name: common name} of every certificate but the CA's: per-process ones for the
    actors (bridges) when `actors` (`bridges`) is given, else the role's shared one."""
    out = {}
    for role in roles:
        count = {"actor": actors, "bridge": bridges}.get(role)
        if count is None:
            out[role] = common_name(role)
        else:
            out.update({f"{role}-{i}": common_name(role, i) for i in range(count)})
    return out


def make_certs(out_dir, hosts=("localhost", "127.0.0.1"), roles=ROLES, days: int = 365,
               actors: int | None = None, bridges: int | None = None) -> dict:
    """The CA and the identities' certificates in `out_dir`; returns {name: path}."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    out = Path(out_dir)
    if (out / "ca.pem").exists() or (out / "ca-key.pem").exists():
        raise CBLError(f"{out} already holds a CA: give an empty directory (nothing is overwritten)")
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise CBLError(f"unknown role {unknown[0]!r}; the roles: {', '.join(ROLES)}")
    for what, n in (("--actors", actors), ("--bridges", bridges)):
        if n is not None and not 1 <= n <= MAX_IDENTITIES:
            raise CBLError(f"{what} must be between 1 and {MAX_IDENTITIES}, got {n}")
    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)  # a little clock skew between hosts
    until = now + dt.timedelta(days=days)
    ca_key = _key()
    ca = (x509.CertificateBuilder().subject_name(_name("cbl-ca")).issuer_name(_name("cbl-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    paths = {"ca": out / "ca.pem", "ca-key": out / "ca-key.pem"}
    atomic_write_bytes(paths["ca"], _pem_cert(ca))
    atomic_write_bytes(paths["ca-key"], _pem_key(ca_key))
    for name, cn in identities(roles, actors, bridges).items():
        key = _key()
        cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(_san(hosts), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        paths[name], paths[f"{name}-key"] = out / f"{name}.pem", out / f"{name}-key.pem"
        atomic_write_bytes(paths[name], _pem_cert(cert))
        atomic_write_bytes(paths[f"{name}-key"], _pem_key(key))
    for name in paths:
        if name.endswith("key"):
            paths[name].chmod(0o600)
    return {k: str(v) for k, v in paths.items()}


# ----------------------------------------------------------------------------- access control
_ALL = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
_FROM_LEARNER = ["cbl/*/weights", "cbl/*/weights/latest", "cbl/*/acks", "cbl/*/control", "cbl/*/run_config",
                 "cbl/*/status"]
_TO_LEARNER = ["cbl/*/transitions/*", "cbl/*/stats/actor/*", "cbl/*/stats/supervisor/*", "cbl/*/validation/*"]
_ALIVE = ["cbl/*/alive/actor/*", "cbl/*/alive/learner"]


def _rule(rule_id: str, flow: str, messages: list, key_exprs: list) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def _own_keys(sender: str | None) -> tuple[list, list]:
    """(put keys, liveliness keys) an identity speaks on: its id and its restarts' ids
    (`<id>r<n>`: `$*` matches within one chunk), or any id for a shared certificate (None)."""
    ids = ["*"] if sender is None else [sender, sender + "r$*"]
    puts = [f"cbl/*/{kind}/{i}" for kind in ("transitions", "stats/actor", "validation") for i in ids]
    puts.append(f"cbl/*/stats/supervisor/{'*' if sender is None else sender + '-sup'}")
    return puts, [f"cbl/*/alive/actor/{i}" for i in ids]


def access_control(actors: int | None = None, bridges: int | None = None) -> dict:
    """The router's `access_control` section for these identities (docs/security.md):
    - the learner (common name cbl-learner) may do anything under cbl/**, and it alone
      may declare `alive/learner`, answer queries and publish weights, acks and control;
    - an actor or bridge identity may put transitions, counts and validations, and declare
      its liveliness token, under its own id only (a shared certificate: under any id), and
      may listen to what the learner sends; a bridge also asks for the learner's agent;
    - the observer (cbl status) asks, never publishes.
    The router's egress rules let it pass each the declarations and replies it needs."""
    rules = [
        _rule("learner-in", "ingress", _ALL, ["cbl/**"]), _rule("learner-out", "egress", _ALL, ["cbl/**"]),
        # hear the learner's weights, acks and control, ask for its weights, run and status
        _rule("actor-listens", "ingress", ["declare_subscriber", "query"], _FROM_LEARNER),
        _rule("to-actor", "egress", ["put", "reply"], _FROM_LEARNER),
        # ... and learn that the learner listens and answers: without these declarations a
        # client's publisher finds nobody to send to once the routes change, and drops
        _rule("interest-to-actor", "egress", ["declare_subscriber"], _TO_LEARNER),
        _rule("answers-to-actor", "egress", ["declare_queryable"], ["cbl/*/weights/latest", "cbl/*/run_config",
                                                                    "cbl/*/status"]),
        # watch liveliness (the supervisor, the bridge), never declare the learner's
        _rule("actor-watches", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], _ALIVE),
        _rule("liveliness-out", "egress", ["liveliness_token", "reply"], _ALIVE),
        _rule("bridge-agent", "ingress", ["query"], ["cbl/*/agent/latest"]),
        _rule("to-bridge", "egress", ["reply", "declare_queryable"], ["cbl/*/agent/latest"]),
        _rule("observer-asks", "ingress", ["query", "liveliness_query"], ["cbl/*/status", "cbl/*/alive/**"]),
        _rule("to-observer", "egress", ["reply", "declare_queryable", "liveliness_token"],
              ["cbl/*/status", "cbl/*/alive/**"]),
    ]
    subjects = [{"id": r, "cert_common_names": [common_name(r)]} for r in ("learner", "observer")]
    policies = [{"rules": ["learner-in", "learner-out"], "subjects": ["learner"]},
                {"rules": ["observer-asks", "to-observer"], "subjects": ["observer"]}]
    listens = ["actor-listens", "to-actor", "interest-to-actor", "answers-to-actor", "actor-watches",
               "liveliness-out"]
    for role, count in (("actor", actors), ("bridge", bridges)):
        speakers = ([(role, common_name(role), None)] if count is None else
                    [(wire_id(role, i), common_name(role, i), wire_id(role, i)) for i in range(count)])
        for subject, cn, sender in speakers:
            puts, tokens = _own_keys(sender)
            rules += [_rule(f"{subject}-puts", "ingress", ["put"], puts),
                      _rule(f"{subject}-token", "ingress", ["liveliness_token"], tokens)]
            subjects.append({"id": subject, "cert_common_names": [cn]})
            extra = ["bridge-agent", "to-bridge"] if role == "bridge" else []
            policies.append({"rules": [f"{subject}-puts", f"{subject}-token", *listens, *extra],
                             "subjects": [subject]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_profiles(out_dir, listen: str, connect: str, roles=ROLES, actors: int | None = None,
                   bridges: int | None = None) -> dict:
    """DIR/zenoh/<name>.json5 from deploy/zenoh/secure/'s templates, with this DIR's
    certificates: the router's (mutual TLS and the access control generated for these
    identities) and one client profile per identity."""
    out = Path(out_dir).resolve()
    templates = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "secure"
    acl = json.dumps(access_control(actors, bridges), indent=2).replace("\n", "\n  ")
    paths = {}
    for name in identities(roles, actors, bridges):
        text = (templates / ("router.json5" if name == "router" else "client.json5")).read_text()
        text = (text.replace("@CERTS@", str(out)).replace("@LISTEN@", listen).replace("@CONNECT@", connect)
                .replace("@NAME@", name).replace("@ACCESS_CONTROL@", acl))
        paths[name] = out / "zenoh" / f"{name}.json5"
        paths[name].parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(paths[name], text.encode())
    return {k: str(v) for k, v in paths.items()}
