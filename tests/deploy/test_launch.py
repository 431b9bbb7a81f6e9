"""`formation run`: real processes on free loopback ports, real signals, real MCAP files."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from formation.analysis.log import NotALogError, read_run
from formation.analysis.report import motion_fields
from formation.deploy.launch import WORLD_LOSS_GRACE
from formation.deploy.scenario import bundled
from formation.protocol.transport import ZenohOptions, free_port, open_session
from formation.protocol.wire import VERSION, VERSIONS
from tests.conftest import Cli, Fleet, wait_for_router

pytestmark = pytest.mark.process
COLUMN = str(bundled("column"))


def truth_payloads(path: Path) -> list[bytes]:
    with open(path, "rb") as f:
        return [m.data for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith("/world/truth")]


def wait_for_truth(path: Path, count: int, timeout: float = 120.0) -> None:
    """Until the recorder has flushed `count` ground-truth samples (read from its unfinished file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(NotALogError):  # nothing flushed yet
            if path.exists() and len(read_run(path).truths) >= count:
                return
        time.sleep(0.2)
    raise AssertionError(f"{path} never reached {count} ground-truth samples")


def role_pids(fleet: Fleet, *roles: str) -> list[int]:
    """The fleet's processes whose command line names one of these subcommands (router, world, record, agent)."""
    wanted = {role.encode() for role in roles}
    found = []
    for pid in fleet.pids():
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:  # it ended since fleet.pids() saw it
            continue
        if wanted.intersection(argv):
            found.append(pid)
    return found


def switches_and_settling(summary: str) -> dict[str, tuple[int, float | None]]:
    return {rid: (r["mode_switches"], r["settling_time"]) for rid, r in json.loads(summary)["robots"].items()}


def test_lockstep_run_is_the_simulation_summary_and_truth_byte_for_byte(fleet: Fleet, cli: Cli, tmp_path: Path) -> None:
    run_log, sim_log = tmp_path / "run.mcap", tmp_path / "sim.mcap"
    # 60 of the column's 200 s: every mode switch and the followers' settling fall inside (checked below
    # against the whole 200 s simulation).
    short = ("--set", "run.duration=60")
    run = fleet.cli("run", COLUMN, *short, "--json", "--quiet", "--out", str(run_log), "--fleet", fleet.name)
    sim = cli("simulate", COLUMN, *short, "--json", "--out", str(sim_log))
    assert sim.returncode == 0, sim.stderr
    whole = cli("simulate", COLUMN, "--json")
    assert switches_and_settling(sim.stdout) == switches_and_settling(whole.stdout)
    assert json.loads(sim.stdout)["converged"]
    out, err = run.communicate(timeout=480)
    assert run.returncode == 0, err
    ran, simulated = json.loads(out), json.loads(sim.stdout)
    assert motion_fields(ran) == motion_fields(simulated)
    ran_truth, sim_truth = truth_payloads(run_log), truth_payloads(sim_log)
    assert len(ran_truth) == ran["ticks"] == round(ran["duration"] / ran["dt"])
    assert ran_truth == sim_truth

    log = read_run(run_log)
    # The recorder stopped once every robot said it left, which is the last sample each robot sent.
    assert log.ended == "every robot left"
    last_sent: dict[str, tuple[int, int, str]] = {}
    with run_log.open("rb") as f:
        for k, (_, channel, message) in enumerate(make_reader(f).iter_messages(log_time_order=False)):
            parts = channel.topic.split("/")
            if parts[2] in ("robot", "left"):
                last_sent[parts[3]] = max(last_sent.get(parts[3], (0, 0, "")), (message.log_time, k, parts[2]))
    assert {rid: kind for rid, (_, _, kind) in last_sent.items()} == {"R": "left", "F1": "left", "F2": "left"}

    processes = log.processes
    robots = {rid: processes[rid] for rid in ("R", "F1", "F2")}
    pids = [p["pid"] for p in robots.values()] + [processes["world"]["pid"], processes["recorder"]["pid"]]
    assert len(set(pids)) == 5, processes
    assert all(p["role"] == "agent" and p["host"] == socket.gethostname() for p in robots.values())


def test_sigint_mid_run_stops_every_process_and_finishes_the_log(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "run.mcap"
    # The window holds none of the ticks run before the signal: the summary then falls back to the default one.
    run = fleet.cli("run", COLUMN, "--quiet", "--window", "150", "200", "--out", str(log_path), "--fleet", fleet.name)
    wait_for_truth(log_path, 200)
    assert len(fleet.pids()) >= 7  # launcher, router, recorder, world and three robots
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    assert "interrupted by SIGINT" in err and "Traceback" not in err
    assert " of 200 s simulated in " in out.splitlines()[0], out
    assert fleet.pids() == []
    log = read_run(log_path)
    assert log.complete, "the recorder must finish the file (summary and footer) on shutdown"
    assert 200 <= len(log.truths) < 20000


def _wait_until(condition, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)


@pytest.mark.parametrize(("phase", "sig"), [("start-up", signal.SIGTERM), ("start-up", signal.SIGINT)])
def test_a_signal_at_start_up_exits_130_without_a_traceback(
    fleet: Fleet, tmp_path: Path, phase: str, sig: signal.Signals
) -> None:
    log_path = tmp_path / "run.mcap"
    run = fleet.cli("run", COLUMN, "--quiet", "--set", "run.duration=2", "--out", str(log_path), "--fleet", fleet.name)
    _wait_until(lambda: role_pids(fleet, "record"))  # the launcher is spawning its children
    run.send_signal(sig)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    assert "Traceback" not in err and f"interrupted by {sig.name}" in err
    assert fleet.pids() == []


def test_a_signal_while_the_launcher_waits_for_a_hung_recorder_exits_130_and_the_file_is_finished(
    fleet: Fleet, tmp_path: Path
) -> None:
    log_path, endpoint = tmp_path / "run.mcap", f"tcp/127.0.0.1:{free_port()}"
    # F2 crashed never says it left: the recorder then listens on for END_GRACE after the world's end.
    run = fleet.cli(
        "run", COLUMN, "--quiet", "--set", "run.duration=20", "--out", str(log_path), "--fleet", fleet.name,
        "--listen", endpoint, "--fault", "crash robot=F2 at=10",
    )  # fmt: skip
    (recorder,) = _wait_for(lambda: role_pids(fleet, "record"))
    ended = threading.Event()

    def freeze(_sample: object) -> None:
        # Frozen within its END_GRACE, the recorder never exits by itself.
        os.kill(recorder, signal.SIGSTOP)
        ended.set()

    options = ZenohOptions(mode="client", connect=(endpoint,), fleet=fleet.name)
    wait_for_router(options)
    with open_session(options.config()) as session:
        session.declare_subscriber(options.keys.event("end"), freeze)
        assert ended.wait(120), "the world never announced the end of the run"
    _wait_until(lambda: not role_pids(fleet, "world"))
    time.sleep(0.5)  # the launcher is now waiting for the recorder
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 130, err
    assert "Traceback" not in err and "interrupted by SIGINT" in err
    assert fleet.pids() == []
    assert read_run(log_path).complete  # continued and asked to finish, the recorder finished its file


def _wait_for(found, timeout: float = 60.0):  # type: ignore[no-untyped-def]
    """Until `found()` returns something non-empty; returns it."""
    deadline = time.monotonic() + timeout
    while not (value := found()):
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)
    return value


def test_the_children_die_with_the_launcher_even_after_sigkill(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "run.mcap"
    run = fleet.cli("run", COLUMN, "--quiet", "--out", str(log_path), "--fleet", fleet.name)
    wait_for_truth(log_path, 100)
    assert len(fleet.pids()) == 7  # launcher, router, recorder, world and three robots
    run.kill()
    run.communicate(timeout=30)
    _wait_until(lambda: fleet.pids() == [], timeout=30)
    # The recorder was asked (SIGTERM) rather than killed: its file is finished.
    assert read_run(log_path).complete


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


def test_after_a_world_loss_the_graceful_stop_takes_at_most_5_s(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "run.mcap"
    run = fleet.cli(
        "run", COLUMN, "--quiet", "--set", "run.duration=60", "--fault", "world-loss at=3",
        "--out", str(log_path), "--fleet", fleet.name,
    )  # fmt: skip
    _wait_until(lambda: role_pids(fleet, "world"))
    _wait_until(lambda: not role_pids(fleet, "world"), timeout=120)
    lost = time.monotonic()
    _, err = run.communicate(timeout=60)
    stopping = time.monotonic() - lost - WORLD_LOSS_GRACE
    assert run.returncode == 0, err
    assert stopping <= 5.0, f"the stop took {stopping:.1f} s after the grace period"
    assert fleet.pids() == [] and read_run(log_path).complete


def test_realtime_run_keeps_the_wall_clock_and_accounts_for_every_robot_tick(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "rt.mcap"
    run = fleet.cli(
        "run", COLUMN, "--clock", "realtime", "--json", "--quiet", "--set", "run.duration=6",
        "--out", str(log_path), "--fleet", fleet.name,
    )  # fmt: skip
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    doc = json.loads(out)
    ticks = doc["ticks"]
    assert ticks == round(doc["duration"] / doc["dt"])
    # Ticks follow the wall clock: the run cannot take less wall time than it simulates.
    assert doc["wall_time"] >= doc["duration"] - doc["dt"]
    assert 0.0 < doc["latency"]["p50"] <= doc["latency"]["p99"]
    # From a robot's first answer in time on, each of its ticks is answered in time (a world/timing entry) or
    # missed (integrated under an older command); before it, a tick is missed (a late first command) or silent.
    log = read_run(log_path)
    in_time = sum(len(v) for v in log.latencies.values())
    first = [min(tick for tick, robot in log.answered if robot == rid) for rid in ("R", "F1", "F2")]
    counted = doc["missed_ticks"] + in_time
    assert sum(ticks - f for f in first) <= counted <= sum(ticks - f for f in first) + sum(first)
    # Every tick after the first had a deadline, and its observations went out after it, never before.
    lateness = doc["publish_lateness"]
    assert log.stats is not None and log.stats["publish_lateness"]["n"] == ticks - 1
    assert 0.0 <= lateness["p50"] <= lateness["p99"] <= lateness["max"]
    late = sum(len(v) for v in log.late_latencies.values())
    assert late <= doc["late_commands"] and (doc["late_latency"] is None) == (late == 0)
    assert doc["missed_answered_late"] <= min(doc["missed_ticks"], doc["late_commands"])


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
            versions_ok = isinstance(doc, dict) and doc.get("version") == VERSIONS.get(doc["type"], VERSION)
            kind = doc["type"] if versions_ok else "?"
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
    script.write_text(f"VERSION, VERSIONS = {VERSION!r}, {VERSIONS!r}\n{PLAIN_SUBSCRIBER}")
    listener = subprocess.Popen(
        [sys.executable, str(script), endpoint, fleet.name], stdout=subprocess.PIPE, text=True, cwd=tmp_path
    )
    fleet.started.append(listener)
    # On the wall clock: a lockstep run can be through most of its 1000 ticks before the listener has joined (it got
    # 266 truths once, on a slow machine); over 10 s of real time joining late costs a second at most.
    run = fleet.cli(
        "run", COLUMN, "--quiet", "--listen", endpoint, "--set", "run.duration=10", "--clock", "realtime",
        "--out", str(tmp_path / "run.mcap"), "--fleet", fleet.name,
    )  # fmt: skip
    _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    out, _ = listener.communicate(timeout=60)
    counts = json.loads(out.splitlines()[-1])
    assert "?" not in counts, counts
    # The listener joins while the run starts, so it may miss the first ticks of the 1000.
    assert counts["truth"] > 500 and counts["obs"] > 1500 and counts["pose"] > 1500 and counts["cmd"] > 1500
    assert counts["event"] >= 1 and counts["timing"] >= 1


SHADOWS = {
    "deploy.py": "import sys; open('SHADOWED', 'w').write('deploy'); sys.exit(99)\n",
    "protocol.py": "import sys; open('SHADOWED', 'w').write('protocol'); sys.exit(99)\n",
    "agents.py": "import sys; open('SHADOWED', 'w').write('agents'); sys.exit(99)\n",
    "world/__init__.py": "import sys; open('SHADOWED', 'w').write('world'); sys.exit(99)\n",
}
SHADOW_DEPENDENCY = """
import importlib, os, sys
here = os.path.dirname(os.path.abspath(__file__))
if os.environ.get("FORMATION_PARENT_PID"):  # a child of the launcher imported this instead of the real zenoh
    open(os.path.join(here, "SHADOWED"), "w").write("zenoh in " + " ".join(sys.argv))
    sys.exit(99)
# The launcher itself (started as the console script, which gets no cwd on its path) steps aside.
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]
del sys.modules["zenoh"]
sys.modules["zenoh"] = importlib.import_module("zenoh")
"""


def test_user_modules_named_like_the_layers_cannot_shadow_the_project(fleet: Fleet, cli: Cli, tmp_path: Path) -> None:
    shadow = tmp_path / "user"
    for name, text in SHADOWS.items():
        (shadow / name).parent.mkdir(parents=True, exist_ok=True)
        (shadow / name).write_text(text)
    env = {**os.environ, "PYTHONPATH": str(shadow)}
    short = ("--set", "run.duration=5", "--json")
    clean = cli("simulate", COLUMN, *short)
    shadowed = cli("simulate", COLUMN, *short, cwd=shadow, env=env)
    assert shadowed.returncode == 0, shadowed.stderr
    run = fleet.cli("run", COLUMN, *short, "--quiet", "--out", str(tmp_path / "run.mcap"), "--fleet", fleet.name,
                    cwd=shadow, env=env)  # fmt: skip
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    assert not (shadow / "SHADOWED").exists()
    expected = json.loads(clean.stdout)
    for doc in (json.loads(shadowed.stdout), json.loads(out)):
        assert motion_fields(doc) == motion_fields(expected)
    assert fleet.pids() == []


def test_the_children_import_their_dependencies_neither_from_the_cwd_nor_from_pythonpath(
    fleet: Fleet, tmp_path: Path
) -> None:
    """A `zenoh.py` where the user stands and on PYTHONPATH would be imported by a child started without
    -E -P; the children are, so the run never sees it."""
    shadow = tmp_path / "user"
    shadow.mkdir()
    (shadow / "zenoh.py").write_text(SHADOW_DEPENDENCY)
    script = Path(sys.executable).parent / "formation"
    command = [str(script)] if script.exists() else ["formation"]
    run = subprocess.run(
        [*command, "run", COLUMN, "--set", "run.duration=3", "--json", "--quiet", "--out", str(tmp_path / "r.mcap"),
         "--fleet", fleet.name],
        cwd=shadow, env={**os.environ, "PYTHONPATH": str(shadow)}, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert not (shadow / "SHADOWED").exists(), (shadow / "SHADOWED").read_text()
    assert json.loads(run.stdout)["ticks"] == 300
    assert fleet.pids() == []


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["run", "missing.toml"], 2, "missing.toml: <file>: no such file"),
        (["agent", "--id", "NOPE", "--scenario", COLUMN], 2, "robots: no robot with id 'NOPE'"),
        (["run", COLUMN, "--set", "run.dt=-1"], 2, "run.dt"),
        (["run", COLUMN, "--fleet", "a b"], 2, "--fleet: fleet: must be"),
        (["replay", "x.mcap", "--fleet", ""], 2, "--fleet: fleet: must be"),
        (["world", "--scenario", COLUMN, "--cfg", "nonsense"], 2, "--cfg: nonsense: must be KEY:VALUE"),
        (["world", "--scenario", COLUMN, "--fault", "crash robot=F1"], 2, "--fault: crash.kind: crash is a process"),
        (["simulate", COLUMN, "--fault", "freeze robot=F1 for=1"], 2, "freeze is a process fault"),
        (["analyze", COLUMN], 2, "not an MCAP file"),
        (["sweep", COLUMN, "--trials", "0"], 2, "--trials: N: must be at least 1"),
        (["sweep", COLUMN, "--vary", "loss.p=0", "--vary", "loss.p=1", "--vary", "loss.p=2"], 2, "at most two"),
        (["analyze", "nothing.mcap"], 2, "nothing.mcap: no such file"),
        (["simulate", COLUMN, "--out", "/dev/null/x/run.mcap"], 1, "cannot write"),
        (["simulate", COLUMN, "--out", "/proc/formation.mcap"], 1, "cannot write"),
    ],
)
def test_bad_input_exits_2_and_a_system_failure_exits_1_with_one_line(
    fleet: Fleet, args: list[str], code: int, message: str
) -> None:
    proc = fleet.cli(*args)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


def test_a_client_that_reaches_no_router_is_a_transport_failure(cli: Cli) -> None:
    closed = f"tcp/127.0.0.1:{free_port()}"
    quick = ("--cfg", "connect/timeout_ms:3000")  # the default 30 s wait, shortened: the same failure path
    done = cli("agent", "--id", "F1", "--scenario", COLUMN, "--mode", "client", "--connect", closed, *quick, timeout=60)
    assert done.returncode == 1, done.stderr
    assert done.stderr.count("\n") == 1 and "cannot open a zenoh session" in done.stderr


def test_thirty_robot_processes_in_lockstep_are_the_simulation_byte_for_byte(
    fleet: Fleet, cli: Cli, tmp_path: Path
) -> None:
    run_log, sim_log = tmp_path / "run.mcap", tmp_path / "sim.mcap"
    short = ("--set", "run.duration=15")
    run = fleet.cli("run", "wedge30", *short, "--json", "--quiet", "--out", str(run_log), "--fleet", fleet.name)
    sim = cli("simulate", "wedge30", *short, "--json", "--out", str(sim_log))
    assert sim.returncode == 0, sim.stderr
    out, err = run.communicate(timeout=600)
    assert run.returncode == 0, err
    ran, simulated = json.loads(out), json.loads(sim.stdout)
    assert motion_fields(ran) == motion_fields(simulated) and len(ran["robots"]) == 30
    assert truth_payloads(run_log) == truth_payloads(sim_log)
    assert fleet.pids() == []
