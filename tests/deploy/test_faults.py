"""Fault and latency injection on real processes, with real signals, and a formation that survives it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from formation.analysis.log import LogRecords, read_run
from formation.analysis.report import motion_fields
from formation.deploy.scenario import bundled, load_scenario
from formation.deploy.simulate import simulate
from formation.protocol.transport import free_port
from tests.conftest import Cli, Fleet

COLUMN, LINE = str(bundled("column")), str(bundled("line"))
BAD_LINK = ("loss p=0.2", "latency delay=0.1 jitter=0.01")


def run(fleet: Fleet, tmp_path: Path, path: str, *args: str, timeout: float = 300) -> tuple[dict, Path, str]:  # type: ignore[type-arg]
    log = tmp_path / "run.mcap"
    proc = fleet.cli("run", path, "--json", "--quiet", "--out", str(log), "--fleet", fleet.name, *args)
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    assert fleet.pids() == []
    return json.loads(out), log, err


def truth_rate(segment: Path) -> float:
    """Ground-truth samples per second of receipt time in one segment, read up to where its writer was killed:
    the rate the run went at before a recorder loss (the run's own average includes its wait for the new one)."""
    records = LogRecords(segment)
    times = [m.log_time for _, channel, m in records.messages() if channel.topic.endswith("/world/truth")]
    assert not records.complete and len(times) > 100, f"{len(times)} ground-truth samples in {segment}"
    return (len(times) - 1) / ((max(times) - min(times)) * 1e-9)


def events(log: Path, *kinds: str) -> list[tuple[str, str, float]]:
    return [(e.kind, e.robot, e.t) for e in read_run(log).events if e.kind in kinds]


@pytest.mark.parametrize("name", ["column", "line"])
def test_100_ms_latency_10_ms_jitter_20_percent_loss_on_all_links(name: str) -> None:
    doc = simulate(load_scenario(bundled(name), (), None, BAD_LINK)).summary()
    assert doc["contacts"] == 0 and doc["converged"], doc


@pytest.mark.process
def test_lockstep_run_under_channel_faults_is_the_simulation(fleet: Fleet, cli: Cli, tmp_path: Path) -> None:
    faults = [a for f in BAD_LINK for a in ("--fault", f)]
    doc, _, _ = run(fleet, tmp_path, LINE, "--set", "run.duration=30", *faults)
    sim = cli("simulate", LINE, "--json", "--set", "run.duration=30", *faults, timeout=120)
    assert sim.returncode == 0, sim.stderr
    expected = json.loads(sim.stdout)
    assert motion_fields(doc) == motion_fields(expected)
    assert doc["contacts"] == 0 and doc["converged"]


@pytest.mark.process
def test_f1_crashes_at_50_s_and_f2_keeps_clear_and_finishes_in_its_slot(fleet: Fleet, tmp_path: Path) -> None:
    doc, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=120", "--fault", "crash robot=F1 at=50")
    assert doc["robots"]["F1"]["status"] == "failed"
    assert doc["robots"]["F2"]["status"] == "ok"
    assert doc["contacts"] == 0 and doc["converged"]
    (failed,) = events(log, "robot_failed")
    (fault,) = events(log, "fault")
    # In lockstep the world holds at t = 50's tick until the launcher says it has killed F1, and fails F1 on that
    # very tick: F1 answered every tick before it and none after, whatever the machine's load.
    last_command = max(tick for tick, robot in read_run(log).answered if robot == "F1")
    assert failed[1] == "F1" and fault[2] == failed[2] == pytest.approx(50.0)
    assert last_command == round(50.0 / doc["dt"]) - 1
    # F1 never says it left: the recorder stopped on the quiet after the end instead.
    assert read_run(log).ended == "nothing heard for 1 s"


@pytest.mark.process
def test_a_lockstep_run_with_process_faults_is_the_same_tick_for_tick_every_time(fleet: Fleet, tmp_path: Path) -> None:
    faults = ("--fault", "crash robot=F1 at=4", "--fault", "leader-loss at=7.005")
    runs = []
    for k in range(2):
        (tmp_path / str(k)).mkdir()
        doc, log, _ = run(fleet, tmp_path / str(k), COLUMN, "--set", "run.duration=12", *faults)
        truths = read_run(log).truths
        assert len(truths) == 1200 and doc["contacts"] == 0
        runs.append(([(g.tick, g.poses, g.commands, g.modes, g.live) for g in truths], events(log, "robot_failed")))
    assert runs[0] == runs[1]
    # Each on the first tick at or after its time (7.005 s: tick 701), the reference's loss on R, the robot it was.
    assert runs[0][1] == [("robot_failed", "F1", pytest.approx(4.0)), ("robot_failed", "R", pytest.approx(7.01))]


@pytest.mark.process
def test_a_held_fault_is_not_kept_back_by_one_not_yet_due(fleet: Fleet, tmp_path: Path) -> None:
    # The world holds at 5.01 s's tick with its truth at 5.00 s, when the world loss (5.005 s, first in the plan) is not
    # due yet. (A crash due after the last tick, which this run once also held, is refused by the loader now.)
    plan = ("world-loss at=5.005 for=1", "crash robot=F1 at=5.01")
    doc, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=8", *(a for f in plan for a in ("--fault", f)))
    assert events(log, "robot_failed") == [("robot_failed", "F1", pytest.approx(5.01))]
    described = [e.detail for e in read_run(log).events if e.kind == "fault"]
    assert described[:2] == ["crash at=5.01 robot=F1", "world-loss at=5.005 for=1"], described
    assert doc["robots"]["F2"]["status"] == "ok" and doc["ticks"] == 800


@pytest.mark.process
def test_leader_loss_hands_the_reference_over_at_once_without_contact(fleet: Fleet, tmp_path: Path) -> None:
    doc, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=100", "--fault", "leader-loss at=20")
    (fault,) = events(log, "fault")
    (failed,) = events(log, "robot_failed")
    (change,) = doc["reference_changes"]
    assert (change["from"], change["to"]) == ("R", "F1")
    # The reference is R until the world fails it, then F1; F1 hears R's failure in the next exchange
    # (one tick plus the broadcast's own tick) and takes the lead then, however loaded the machine.
    assert fault[2] >= 20.0 and failed[1] == "R" and change["time"] == pytest.approx(failed[2])
    leads = [e for e in read_run(log).events if e.kind == "mode" and e.robot == "F1" and "-> lead" in e.detail]
    assert leads and 0.0 < leads[0].t - failed[2] <= 3 * doc["dt"] + 1e-9
    assert doc["contacts"] == 0 and doc["converged"]
    assert doc["robots"]["R"]["status"] == "failed" and doc["robots"]["F1"]["status"] == "reference"


@pytest.mark.process
def test_freeze_then_crash_and_restart_rejoin_the_formation(fleet: Fleet, cli: Cli, tmp_path: Path) -> None:
    plan = ("freeze robot=F2 at=10 for=3", "crash robot=F1 at=20", "restart robot=F1 at=25")
    doc, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=100", *(a for f in plan for a in ("--fault", f)))
    seen = events(log, "robot_failed", "robot_rejoined")
    assert [(k, r) for k, r, _ in seen] == [
        ("robot_failed", "F2"),
        ("robot_rejoined", "F2"),
        ("robot_failed", "F1"),
        ("robot_rejoined", "F1"),
    ]
    thawed = [e.t for e in read_run(log).events if e.kind == "fault" and e.detail.startswith("freeze over")]
    # Back after SIGCONT, sooner than the freeze itself lasted (it acts on the newest observation at once).
    assert len(thawed) == 1 and 0.0 <= seen[1][2] - thawed[0] < 3.0
    assert doc["contacts"] == 0 and doc["converged"]
    assert all(r["status"] == "ok" for r in doc["robots"].values())
    # The log still re-verifies: answered observations only, and F1 afresh after its restart.
    verified = cli("verify", str(log))
    assert verified.returncode == 0, verified.stderr


@pytest.mark.process
def test_world_loss_stops_every_robot_and_they_say_so(fleet: Fleet, tmp_path: Path) -> None:
    _, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=60", "--fault", "world-loss at=5")
    silent = {robot for _, robot, _ in events(log, "world_silent")}
    assert silent == {"R", "F1", "F2"}
    assert read_run(log).complete


@pytest.mark.process
def test_recorder_loss_loses_at_most_1_s_and_segments_read_as_one_run(fleet: Fleet, cli: Cli, tmp_path: Path) -> None:
    doc, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=60", "--fault", "recorder-loss at=20")
    whole = read_run(log)
    assert whole.segments == 2 and (tmp_path / "run.1.mcap").exists()
    rate = truth_rate(tmp_path / "run.mcap")
    missing = 6000 - len(whole.truths)
    # None lost is possible: a kill right after a flush, while the world waited for the recorder (once, loaded).
    assert 0 <= missing <= rate * 1.0, f"{missing} ticks lost at {rate:.0f} ticks/s"
    assert doc["ticks"] == len(whole.truths)
    verified = cli("verify", str(log))
    assert verified.returncode == 0, verified.stderr


FLOOD = """
import json, sys, time, zenoh
cfg = zenoh.Config()
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
fleet = sys.argv[2]
garbage = [b"", b"\\xc1", b"\\x81\\xa7version\\x02", b"\\x92\\xcb\\x7f\\xf8\\x00\\x00\\x00\\x00\\x00\\x00",
           b'{"v": NaN}', bytes(range(256)) * 4]
with zenoh.open(cfg) as s:
    time.sleep(3.0)
    for n in range(10000):
        for key in ("world/F1/obs", "robot/F1/cmd", "robot/R/pose"):
            s.put(f"formation/{fleet}/{key}", garbage[n % len(garbage)])
        if n % 500 == 0:
            time.sleep(0.01)
print("flooded", flush=True)
"""


@pytest.mark.process
def test_a_realtime_run_keeps_its_formation_under_a_garbage_flood(fleet: Fleet, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script = tmp_path / "flood.py"
    script.write_text(FLOOD)
    log = tmp_path / "run.mcap"
    proc = fleet.cli(
        "run", LINE, "--clock", "realtime", "--json", "--quiet", "--listen", endpoint, "--set", "run.duration=15",
        "--out", str(log), "--fleet", fleet.name,
    )  # fmt: skip
    flood = subprocess.Popen([sys.executable, str(script), endpoint, fleet.name], stdout=subprocess.PIPE, text=True)
    fleet.started.append(flood)  # type: ignore[arg-type]
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert flood.communicate(timeout=60)[0].strip() == "flooded"
    doc = json.loads(out)
    assert doc["contacts"] == 0 and doc["converged"]
    stats = read_run(log).stats or {}
    assert stats["invalid"] >= 10000  # every garbage command and broadcast was counted and dropped


@pytest.mark.process
def test_realtime_freeze_stops_the_frozen_robot_instead_of_driving_it_blind(fleet: Fleet, tmp_path: Path) -> None:
    # Found by running it: holding a frozen robot's last command for the 2 s failure timeout drove F2 into R.
    doc, log, _ = run(
        fleet,
        tmp_path,
        LINE,
        "--clock",
        "realtime",
        "--set",
        "run.duration=15",
        "--fault",
        "freeze robot=F2 at=5 for=3",
    )
    assert doc["contacts"] == 0
    kinds = [(k, r) for k, r, _ in events(log, "robot_failed", "robot_rejoined")]
    assert kinds == [("robot_failed", "F2"), ("robot_rejoined", "F2")]


@pytest.mark.process
def test_a_world_outage_stops_the_robots_and_they_resume_when_it_returns(fleet: Fleet, tmp_path: Path) -> None:
    doc, log, _ = run(fleet, tmp_path, COLUMN, "--set", "run.duration=60", "--fault", "world-loss at=10 for=5")
    said = events(log, "world_silent", "world_back", "robot_failed")
    assert {r for k, r, _ in said if k == "world_silent"} == {"R", "F1", "F2"}
    assert {r for k, r, _ in said if k == "world_back"} == {"R", "F1", "F2"}
    assert not [k for k, _, _ in said if k == "robot_failed"]  # the world's own stop is not the robots' fault
    assert doc["contacts"] == 0 and doc["converged"]
