"""The hosts profile: routers started by hand, clients given several of them, failing over when one dies."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from formation.analysis.log import NotALogError, read_run
from formation.deploy.scenario import bundled
from formation.protocol.transport import ZenohOptions, free_port
from tests.conftest import Fleet, wait_for_router

COLUMN = str(bundled("column"))


def _under_way(log: Path) -> bool:
    try:
        return bool(read_run(log).truths)
    except (FileNotFoundError, NotALogError):  # not yet written, or not flushed yet
        return False


@pytest.mark.process
def test_the_clients_fail_over_to_a_second_router_when_the_first_dies(fleet: Fleet, tmp_path: Path) -> None:
    first, second = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    router = fleet.cli("router", "--profile", "hosts", "--listen", first, "--fleet", fleet.name)
    wait_for_router(ZenohOptions("client", (first,)))
    fleet.cli("router", "--profile", "hosts", "--listen", second, "--connect", first, "--fleet", fleet.name,
              "--name", "router2")  # fmt: skip
    wait_for_router(ZenohOptions("client", (second,)))
    log = tmp_path / "run.mcap"
    run = fleet.cli(
        "run", COLUMN, "--profile", "hosts", "--connect", first, "--connect", second, "--fleet", fleet.name,
        "--set", "run.duration=60", "--json", "--quiet", "--out", str(log),
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not _under_way(log):  # the run is under way, through the first router
        assert time.monotonic() < deadline and run.poll() is None, "the run did not start"
        time.sleep(0.2)
    router.send_signal(signal.SIGKILL)
    killed_at = len(read_run(log).truths)
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    doc = json.loads(out)
    assert doc["contacts"] == 0 and doc["converged"]
    # The rest of the run went through the second router: the world ended it, the recorder logged it.
    assert router.poll() is not None and killed_at < 5000
    recorded = read_run(log)
    assert recorded.complete and len(recorded.truths) >= 5900 and any(e.kind == "end" for e in recorded.events)
