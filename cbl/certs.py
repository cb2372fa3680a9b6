"""`cbl certs --out DIR`: a run's certificate authority and one certificate per role, as
PEM files, for the mutual-TLS Zenoh profile in deploy/zenoh/secure/ (docs/security.md).

DIR gets `ca.pem` (the run's CA certificate: every node trusts it and only it),
`ca-key.pem` (keep it off the robot and the actor hosts: it mints new identities), and for
each role `<role>.pem` and `<role>-key.pem`. A role's certificate carries the common
name `cbl-<role>`, which the routers' access-control rules match (`cert_common_names`),
and the host names and addresses it may listen on (`hosts`: localhost and 127.0.0.1 by
default). Keys are ECDSA P-256; certificates last `days` days.

Existing files are never overwritten: a DIR that already holds a CA is refused, so a
run's identities cannot be replaced by accident.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
from pathlib import Path

from cbl_core.atomic import atomic_write_bytes
from cbl_core.errors import CBLError

ROLES = ("router", "learner", "actor", "bridge", "observer")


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


def make_certs(out_dir, hosts=("localhost", "127.0.0.1"), roles=ROLES, days: int = 365) -> dict:
    """The CA and the roles' certificates in `out_dir`; returns {name: path}."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    out = Path(out_dir)
    if (out / "ca.pem").exists() or (out / "ca-key.pem").exists():
        raise CBLError(f"{out} already holds a CA: give an empty directory (nothing is overwritten)")
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise CBLError(f"unknown role {unknown[0]!r}; the roles: {', '.join(ROLES)}")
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
    for role in roles:
        key = _key()
        cert = (x509.CertificateBuilder().subject_name(_name(f"cbl-{role}")).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(_san(hosts), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        paths[role], paths[f"{role}-key"] = out / f"{role}.pem", out / f"{role}-key.pem"
        atomic_write_bytes(paths[role], _pem_cert(cert))
        atomic_write_bytes(paths[f"{role}-key"], _pem_key(key))
    for name in paths:
        if name.endswith("key"):
            paths[name].chmod(0o600)
    return {k: str(v) for k, v in paths.items()}


def write_profiles(out_dir, listen: str, connect: str, roles=ROLES) -> dict:
    """DIR/zenoh/<role>.json5 from deploy/zenoh/secure/'s templates, with this DIR's
    certificates: the router's (mTLS and access control) and one client profile per role."""
    out = Path(out_dir).resolve()
    templates = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "secure"
    paths = {}
    for role in roles:
        text = (templates / ("router.json5" if role == "router" else "client.json5")).read_text()
        text = (text.replace("@CERTS@", str(out)).replace("@LISTEN@", listen).replace("@CONNECT@", connect)
                .replace("@ROLE@", role))
        paths[role] = out / "zenoh" / f"{role}.json5"
        paths[role].parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(paths[role], text.encode())
    return {k: str(v) for k, v in paths.items()}
