"""The secure profile with real certificates, a real router holding the access rules, and real processes."""

from __future__ import annotations

import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from formation.analysis.log import read_run
from formation.analysis.report import motion_fields
from formation.deploy.certs import write_certs
from formation.deploy.scenario import bundled
from formation.protocol.transport import ZenohOptions, free_port
from tests.conftest import CLI, Cli, Fleet, wait_for_router

pytestmark = pytest.mark.process

COLUMN = str(bundled("column"))
ROBOTS = ("R", "F1", "F2")
ANSI = re.compile(r"\x1b\[[0-9;]*m")

ATTACKER = """
import sys, time
from formation.protocol.transport import ZenohOptions, open_session
endpoint, certs, fleet, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
options = ZenohOptions("client", (endpoint,), fleet=fleet, profile="secure", certs=certs, identity="F2")
keys = options.keys
targets = [keys.cmd("F1"), keys.pose("F1"), keys.obs("F1"), keys.truth]
with open_session(options.config()) as session:
    publishers = [session.declare_publisher(k) for k in targets]
    print("attacking", flush=True)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for key, pub in zip(targets, publishers):
            session.put(key, b"FORGED-put")
            pub.put(b"FORGED-pub")
        time.sleep(0.01)
    print("done", flush=True)
"""


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    write_certs(out, ROBOTS)
    return out


def start_router(fleet: Fleet, certs: Path, log: Path | None = None) -> tuple[str, subprocess.Popen[str]]:
    """A secure router of its own; with `log`, its zenoh log (the access-control trace) goes to that file."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    env = {"RUST_LOG": "zenoh::net::routing::interceptor::access_control=trace"} if log else {}
    argv = ["router", "--profile", "secure", "--certs", str(certs), "--listen", endpoint, "--fleet", fleet.name]
    sink = open(log, "w") if log else subprocess.DEVNULL  # noqa: SIM115 (closed when the router is)
    router = fleet.spawn(*CLI, *argv, env={**os.environ, **env}, stdout=sink)
    _wait_for_router(endpoint, certs, fleet.name)
    return endpoint, router


def _wait_for_router(endpoint: str, certs: Path, fleet: str) -> None:
    wait_for_router(
        ZenohOptions("client", (endpoint,), fleet=fleet, profile="secure", certs=str(certs), identity="launcher")
    )


def truth_payloads(path: Path) -> list[bytes]:
    with open(path, "rb") as f:
        return [m.data for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith("/world/truth")]


def test_a_secure_lockstep_run_with_a_crash_is_the_local_run_byte_for_byte(
    fleet: Fleet, cli: Cli, certs: Path, tmp_path: Path
) -> None:
    secure_log, local_log = tmp_path / "secure.mcap", tmp_path / "local.mcap"
    # The crash lands on its own tick in both: the router's rules let the world hear the launcher's fault event.
    common = ["--set", "run.duration=5", "--fault", "crash robot=F1 at=2", "--json", "--quiet", "--fleet", fleet.name]
    secure = fleet.cli("run", COLUMN, "--profile", "secure", "--certs", str(certs), "--out", str(secure_log), *common)
    out, err = secure.communicate(timeout=300)
    assert secure.returncode == 0, err
    local = fleet.cli("run", COLUMN, "--out", str(local_log), *common)
    local_out, local_err = local.communicate(timeout=300)
    assert local.returncode == 0, local_err
    ran, reference = json.loads(out), json.loads(local_out)
    assert motion_fields(ran) == motion_fields(reference)
    assert truth_payloads(secure_log) == truth_payloads(local_log) and len(truth_payloads(secure_log)) == 500
    assert fleet.pids() == []
    # The router lets each robot say it left (F1 crashed, and never does).
    said = {topic.rsplit("/", 1)[1] for topic, n in read_run(secure_log).counts.items() if "/left/" in topic and n}
    assert said == {"R", "F2"}


STRANGER = """
import json, sys
import zenoh
from formation.protocol.errors import TransportError
from formation.protocol.transport import ZenohOptions, open_session
kind, endpoint, certs, other = sys.argv[1:5]
if kind == "other-ca":
    cfg = ZenohOptions("client", (endpoint,), profile="secure", certs=other, identity="F1").config()
elif kind == "no-certificate":
    cfg = zenoh.Config()
    for key, value in (
        ("mode", '"client"'),
        ("scouting/multicast/enabled", "false"),
        ("connect/endpoints", json.dumps([endpoint])),
        ("transport/link/protocols", '["tls"]'),
        ("transport/link/tls/root_ca_certificate", json.dumps(certs + "/ca.pem")),
    ):
        cfg.insert_json5(key, value)
