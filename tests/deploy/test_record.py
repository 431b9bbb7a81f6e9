"""The recorder: kill -9 loses at most its flush interval, and what it wrote before is readable."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.records import Message
from mcap.stream_reader import StreamReader

from formation.analysis.log import FLUSH_INTERVAL, read_run
from formation.deploy.record import END_GRACE, END_LIMIT, END_TAIL, _ended
from formation.deploy.scenario import bundled
from formation.protocol.keys import FleetKeys
from formation.protocol.transport import ZenohOptions, free_port, open_session
from formation.protocol.wire import decode_truth
from formation.world.node import RECORDER_LAG
from tests.conftest import Fleet
from tests.deploy.test_launch import role_pids, wait_for_truth


def last_log_time(path: Path) -> int:
    last = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    last = max(last, record.log_time)
        except (McapError, EOFError, ValueError):
            pass
    return last


def test_after_the_end_the_recorder_stops_once_all_left_and_quiet_else_after_the_grace_or_the_limit() -> None:
    heard, limit = 100.0, 100.0 + END_LIMIT
    assert _ended(True, heard + END_TAIL / 2, heard, limit) == ""  # all left, but the launcher may still speak
    assert _ended(True, heard + 2 * END_TAIL, heard, limit) == "every robot left"
    assert _ended(False, heard + 2 * END_TAIL, heard, limit) == ""  # one still to leave (or failed)
    assert _ended(False, heard + 2 * END_GRACE, heard, limit) == f"nothing heard for {END_GRACE:g} s"
    assert _ended(False, limit + 1.0, limit + 0.5, limit) == f"{END_LIMIT:g} s after the end"  # a flood never quiet
    assert _ended(False, heard, None, limit) == ""


@pytest.mark.process
def test_kill_9_of_the_recorder_loses_at_most_one_flush_interval(fleet: Fleet, tmp_path: Path) -> None:
    log_path = tmp_path / "run.mcap"
    run = fleet.cli(
        "run", str(bundled("column")), "--clock", "realtime", "--quiet", "--set", "run.duration=30",
        "--out", str(log_path), "--fleet", fleet.name,
    )  # fmt: skip
    wait_for_truth(log_path, 100)
    time.sleep(2.0)
    (recorder,) = [pid for pid in fleet.pids() if b"record" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")]
    killed_at = time.time_ns()
    os.kill(recorder, signal.SIGKILL)
    _, err = run.communicate(timeout=90)
    assert run.returncode == 1 and "process failed: recorder (exit -9)" in err
    assert fleet.pids() == []
    lost = (killed_at - last_log_time(log_path)) / 1e9
    assert 0.0 <= lost <= FLUSH_INTERVAL + 0.5, f"{lost:.3f} s of samples lost"
    log = read_run(log_path)
    assert not log.complete and len(log.truths) >= 200


@pytest.mark.process
def test_a_stalled_recorder_holds_the_lockstep_world_within_the_recorder_lag(fleet: Fleet, tmp_path: Path) -> None:
    """SIGSTOP the recorder mid-run: the world stops within RECORDER_LAG ticks of the recorder's last report (not
    when the recorder's queue, 1 200 ticks of the column, fills), and goes on when the recorder does."""
    log_path, endpoint = tmp_path / "run.mcap", f"tcp/127.0.0.1:{free_port()}"
    run = fleet.cli(
        "run", str(bundled("column")), "--quiet", "--set", "run.duration=60", "--json", "--listen", endpoint,
        "--out", str(log_path), "--fleet", fleet.name,
    )  # fmt: skip
    keys = FleetKeys(fleet.name)
    with open_session(ZenohOptions("client", (endpoint,), fleet=fleet.name).config()) as session:
        truths = session.declare_subscriber(keys.truth, zenoh.handlers.FifoChannel(1 << 16))

        def newest(wait: float) -> int:
            """The newest tick of ground truth heard within `wait` seconds."""
            tick, until = -1, time.monotonic() + wait
            while time.monotonic() < until:
                while (sample := truths.try_recv()) is not None:
                    tick = max(tick, decode_truth(sample.payload.to_bytes()).tick)
                time.sleep(0.01)
            return tick

        wait_for_truth(log_path, 100)
        (recorder,) = role_pids(fleet, "record")
        os.kill(recorder, signal.SIGSTOP)
        try:
            # Both waits together stay under the robots' 3 s world timeout, so that they keep quiet.
            stopped_at = newest(0.05)
            held_at = newest(2.0)
            assert held_at - stopped_at <= 2 * RECORDER_LAG + 50, (stopped_at, held_at)
            assert newest(0.5) in (-1, held_at)  # held: nothing new for half a second
        finally:
            os.kill(recorder, signal.SIGCONT)
        out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    assert json.loads(out)["ticks"] == 6000 and len(read_run(log_path).truths) == 6000
