"""The recorder: kill -9 loses at most its flush interval, and what it wrote before is readable."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.records import Message
from mcap.stream_reader import StreamReader

from formation.analysis.log import FLUSH_INTERVAL, read_run
from formation.deploy.scenario import bundled
from tests.conftest import Fleet
from tests.deploy.test_launch import wait_for_truth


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
