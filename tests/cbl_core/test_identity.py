"""Identities of a secured run (cbl_core/identity.py): names, the identity a sender id
belongs to, and reading a profile's identity from its certificate."""
import pytest

from cbl_core.errors import CBLError
from cbl_core.identity import certificate_identity, common_name, identity_of, profile_identity, wire_id


def test_names_and_the_identity_of_a_sender():
    assert common_name("actor") == "cbl-actor" and common_name("actor", 3) == "cbl-actor-3"
    assert wire_id("bridge", 0) == "bridge0"
    # a restart is its actor's identity; distinct actors are distinct (actor0 is not "acto" + "r0")
    assert identity_of("actor0r3") == identity_of("actor0") == "actor0"
    assert len({identity_of(f"actor{i}") for i in range(12)}) == 12
    assert identity_of("host-7-actor1r12") == "host-7-actor1"
    assert identity_of("actor0-sup") == "actor0-sup" and identity_of("launcher") == "launcher"


def test_a_profiles_identity_comes_from_its_certificate(tmp_path):
    from cbl.certs import make_certs, write_profiles

    make_certs(tmp_path, actors=2)
    files = write_profiles(tmp_path, "tls/localhost:7447", "tls/localhost:7447", actors=2)
    assert profile_identity(files["actor-1"]) == ("actor", "actor1")
    assert profile_identity(files["learner"]) is None and profile_identity(None) is None
    assert certificate_identity(tmp_path / "actor-0.pem") == ("actor", "actor0")
    (tmp_path / "bad.pem").write_text("not a certificate")
    with pytest.raises(CBLError, match="cannot read the certificate"):
        certificate_identity(tmp_path / "bad.pem")
    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(CBLError, match="cannot read the Zenoh profile"):
        profile_identity(tmp_path / "bad.json5")
