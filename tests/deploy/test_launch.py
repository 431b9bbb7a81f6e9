"""`formation run`: real processes on free loopback ports, real signals, real MCAP files."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from analysis.log import read_run
from deploy.scenario import bundled
from protocol.transport import free_port
from tests.conftest import Fleet

COLUMN = str(bundled("column"))


def truth_payloads(path: Path) -> list[bytes]:
    with open(path, "rb") as f:
        return [m.data for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith("/world/truth")]


def wait_for_truth(path: Path, count: int, timeout: float = 60.0) -> None:
    """Until the recorder has flushed `count` ground-truth samples (read from its unfinished file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and len(read_run(path).truths) >= count:
            return
        time.sleep(0.2)
    raise AssertionError(f"{path} never reached {count} ground-truth samples")


def test_lockstep_run_is_the_simulation_summary_and_truth_byte_for_byte(fleet: Fleet, tmp_path: Path) -> None:
    run_log, sim_log = tmp_path / "run.mcap", tmp_path / "sim.mcap"
    run = fleet.cli("run", COLUMN, "--json", "--quiet", "--out", str(run_log), "--fleet", fleet.name)
    sim = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "simulate", COLUMN, "--json", "--out", str(sim_log)],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    out, err = run.communicate(timeout=480)
    assert run.returncode == 0, err
    ran, simulated = json.loads(out), json.loads(sim.stdout)
    assert ran.pop("wall_time") > 0 and simulated.pop("wall_time") > 0
    assert ran == simulated
    ran_truth, sim_truth = truth_payloads(run_log), truth_payloads(sim_log)
    assert len(ran_truth) == 20000
    assert ran_truth == sim_truth

    processes = read_run(run_log).processes
    robots = {rid: processes[rid] for rid in ("R", "F1", "F2")}
    pids = [p["pid"] for p in robots.values()] + [processes["world"]["pid"], processes["recorder"]["pid"]]
    assert len(set(pids)) == 5, processes
    assert all(p["role"] == "agent" and p["host"] == socket.gethostname() for p in robots.values())


def test_sigint_mid_run_stops_every_process_and_finishes_the_log(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "run.mcap"
    run = fleet.cli("run", COLUMN, "--quiet", "--out", str(log_path), "--fleet", fleet.name)
    wait_for_truth(log_path, 200)
    assert len(fleet.pids()) >= 6  # launcher, recorder, world and three robots
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    assert "interrupted by SIGINT" in err
    assert fleet.pids() == []
    log = read_run(log_path)
    assert log.complete, "the recorder must finish the file (summary and footer) on shutdown"
    assert 200 <= len(log.truths) < 20000


def test_a_crashed_robot_makes_the_launcher_fail_and_stop_the_rest(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "run.mcap"
    run = fleet.cli("run", COLUMN, "--quiet", "--out", str(log_path), "--fleet", fleet.name)
    wait_for_truth(log_path, 100)
    f2 = [pid for pid in fleet.pids() if b"F2" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")]
    assert len(f2) == 1
    os.kill(f2[0], signal.SIGKILL)
    _, err = run.communicate(timeout=90)
    assert run.returncode == 1
    assert "process failed: F2 (exit -9)" in err
    assert fleet.pids() == []
    assert read_run(log_path).complete


def test_realtime_run_keeps_wall_time_and_reports_latency(fleet: Fleet, tmp_path: Path) -> None:
    run = fleet.cli(
        "run", COLUMN, "--clock", "realtime", "--json", "--quiet", "--set", "run.duration=6",
        "--out", str(tmp_path / "rt.mcap"), "--fleet", fleet.name,
    )  # fmt: skip
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    doc = json.loads(out)
    assert doc["ticks"] == 600
    assert doc["wall_time"] == pytest.approx(6.0, rel=0.05)
    assert 0.0 < doc["latency"]["p50"] <= doc["latency"]["p99"] < 0.5
    assert isinstance(doc["missed_ticks"], int) and 0 <= doc["missed_ticks"] <= 600 * 3


PLAIN_SUBSCRIBER = """
import json, sys, time, msgpack, zenoh
cfg = zenoh.Config()
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
counts, bad = {}, 0
with zenoh.open(cfg) as session:
    sub = session.declare_subscriber("formation/**", zenoh.handlers.FifoChannel(1 << 18))
    print("ready", flush=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        try:
            doc = msgpack.unpackb(sample.payload.to_bytes())
            kind = doc["type"] if isinstance(doc, dict) and doc.get("version") == 1 else "?"
        except Exception:
            kind = "?"
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "event" and doc.get("kind") == "end":
            break
print(json.dumps(counts))
"""


def test_a_plain_zenoh_subscriber_decodes_every_payload_with_msgpack_alone(fleet: Fleet, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script = tmp_path / "plain.py"
    script.write_text(PLAIN_SUBSCRIBER)
    listener = subprocess.Popen(
        [sys.executable, str(script), endpoint, fleet.name], stdout=subprocess.PIPE, text=True, cwd=tmp_path
    )
    fleet.started.append(listener)
    run = fleet.cli(
        "run", COLUMN, "--quiet", "--listen", endpoint, "--set", "run.duration=10",
        "--out", str(tmp_path / "run.mcap"), "--fleet", fleet.name,
    )  # fmt: skip
    _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    out, _ = listener.communicate(timeout=60)
    counts = json.loads(out.splitlines()[-1])
    assert "?" not in counts, counts
    assert counts["truth"] > 500 and counts["obs"] > 1500 and counts["pose"] > 1500 and counts["cmd"] > 1500
    assert counts["event"] >= 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "missing.toml"], "missing.toml: <file>: no such file"),
        (["agent", "--id", "NOPE", "--scenario", COLUMN], "robots: no robot with id 'NOPE'"),
        (["run", COLUMN, "--set", "run.dt=-1"], "run.dt"),
        (["world", "--scenario", COLUMN, "--cfg", "nonsense"], "--cfg: nonsense: must be KEY:VALUE"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(fleet: Fleet, args: list[str], message: str) -> None:
    proc = fleet.cli(*args, "--fleet", fleet.name)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert err.count("\n") == 1 and message in err, err