else:
    cfg = ZenohOptions("client", ("tcp/" + endpoint.split("/", 1)[1],)).config()
cfg.insert_json5("connect/timeout_ms", "5000")  # refused at once; then zenoh retries until this timeout
try:
    with open_session(cfg):
        print("joined", flush=True)
except TransportError as exc:
    print(exc, flush=True)
"""
"""A client that tries to join with a certificate from another CA, with none, or over plain tcp."""


def test_no_certificate_another_ca_or_plain_tcp_cannot_join(fleet: Fleet, certs: Path, tmp_path: Path) -> None:
    endpoint, _ = start_router(fleet, certs)
    other = tmp_path / "other"
    write_certs(other, ROBOTS)
    # Each attempt in its own process, all at once: zenoh's open() once stayed blocked past its connect
    # timeout on a loaded machine; a client still waiting at the deadline has not joined either, and is killed.
    attempts = {
        kind: fleet.spawn(sys.executable, "-c", STRANGER, kind, endpoint, str(certs), str(other), fleet.name)
        for kind in ("other-ca", "no-certificate", "plain-tcp")
    }
    deadline = time.monotonic() + 120
    for kind, proc in attempts.items():
        try:
            out, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
            assert "joined" not in out, (kind, out)
            continue
        assert "joined" not in out and "cannot open a zenoh session" in out, (kind, out)
    # The router itself is fine: a process with a valid certificate still joins.
    _wait_for_router(endpoint, certs, fleet.name)


def test_a_robot_with_a_valid_certificate_cannot_speak_for_another(fleet: Fleet, certs: Path, tmp_path: Path) -> None:
    router_log = tmp_path / "router.log"
    endpoint, router = start_router(fleet, certs, router_log)
    log = tmp_path / "run.mcap"
    run = fleet.cli(
        "run", COLUMN, "--profile", "secure", "--certs", str(certs), "--connect", endpoint, "--fleet", fleet.name,
        "--set", "run.duration=20", "--json", "--quiet", "--out", str(log),
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not (log.exists() and log.stat().st_size > 0):  # the recorder is up; the run starts
        assert time.monotonic() < deadline and run.poll() is None, "the run did not start"
        time.sleep(0.1)
    attacker = fleet.spawn(sys.executable, "-c", ATTACKER, endpoint, str(certs), fleet.name, "3")
    out, _ = attacker.communicate(timeout=120)
    assert "attacking" in out and "done" in out, out
    doc_text, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    doc = json.loads(doc_text)
    assert doc["contacts"] == 0
    with open(log, "rb") as f:
        forged = [ch.topic for _, ch, m in make_reader(f).iter_messages() if m.data.startswith(b"FORGED")]
    assert forged == []  # neither the recorder nor anyone else was sent a forged sample
    stats = read_run(log).stats
    assert stats is not None and stats["invalid"] == 0  # the world was sent no forged command
    assert "invalid" not in err  # nor a robot a forged observation (each reports what it dropped)
    router.terminate()
    router.wait(60)
    denials = [
        ANSI.sub("", line)
        for line in router_log.read_text(errors="replace").splitlines()
        if "CertCommonName(F2)" in line and f"unauthorized to Put (ingress) on formation/{fleet.name}/robot/F1/" in line
    ]
    assert denials, "the router's log shows no denial of F2's puts on F1's keys"


def test_bad_certificates_are_one_clear_error_and_exit_2(cli: Cli, certs: Path, tmp_path: Path) -> None:
    wrong_name = tmp_path / "wrong"
    shutil.copytree(certs, wrong_name)
    shutil.copy(wrong_name / "F1.pem", wrong_name / "F2.pem")
    shutil.copy(wrong_name / "F1.key", wrong_name / "F2.key")
    truncated = tmp_path / "truncated"
    shutil.copytree(certs, truncated)
    (truncated / "R.key").write_bytes((truncated / "R.key").read_bytes()[:100])
    expired = tmp_path / "expired"
    write_certs(expired, ROBOTS, days=1, start=datetime.datetime.now(datetime.UTC) - datetime.timedelta(days=10))
    cases = {
        wrong_name: r"F2\.pem: common name: is \['F1'\], this process is 'F2'",
        truncated: r"R\.key: private key: unreadable",
        expired: r"\.pem: validity: expired on",
        tmp_path / "missing": r"ca\.pem: --certs: no such file",
    }
    for directory, message in cases.items():
        done = cli("run", COLUMN, "--profile", "secure", "--certs", str(directory), "--quiet")
        assert done.returncode == 2, done.stderr
        assert re.search(message, done.stderr) and "Traceback" not in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1, done.stderr
