"""`formation run --netns`: each process in its own network namespace, linked by veth pairs to a bridge."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from formation.analysis.log import read_run
from formation.analysis.report import motion_fields
from formation.deploy.scenario import bundled
from tests.conftest import Cli, Fleet
from tests.deploy.test_launch import role_pids

COLUMN = str(bundled("column"))


def _namespaces_available() -> bool:
    """Root, iproute2, and a kernel or container that lets us make a namespace (not every CI machine does)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    probe = f"fmtest{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True).returncode == 0
    subprocess.run(["ip", "netns", "delete", probe], capture_output=True)
    return made


needs_root = pytest.mark.skipif(not _namespaces_available(), reason="network namespaces need root and iproute2")


def namespaces_left(tag: str) -> list[str]:
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line for line in listed.splitlines() if line.startswith(f"fm{tag}-")]


def net_namespace(pid: int) -> str | None:
    try:
        return os.readlink(f"/proc/{pid}/ns/net")
    except OSError:
        return None


@needs_root
@pytest.mark.process
def test_the_column_across_namespaces_is_the_loopback_run(fleet: Fleet, cli: Cli, tmp_path: Path) -> None:
    run = fleet.cli(
        "run", COLUMN, "--netns", "--set", "run.duration=30", "--json", "--quiet", "--fleet", fleet.name,
        "--out", str(tmp_path / "ns.mcap"),
    )  # fmt: skip
    seen: dict[int, str] = {}
    while run.poll() is None:
        # The fleet's own processes only: a launcher's fork before its exec of `ip netns add` still carries the
        # launcher's command line, in the launcher's namespace.
        for pid in role_pids(fleet, "router", "record", "world", "agent"):
            if (ns := net_namespace(pid)) is not None:
                seen[pid] = ns
        time.sleep(0.05)
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    # router, recorder, world and three robots, each in a namespace of its own, none in the launcher's
    assert len(set(seen.values())) >= 6 and net_namespace(os.getpid()) not in seen.values(), seen
    assert namespaces_left(str(run.pid % 100000)) == []
    simulated = cli("simulate", COLUMN, "--set", "run.duration=30", "--json")
    ran, reference = json.loads(out), json.loads(simulated.stdout)
    assert motion_fields(ran) == motion_fields(reference)


@needs_root
@pytest.mark.process
def test_a_link_down_fails_the_robot_and_it_rejoins_when_the_link_is_back(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "ns.mcap"
    run = fleet.cli(
        "run", COLUMN, "--netns", "--fault", "link-down robot=F1 at=20 for=3", "--set", "run.duration=60",
        "--json", "--quiet", "--fleet", fleet.name, "--out", str(log_path),
    )  # fmt: skip
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    doc = json.loads(out)
    events = read_run(log_path).events
    (down, up) = [e for e in events if e.kind == "fault" and e.robot == "F1"]
    assert down.t >= 20.0 and "link-down" in down.detail and "link up" in up.detail and up.t >= 23.0
    failed = [e.t for e in events if e.kind == "robot_failed" and e.robot == "F1"]
    rejoined = [e.t for e in events if e.kind == "robot_rejoined" and e.robot == "F1"]
    assert failed and down.t <= failed[0] < up.t, events
    assert rejoined and rejoined[-1] >= up.t and rejoined[-1] > failed[-1], events
    # The router gives up on the downed robot's transport before the others' commands are overdue.
    assert [e for e in events if e.kind == "robot_failed" and e.robot != "F1"] == [], events
    assert doc["contacts"] == 0
    assert namespaces_left(str(run.pid % 100000)) == []


@pytest.mark.process
def test_link_down_without_namespaces_and_namespaces_with_tls_are_refused(cli: Cli) -> None:
    done = cli("run", COLUMN, "--fault", "link-down robot=F1 at=1 for=1", "--quiet")
    assert done.returncode == 2 and "link-down: acts on a namespace's link: it needs --netns" in done.stderr
    done = cli("run", COLUMN, "--netns", "--profile", "secure", "--certs", "x", "--quiet")
    assert done.returncode == 2 and "--netns" in done.stderr and "Traceback" not in done.stderr
