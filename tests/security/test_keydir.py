"""The key directory: a CA, certificates whose CN names the role, file modes, revocation and
generations, and the checks before a file is handed to Zenoh."""

from __future__ import annotations

import os
import stat

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarm.errors import ConfigError
from swarm.security.identity import Role
from swarm.security.keys import KeyDir


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_init_creates_a_ca_with_private_files(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        kd = KeyDir.init(tmp_path / "keys", "rovers5")
    finally:
        os.umask(old)
    assert kd.swarm == "rovers5"
    assert mode(kd.path) == 0o700 and mode(kd.path / "ca.key") == 0o600 and mode(kd.path / "ca.pem") == 0o644
    ca = x509.load_pem_x509_certificate((kd.path / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert KeyDir(kd.path).swarm == "rovers5"
    with pytest.raises(ConfigError, match="exists"):
        KeyDir.init(kd.path, "rovers5")


def test_issue_names_the_role_in_the_common_name(tmp_path) -> None:
    kd = KeyDir.init(tmp_path, "rovers5")
    agent = kd.issue("agent", 3)
    router = kd.issue("router", hosts=["10.0.0.1", "base.local"])
    assert agent.identity.common_name == "agent-3.rovers5"
    assert agent.files.cert.name == "agent-3.rovers5.pem" and mode(agent.files.key) == 0o600 and mode(agent.files.cert) == 0o644
    cert = x509.load_pem_x509_certificate(agent.files.cert.read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "agent-3.rovers5"
    cert.verify_directly_issued_by(kd.ca_cert)
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.CLIENT_AUTH]  # a member cannot pose as a TLS server
    rcert = x509.load_pem_x509_certificate(router.files.cert.read_bytes())
    assert ExtendedKeyUsageOID.SERVER_AUTH in rcert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    sans = rcert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"router.rovers5", "localhost", "base.local"} <= set(sans.get_values_for_type(x509.DNSName))
    assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "::1", "10.0.0.1"}
    assert [c.identity.principal for c in kd.issued()] == ["agent-3", "router"]
    with pytest.raises(ConfigError, match="only the router"):
        kd.issue("world", hosts=["10.0.0.1"])
    with pytest.raises(ConfigError, match="IP address or a DNS name"):
        kd.issue("router", hosts=["bad/host"], renew=True)


def test_a_second_issue_is_refused_unless_renewed_and_a_revoked_one_gets_a_new_generation(tmp_path) -> None:
    kd = KeyDir.init(tmp_path, "rovers5")
    first = kd.issue("agent", 3)
    with pytest.raises(ConfigError, match="already issued"):
        kd.issue("agent", 3)
    renewed = kd.issue("agent", 3, renew=True)
    assert renewed.identity == first.identity and renewed.serial != first.serial
    kd.revoke("agent-3.rovers5")
    assert [i.common_name for i in kd.active()] == []
    second = kd.issue("agent", 3)
    assert second.identity.common_name == "agent-3.v2.rovers5"
    assert [i.common_name for i in kd.active()] == ["agent-3.v2.rovers5"]
    assert {c.identity.common_name: c.revoked for c in kd.issued(include_revoked=True)} == {
        "agent-3.rovers5": True, "agent-3.v2.rovers5": False}
    with pytest.raises(ConfigError, match="revoked"):
        kd.tls_files("agent-3.rovers5")
    assert kd.tls_files("agent-3.v2.rovers5").cert.name == "agent-3.v2.rovers5.pem"
    with pytest.raises(ConfigError, match="was not issued"):
        kd.revoke("agent-4.rovers5")


def test_files_are_checked_before_zenoh_gets_them(tmp_path) -> None:
    kd = KeyDir.init(tmp_path / "a", "rovers5")
    issued = kd.issue(Role.WORLD)
    os.chmod(issued.files.key, 0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        kd.tls_files(issued.identity)
    os.chmod(issued.files.key, 0o600)
    assert kd.tls_files(issued.identity) == issued.files
    other = KeyDir.init(tmp_path / "b", "rovers5")  # same swarm name, another CA
    forged = other.issue(Role.AGENT, 5)
    for suffix in (".pem", ".key"):
        (kd.path / f"agent-5.rovers5{suffix}").write_bytes((other.path / f"agent-5.rovers5{suffix}").read_bytes())
    os.chmod(kd.path / "agent-5.rovers5.key", 0o600)
    with pytest.raises(ConfigError, match="not issued by"):
        kd.tls_files(forged.identity)
    assert [c.identity.principal for c in kd.issued()] == ["world"]  # the stranger's certificate is not listed
    with pytest.raises(ConfigError, match="no certificate"):
        kd.tls_files("recorder.rovers5")
    with pytest.raises(ConfigError, match="belongs to swarm"):
        kd.tls_files("recorder.other")


def test_issuing_needs_the_ca_key(tmp_path) -> None:
    kd = KeyDir.init(tmp_path, "rovers5")
    (kd.path / "ca.key").unlink()
    with pytest.raises(ConfigError, match="CA key"):
        kd.issue("world")
    with pytest.raises(ConfigError, match="swarm keys init"):
        KeyDir(tmp_path / "nowhere")


def test_ensure_issues_only_what_is_missing(tmp_path) -> None:
    from swarm.security.acl import swarm_identities

    kd = KeyDir.init(tmp_path, "s")
    world = kd.issue("world")
    got = kd.ensure(swarm_identities("s", 3))
    assert sorted(c.identity.principal for c in got) == ["agent-1", "agent-2", "agent-3", "recorder", "reference", "router", "world"]
    assert next(c for c in got if c.identity.principal == "world").serial == world.serial


def test_a_run_of_hosts_and_agents_of_no_host_needs_both_kinds_of_certificate() -> None:
    """``swarm run --hosted 1-3`` of five agents: host 1-3's certificate and agents 4 and 5's, not 1-3's."""
    from swarm.security.acl import swarm_identities

    def principals(**kw) -> list[str]:
        return sorted(i.principal for i in swarm_identities("s", 5, **kw) if i.role.value in ("agent", "agents"))

    assert principals(hosts=[(1, 3)]) == ["agent-4", "agent-5", "agents-1-3"]
    assert principals(hosts=[(1, 2), (3, 5)]) == ["agents-1-2", "agents-3-5"]
    assert principals() == [f"agent-{k}" for k in range(1, 6)]
