from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from deploy.scenario import Scenario, bundled, load_scenario


def scenario(name: str, *overrides: str, controller: str | None = None) -> Scenario:
    return load_scenario(bundled(name), overrides, controller)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)


class Fleet:
    """Processes a test starts, tagged by a unique fleet name so that every one of them, including the
    launcher's grandchildren, can be found and killed at teardown even when the test fails."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.started: list[subprocess.Popen[str]] = []

    def cli(self, *args: str, **popen: Any) -> subprocess.Popen[str]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            **popen,
        )
        self.started.append(proc)
        return proc

    def pids(self) -> list[int]:
        """Every live process whose command line carries this fleet's name."""
        found = []
        for entry in os.listdir("/proc"):
            if not entry.isdigit() or int(entry) == os.getpid():
                continue
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    argv = f.read().split(b"\0")
                with open(f"/proc/{entry}/stat", "rb") as f:
                    state = f.read().rsplit(b")", 1)[1].split()[0]
            except OSError:
                continue
            if self.name.encode() in argv and state != b"Z":
                found.append(int(entry))
        return found

    def cleanup(self) -> None:
        for proc in self.started:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=30)
        for pid in self.pids():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def fleet(request: pytest.FixtureRequest) -> Iterator[Fleet]:
    name = "t" + hashlib.sha1(request.node.nodeid.encode()).hexdigest()[:10] + f"{os.getpid() % 1000}"
    f = Fleet(name)
    try:
        yield f
    finally:
        f.cleanup()
