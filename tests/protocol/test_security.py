from __future__ import annotations

import datetime
import shutil
from pathlib import Path

import pytest
import zenoh

from formation.deploy.certs import write_certs
from formation.protocol.errors import ScenarioError
from formation.protocol.keys import FleetKeys
from formation.protocol.security import SERVICE_NAMES, access_control, load_identity, robots_of
from formation.protocol.transport import ZenohOptions

ROBOTS = ("R", "F1", "F2")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    write_certs(out, ROBOTS)
    return out


def test_every_process_gets_a_certificate_with_its_own_name_signed_by_the_ca(certs: Path) -> None:
    for name in (*SERVICE_NAMES, *ROBOTS):
        identity = load_identity(certs, name)
        assert identity.cert.name == f"{name}.pem" and identity.key.stat().st_mode & 0o077 == 0
    assert robots_of(certs) == sorted(ROBOTS)


def _copy(certs: Path, tmp_path: Path) -> Path:
    target = tmp_path / "certs"
    shutil.copytree(certs, target)
    return target


def test_a_certificate_under_another_name_is_refused(certs: Path, tmp_path: Path) -> None:
    d = _copy(certs, tmp_path)
    for suffix in ("pem", "key"):
        shutil.copy(d / f"F1.{suffix}", d / f"F2.{suffix}")
    with pytest.raises(ScenarioError, match=r"F2\.pem: common name: is \['F1'\], this process is 'F2'"):
        load_identity(d, "F2")


def test_an_expired_certificate_is_refused(tmp_path: Path) -> None:
    long_ago = datetime.datetime.now(datetime.UTC) - datetime.timedelta(days=30)
    write_certs(tmp_path, ROBOTS, days=1, start=long_ago)
    with pytest.raises(ScenarioError, match=r"validity: expired on"):
        load_identity(tmp_path, "F1")


def test_a_truncated_key_is_refused(certs: Path, tmp_path: Path) -> None:
    d = _copy(certs, tmp_path)
    text = (d / "F1.key").read_bytes()
    (d / "F1.key").write_bytes(text[: len(text) // 2])
    with pytest.raises(ScenarioError, match=r"F1\.key: private key: unreadable"):
        load_identity(d, "F1")


def test_a_key_of_another_certificate_is_refused(certs: Path, tmp_path: Path) -> None:
    d = _copy(certs, tmp_path)
    shutil.copy(d / "F2.key", d / "F1.key")
    with pytest.raises(ScenarioError, match=r"F1\.key: private key: does not belong to F1\.pem"):
        load_identity(d, "F1")


def test_a_certificate_of_another_ca_is_refused(certs: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    write_certs(other, ROBOTS)
    d = _copy(certs, tmp_path)
    shutil.copy(other / "F1.pem", d / "F1.pem")
    shutil.copy(other / "F1.key", d / "F1.key")
    with pytest.raises(ScenarioError, match=r"F1\.pem: issuer: not signed by"):
        load_identity(d, "F1")


def test_the_secure_profile_speaks_only_tls() -> None:
    options = ZenohOptions("client", connect=("tcp/127.0.0.1:7447",), profile="secure", certs="x", identity="F1")
    with pytest.raises(ScenarioError, match="only tls/"):
        options.config()
    assert options.endpoints((), ["tcp/127.0.0.1:7447"]) == ["tls/127.0.0.1:7447"]


def _allowed(rules: dict, subject: str, flow: str, message: str, key: str) -> bool:
    """Zenoh's rule: a message is allowed when one of the subject's rules includes its key expression."""
    names = {s["id"] for s in rules["subjects"] if subject in s["cert_common_names"]}
    granted = {r for p in rules["policies"] if names & set(p["subjects"]) for r in p["rules"]}
    return any(
        r["id"] in granted
        and flow in r["flows"]
        and message in r["messages"]
        and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])
        for r in rules["rules"]
    )


def test_a_robot_speaks_only_for_itself_and_only_the_world_speaks_for_the_world() -> None:
    rules = access_control("default", ROBOTS)
    keys = FleetKeys("default")
    for rid in ROBOTS:
        for other in ROBOTS:
            mine = rid == other
            assert _allowed(rules, rid, "ingress", "put", keys.cmd(other)) == mine
            assert _allowed(rules, rid, "ingress", "put", keys.pose(other)) == mine
            assert _allowed(rules, rid, "ingress", "declare_subscriber", keys.obs(other)) == mine
            assert _allowed(rules, rid, "ingress", "liveliness_token", keys.alive(other)) == mine
            assert _allowed(rules, rid, "ingress", "put", keys.event("mode", other)) == mine
        assert not _allowed(rules, rid, "ingress", "put", keys.obs(rid))
        assert not _allowed(rules, rid, "ingress", "put", keys.truth)
        assert not _allowed(rules, rid, "ingress", "declare_subscriber", keys.everything)
    for key in (keys.obs("F1"), keys.truth, keys.roster, keys.stats):
        assert _allowed(rules, "world", "ingress", "put", key)
        assert not _allowed(rules, "recorder", "ingress", "put", key)
        assert not _allowed(rules, "launcher", "ingress", "put", key)
    assert _allowed(rules, "recorder", "ingress", "declare_subscriber", keys.everything)
    assert not _allowed(rules, "world", "ingress", "declare_subscriber", keys.everything)
    assert not _allowed(rules, "launcher", "ingress", "declare_subscriber", keys.everything)
    assert not _allowed(rules, "stranger", "ingress", "put", keys.cmd("F1"))
    # Only the recorder says how far the log has got, and only the world (and the recorder) hears it.
    assert _allowed(rules, "recorder", "ingress", "put", keys.recorded)
    assert _allowed(rules, "world", "ingress", "declare_subscriber", keys.recorded)
    assert _allowed(rules, "world", "egress", "put", keys.recorded)
    for who in (*ROBOTS, "world", "launcher"):
        assert not _allowed(rules, who, "ingress", "put", keys.recorded)
