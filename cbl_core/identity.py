"""Identities of a secured run (docs/security.md): the certificate common name of each
process, the wire id it may speak for, and how a process finds its own from its profile.

`cbl certs --actors N` issues one certificate per actor: common name `cbl-actor-<i>`, wire
id `actor<i>`; `--bridges M` the same for bridges (`cbl-bridge-<j>`, `bridge<j>`). The
router's access-control rules (cbl/certs.py) let an identity put and declare liveliness
only under its own id and its restarts' ids (`<id>r<n>`, actors.supervisor). A shared role
certificate (`cbl-actor`, `cbl-bridge`, without a number) speaks for any id of its role.
"""
from __future__ import annotations

import re
from pathlib import Path

from .errors import CBLError

PER_IDENTITY_ROLES = ("actor", "bridge")
_CN = re.compile(r"^cbl-(actor|bridge)-(\d+)$")
_RESTART = re.compile(r"(?<=\d)r\d+$")  # the supervisor's `<id>r<n>`; every actor id ends in its slot's digits


def common_name(role: str, index: int | None = None) -> str:
    """`cbl-<role>` for a role's shared certificate, `cbl-<role>-<index>` for one identity's."""
    return f"cbl-{role}" if index is None else f"cbl-{role}-{index}"


def wire_id(role: str, index: int) -> str:
    """The id identity `index` of `role` speaks for on the wire: `actor3`, `bridge0`."""
    return f"{role}{index}"


def identity_of(sender: str) -> str:
    """The identity a sender id belongs to: a restarted actor's `<id>r<n>` is still `<id>`'s
    (the learner's rate limit counts an identity's restarts together)."""
    return _RESTART.sub("", sender)


def certificate_identity(cert_file) -> tuple[str, str] | None:
    """(role, wire id) of a per-identity certificate (`('actor', 'actor3')` for common name
    cbl-actor-3); None for a shared role certificate."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
    except (OSError, ValueError) as e:
        raise CBLError(f"cannot read the certificate {cert_file}: {e}") from None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    m = _CN.match(str(names[0].value)) if names else None
    return None if m is None else (m.group(1), wire_id(m.group(1), int(m.group(2))))


def profile_identity(config_file) -> tuple[str, str] | None:
    """(role, wire id) that a Zenoh profile's client certificate speaks for, or None for a
    profile without one or with a shared role certificate."""
    import zenoh

    if config_file is None:
        return None
    try:
        cfg = zenoh.Config.from_file(str(config_file))
        cert = cfg.get_json("transport/link/tls/connect_certificate")
    except Exception as e:  # noqa: BLE001 - zenoh raises its own ZError for any bad file
        raise CBLError(f"cannot read the Zenoh profile {config_file}: {str(e).splitlines()[0][:200]}") from None
    import json

    cert = json.loads(cert) if cert else None
    return None if not cert else certificate_identity(cert)
