from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from formation.deploy.generate import START_MARGIN, random_starts, start_box
from formation.deploy.scenario import bundled
from formation.deploy.sweep import dask_executor, local_executor, parse_axis, sweep, wilson
from formation.protocol.errors import ScenarioError
from formation.protocol.transport import free_port
from tests.conftest import CLI, Cli, Fleet, scenario

SHORT = ("run.duration=15",)


def test_random_starts_are_seeded_apart_and_inside_the_box() -> None:
    base = scenario("line")
    box = start_box(base)
    first = random_starts(base, 7, 3)
    assert first == random_starts(base, 7, 3)
    assert first != random_starts(base, 7, 4) and first != random_starts(base, 8, 3)
    assert set(first) == {f.id for f in base.followers}
    gap = base.body.unsafe_distance + START_MARGIN
    points = [base.leader.pose[:2], *((x, y) for x, y, _ in first.values())]
    assert all(math.dist(a, b) > gap for i, a in enumerate(points) for b in points[i + 1 :])
    for x, y, theta in first.values():
        assert box[0] <= x <= box[1] and box[2] <= y <= box[3] and -math.pi <= theta <= math.pi


def test_the_start_box_holds_every_start_and_every_slot_with_its_padding() -> None:
    base = scenario("column")  # R at (100, 0) heading +x; slots 15 and 30 m behind it; F2 starts at (50, -15)
    assert start_box(base, pad=20.0) == (30.0, 120.0, -35.0, 20.0)


def test_wilson_interval_is_honest_at_the_ends_and_contains_the_rate() -> None:
    low, high = wilson(10, 10)
    assert high == 1.0 and low == pytest.approx(0.7225, abs=1e-4)  # the textbook 10/10 value
    low, high = wilson(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)
    for k in range(0, 21):
        low, high = wilson(k, 20)
        assert low <= k / 20 <= high
    assert wilson(0, 0) == (0.0, 1.0)


def test_axes_name_only_numeric_keys_of_channel_faults() -> None:
    axis = parse_axis("loss.p=0,0.1,0.3")
    assert (axis.label, axis.values) == ("loss.p", (0.0, 0.1, 0.3))
    for bad in ("loss.p", "loss=0.1", "crash.at=1,2", "loss.p=a,b", "nosuch.p=1"):
        with pytest.raises(ScenarioError):
            parse_axis(bad)


def test_the_document_does_not_depend_on_the_executor_or_its_worker_count() -> None:
    path = str(bundled("column"))
    one = sweep(path, [], 3, SHORT, seed=5, executor=local_executor(1))
    two = sweep(path, [], 3, SHORT, seed=5, executor=local_executor(2))
    assert one == two
    assert one["rows"][0]["contact_free_95"] == list(wilson(round(3 * one["rows"][0]["contact_free"]), 3))


def test_a_grid_point_at_zero_is_the_baseline_run() -> None:
    path = str(bundled("column"))
    base = sweep(path, [], 2, SHORT, seed=1, executor=local_executor(1))
    grid = sweep(path, [parse_axis("loss.p=0,0.5")], 2, SHORT, seed=1, executor=local_executor(1))
    assert grid["rows"][0]["faults"] == [] and grid["rows"][1]["faults"] == ["loss p=0.5"]
    assert grid["rows"][0]["min_separation"] == base["rows"][0]["min_separation"]


def test_a_fault_given_by_flag_joins_every_grid_point_as_if_written_in_the_file(tmp_path: Path) -> None:
    written = tmp_path / "lossy.toml"
    written.write_text(bundled("column").read_text() + '\n[[faults]]\nkind = "loss"\np = 0.6\n')
    axis = [parse_axis("latency.delay=0,0.3")]
    flagged = sweep(str(bundled("column")), axis, 2, SHORT, seed=2, executor=local_executor(1), faults=["loss p=0.6"])
    filed = sweep(str(written), axis, 2, SHORT, seed=2, executor=local_executor(1))
    assert [r["faults"] for r in flagged["rows"]] == [
        ["loss p=0.6", "latency delay=0"],
        ["loss p=0.6", "latency delay=0.3"],
    ]
    assert [r["min_separation"] for r in flagged["rows"]] == [r["min_separation"] for r in filed["rows"]]
    baseline = sweep(str(bundled("column")), axis, 2, SHORT, seed=2, executor=local_executor(1))
    assert [r["min_separation"] for r in baseline["rows"]] != [r["min_separation"] for r in filed["rows"]]
    with pytest.raises(ScenarioError, match=r"sweep: faults\[0\].kind: crash is a process fault"):
        sweep(str(bundled("column")), [], 1, SHORT, executor=local_executor(1), faults=["crash robot=F1 at=1"])


