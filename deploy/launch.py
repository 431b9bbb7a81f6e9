"""`formation run`: the recorder, the world and one process per robot, launched and shut down together.

Children are started with subprocess (Zenoh is not fork-safe), each in its own session so that a
terminal's Ctrl-C reaches only the launcher, which then stops them in order: robots and world first,
the recorder last so that it records until the end and finishes its file.
"""

from __future__ import annotations

import datetime
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis.log import read_run
from analysis.report import summary_from_log
from deploy.scenario import Scenario
from protocol.transport import free_port

STOP_TIMEOUT = 10.0
"""Seconds a child gets to exit by itself, and again after SIGTERM, before SIGKILL."""


def default_log_path() -> Path:
    return Path("runs") / f"{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}.mcap"


@dataclass
class Launch:
    scenario: Scenario
    scenario_path: str
    overrides: Sequence[str]
    fault_specs: Sequence[str]
    controller: str | None
    clock: str
    out: Path
    listen: str | None = None
    fleet: str = "default"
    progress: bool = False
    children: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    interrupted: str = ""

    @property
    def endpoint(self) -> str:
        return self.listen or f"tcp/127.0.0.1:{free_port()}"

    def _common(self) -> list[str]:
        args = ["--scenario", self.scenario_path, "--fleet", self.fleet]
        for item in self.overrides:
            args += ["--set", item]
        if self.controller:
            args += ["--controller", self.controller]
        for spec in self.fault_specs:
            args += ["--fault", spec]
        return args

    def _spawn(self, name: str, argv: list[str]) -> None:
        self.children[name] = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", *argv], stdin=subprocess.DEVNULL, start_new_session=True
        )

    def start(self) -> str:
        endpoint = self.endpoint
        common = self._common()
        recorder = ["record", "--out", str(self.out), "--clock", self.clock]
        self._spawn("recorder", [*recorder, "--connect", endpoint, *common])
        self._spawn("world", ["world", "--clock", self.clock, "--listen", endpoint, "--await", "recorder", *common])
        for rid in self.scenario.ids:
            self._spawn(rid, ["agent", "--id", rid, "--connect", endpoint, "--await", "recorder", *common])
        return endpoint

    def failed_children(self) -> list[str]:
        return [f"{name} (exit {p.returncode})" for name, p in self.children.items() if p.returncode not in (None, 0)]

    def wait(self, poll: float = 0.05) -> bool:
        """Wait for the world to finish; False if a child failed or a signal asked us to stop first."""
        world = self.children["world"]
        while True:
            if self.interrupted:
                return False
            for p in self.children.values():
                p.poll()
            if self.failed_children():
                return False
            if world.returncode == 0:
                return True
            time.sleep(poll)

    def stop(self, graceful: bool) -> None:
        """Stop every child: robots and world first, the recorder last. Nothing is left running."""
        order = [name for name in self.children if name != "recorder"] + ["recorder"]
        for name in order:
            p = self.children[name]
            if p.poll() is None and not graceful:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(STOP_TIMEOUT)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


class Progress(threading.Thread):
    """A live status line (simulated time, robots alive, modes) from the ground truth on the bus."""

    def __init__(self, endpoint: str, fleet: str, ticks: int, dt: float) -> None:
        super().__init__(name="progress", daemon=True)
        self.endpoint, self.fleet, self.ticks, self.dt = endpoint, fleet, ticks, dt
        self.latest: bytes | None = None
        self.stopping = threading.Event()
        self.ready = threading.Event()

    def run(self) -> None:
        import json

        import zenoh

        from protocol.keys import FleetKeys
        from protocol.wire import decode_truth

        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        cfg.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))

        def keep(sample: Any) -> None:
            self.latest = sample.payload.to_bytes()

        with zenoh.open(cfg) as session:
            sub = session.declare_subscriber(FleetKeys(self.fleet).truth, keep)
            self.ready.set()
            while not self.stopping.wait(0.2):
                if self.latest is None:
                    continue
                try:
                    truth = decode_truth(self.latest)
                except ValueError:
                    continue
                modes = " ".join(f"{rid}:{m}" for rid, m in zip(truth.ids, truth.modes, strict=True))
                alive = sum(truth.live)
                line = f"t = {truth.t:7.2f} / {self.ticks * self.dt:g} s  alive {alive}/{len(truth.ids)}  {modes}"
                sys.stderr.write("\r" + line[:160].ljust(80))
                sys.stderr.flush()
            sub.undeclare()
        sys.stderr.write("\n")

    def close(self) -> None:
        self.stopping.set()
        self.join(3.0)


def run_launch(launch: Launch, window: tuple[float, float] | None = None) -> tuple[int, dict[str, Any] | None]:
    """Run everything to the end; returns the exit code and the summary (None if there is no log)."""

    def on_signal(signum: int, frame: object) -> None:
        launch.interrupted = signal.Signals(signum).name

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = None
    try:
        endpoint = launch.start()
        if launch.progress:
            progress = Progress(endpoint, launch.fleet, launch.scenario.run.ticks, launch.scenario.run.dt)
            progress.start()
        finished = launch.wait()
        if progress is not None:
            progress.close()
            progress = None
        launch.stop(graceful=finished)
    finally:
        if progress is not None:
            progress.close()
        for p in launch.children.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for s, handler in previous.items():
            signal.signal(s, handler)
    failures = launch.failed_children()
    summary = None
    if launch.out.exists():
        log = read_run(launch.out)
        if log.truths:
            summary = summary_from_log(launch.scenario, log, window)
    if launch.interrupted:
        return 130, summary
    return (1 if failures or not finished else 0), summary