@pytest.mark.process
def test_a_dask_cluster_gives_the_local_table(fleet: Fleet) -> None:
    pytest.importorskip("distributed")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    # Separate processes, as on a cluster; without a nanny a worker is one process, the one started here.
    fleet.spawn(sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                "--no-dashboard")  # fmt: skip
    for k in range(2):
        fleet.spawn(sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny",
                    "--no-dashboard", "--name", f"worker-{k}")  # fmt: skip
    from distributed import Client

    with Client(address, timeout="60s") as client:
        deadline = time.monotonic() + 60
        while len(client.scheduler_info()["workers"]) < 2:
            assert time.monotonic() < deadline, "two Dask workers did not join the scheduler"
            time.sleep(0.2)
        ran_on = client.run(lambda: "up")
    assert len(ran_on) == 2
    path = str(bundled("column"))
    axes = [parse_axis("loss.p=0,0.3")]
    remote = sweep(path, axes, 3, SHORT, seed=4, executor=dask_executor(address))
    local = sweep(path, axes, 3, SHORT, seed=4, executor=local_executor(2))
    assert remote == local


@pytest.mark.process
def test_the_command_prints_rates_with_intervals_and_a_document_that_is_the_library_s(cli: Cli) -> None:
    args = ("sweep", "column", "--trials", "2", "--seed", "3", "--set", SHORT[0])
    table = cli(*args)
    assert table.returncode == 0, table.stderr
    assert "2 random starts per row (seed 3), 95 % Wilson intervals" in table.stdout
    doc = json.loads(cli(*args, "--json").stdout)
    assert doc.pop("wall_time") > 0
    assert doc == sweep(str(bundled("column")), [], 2, SHORT, seed=3, executor=local_executor(1))


def test_bad_input_is_refused_before_any_trial(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"--vary: loss.p: must be <= 1, got 2"):
        sweep(str(bundled("column")), [parse_axis("loss.p=0,2")], 1, SHORT, executor=local_executor(1))
    twice = [parse_axis("loss.p=0.1"), parse_axis("loss.p=0.3")]
    with pytest.raises(ScenarioError, match=r"--vary: loss.p: is given twice"):
        sweep(str(bundled("column")), twice, 1, SHORT, executor=local_executor(1))
    crash = tmp_path / "crash.toml"
    crash.write_text(bundled("column").read_text() + '\n[[faults]]\nkind = "crash"\nrobot = "F1"\nat = 3.0\n')
    with pytest.raises(ScenarioError, match=r"crash is a process fault"):
        sweep(str(crash), [], 1, SHORT, executor=local_executor(1))
    with pytest.raises(ScenarioError, match=r"no such file"):
        sweep(str(tmp_path / "missing.toml"), [], 1, SHORT, executor=local_executor(1))
    with pytest.raises(ScenarioError, match=r"run.duration: 1e\+08 s .* would not fit in this machine's"):
        sweep(str(bundled("column")), [], 1, ["run.duration=1e8"], executor=local_executor(1))


def _workers(pid: int) -> list[int]:
    """The live pool workers among the children of `pid` (the resource tracker is not one)."""
    found = []
    for entry in os.listdir("/proc"):
        try:
            stat = Path(f"/proc/{entry}/stat").read_bytes().rsplit(b")", 1)[1].split()
            argv = Path(f"/proc/{entry}/cmdline").read_bytes()
        except (OSError, ValueError):
            continue
        if int(stat[1]) == pid and stat[0] != b"Z" and b"spawn_main" in argv:
            found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()[0] != b"Z"
    except OSError:
        return False


@pytest.mark.process
@pytest.mark.parametrize(
    ("target", "code", "says"),
    [
        ("a worker", 1, "a sweep worker died"),
        ("the sweep", 130, "interrupted"),
        ("the process group", 130, "interrupted"),
    ],
)
def test_a_killed_worker_or_a_signal_ends_the_sweep_at_once_and_no_worker_outlives_it(
    target: str, code: int, says: str
) -> None:
    # A pool used to wait for ever for the trials of a dead worker, and to hang when a group's SIGTERM killed both.
    args = ("sweep", "column", "--trials", "40", "--engine", "python")
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(workers) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "the sweep's two workers did not start"
            time.sleep(0.1)
            workers = _workers(proc.pid)
        time.sleep(4.0)  # well into their trials, some of them done
        if target == "a worker":
            os.kill(workers[0], signal.SIGKILL)
        elif target == "the sweep":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == code and says in err and "Traceback" not in err, err
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers):
            assert time.monotonic() < deadline, "a worker outlived the sweep"
            time.sleep(0.1)
    finally:
        for pid in [proc.pid, *workers]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.communicate(timeout=30)
