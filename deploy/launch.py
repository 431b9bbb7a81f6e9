"""`formation run`: the recorder, the world and one process per robot, launched and shut down together.

Children are started with subprocess (Zenoh is not fork-safe), each in its own session so that a
terminal's Ctrl-C reaches only the launcher, which then stops them in order: robots and world first,
the recorder last so that it records until the end and finishes its file.
"""

from __future__ import annotations

import contextlib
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

from analysis.log import read_run, segment_path
from analysis.report import summary_from_log
from deploy.scenario import Scenario
from protocol.transport import free_port
from world.faults import Fault

WORLD_LOSS_GRACE = 5.0
"""Seconds the run goes on after the world was killed, so that the robots' reaction is recorded."""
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
    injected: set[subprocess.Popen[bytes]] = field(default_factory=set)
    """Processes the fault plan killed: their exit is not a failure of the run."""
    segments: int = 0
    _endpoint: str = ""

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
        self._endpoint = endpoint = self.listen or f"tcp/127.0.0.1:{free_port()}"
        self._spawn_recorder(self.out)
        common = self._common()
        self._spawn("world", ["world", "--clock", self.clock, "--listen", endpoint, "--await", "recorder", *common])
        for rid in self.scenario.ids:
            self._spawn_agent(rid)
        return endpoint

    def _spawn_recorder(self, out: Path) -> None:
        recorder = ["record", "--out", str(out), "--clock", self.clock, "--connect", self._endpoint]
        self._spawn("recorder", [*recorder, *self._common()])

    def _spawn_agent(self, rid: str) -> None:
        self._spawn(rid, ["agent", "--id", rid, "--connect", self._endpoint, "--await", "recorder", *self._common()])

    def failed_children(self) -> list[str]:
        return [
            f"{name} (exit {p.returncode})"
            for name, p in self.children.items()
            if p.returncode not in (None, 0) and p not in self.injected
        ]

    def wait(self, monitor: Monitor | None = None, poll: float = 0.05) -> bool:
        """Wait for the world to finish; False if a child failed or a signal asked us to stop first."""
        pending = sorted(self.scenario.process_faults, key=lambda f: f.at)
        resume: list[tuple[float, Fault]] = []
        wall_resume: list[tuple[float, Fault]] = []
        world_lost_at = None
        while True:
            if self.interrupted:
                return False
            for p in self.children.values():
                p.poll()
            if self.failed_children():
                return False
            world = self.children["world"]
            if world.returncode == 0:
                return True
            if world in self.injected:
                world_lost_at = world_lost_at or time.monotonic()
                if time.monotonic() - world_lost_at > WORLD_LOSS_GRACE:
                    return True
            if monitor is not None:
                t = monitor.t
                while pending and pending[0].at <= t:
                    fault = pending.pop(0)
                    self._inject(fault, monitor)
                    if fault.kind == "freeze":
                        resume.append((fault.at + fault.hold, fault))
                    elif fault.kind == "world-loss" and fault.hold:
                        wall_resume.append((time.monotonic() + fault.hold, fault))
                for due, fault in list(wall_resume):
                    if due <= time.monotonic():
                        wall_resume.remove((due, fault))
                        self._signal("world", signal.SIGCONT)
                        monitor.event("fault", "", f"world back: SIGCONT after {fault.hold:g} s")
                for due, fault in list(resume):
                    if due <= t:
                        resume.remove((due, fault))
                        self._signal(fault.robot, signal.SIGCONT)
                        monitor.event("fault", fault.robot, f"freeze over: SIGCONT after {fault.hold:g} s")
            time.sleep(poll)

    def _signal(self, name: str, sig: signal.Signals) -> None:
        p = self.children.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(sig)

    def _inject(self, fault: Fault, monitor: Monitor) -> None:
        """Carry out a process fault on the real processes, and say so in the log."""
        target = fault.robot
        if fault.kind == "leader-loss":
            target = monitor.reference or self.scenario.leader.id
        if fault.kind == "world-loss" and fault.hold:
            self._signal("world", signal.SIGSTOP)
        elif fault.kind in ("crash", "leader-loss", "restart", "world-loss", "recorder-loss"):
            name = {"world-loss": "world", "recorder-loss": "recorder"}.get(fault.kind, target)
            p = self.children[name]
            if p.poll() is None:
                self.injected.add(p)
                p.kill()
                p.wait()
            if fault.kind == "restart":
                self._spawn_agent(target)
            elif fault.kind == "recorder-loss":
                self.segments += 1
                self._spawn_recorder(segment_path(self.out, self.segments))
        elif fault.kind == "freeze":
            self._signal(target, signal.SIGSTOP)
        monitor.event("fault", target if fault.kind not in ("world-loss", "recorder-loss") else "", fault.describe())

    def stop(self, graceful: bool) -> None:
        """Stop every child: robots and world first, the recorder last. Nothing is left running."""
        order = [name for name in self.children if name != "recorder"] + ["recorder"]
        for name in order:
            p = self.children[name]
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGCONT)  # a frozen child cannot act on SIGTERM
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


class Monitor(threading.Thread):
    """The launcher's view of the bus: simulated time, robots alive, modes and the current reference from
    the ground truth; optionally a live status line; and the channel for the launcher's own fault events."""

    def __init__(self, endpoint: str, scenario: Scenario, fleet: str, show: bool) -> None:
        super().__init__(name="monitor", daemon=True)
        self.endpoint, self.scenario, self.fleet, self.show = endpoint, scenario, fleet, show
        self.latest: bytes | None = None
        self.t = -1.0
        self.reference = ""
        self.stopping = threading.Event()
        self.ready = threading.Event()
        self.outbox: list[tuple[str, str, str]] = []

    def event(self, kind: str, robot: str, detail: str) -> None:
        self.outbox.append((kind, robot, detail))

    def run(self) -> None:
        import json

        import zenoh

        from protocol.keys import FleetKeys
        from protocol.messages import Event
        from protocol.wire import decode_truth, encode_event, encode_stamp

        keys = FleetKeys(self.fleet)
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        cfg.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        priorities = self.scenario.priorities
        total = self.scenario.run.ticks * self.scenario.run.dt

        def keep(sample: Any) -> None:
            self.latest = sample.payload.to_bytes()

        with zenoh.open(cfg) as session:
            sub = session.declare_subscriber(keys.truth, keep)
            self.ready.set()
            while not self.stopping.wait(0.02):
                while self.outbox:
                    kind, robot, detail = self.outbox.pop(0)
                    e = Event(kind, max(self.t, 0.0), robot, detail)
                    session.put(keys.event(kind, robot), encode_event(e), attachment=encode_stamp(e.t))
                if self.latest is None:
                    continue
                try:
                    truth = decode_truth(self.latest)
                except ValueError:
                    continue
                self.t = truth.t
                alive = [rid for rid, live in zip(truth.ids, truth.live, strict=True) if live]
                self.reference = min(alive, key=lambda rid: priorities[rid]) if alive else ""
                if self.show:
                    modes = " ".join(f"{rid}:{m}" for rid, m in zip(truth.ids, truth.modes, strict=True))
                    line = f"t = {truth.t:7.2f} / {total:g} s  alive {len(alive)}/{len(truth.ids)}  {modes}"
                    sys.stderr.write("\r" + line[:160].ljust(80))
                    sys.stderr.flush()
            sub.undeclare()
        if self.show:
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
        if launch.progress or launch.scenario.process_faults:
            progress = Monitor(endpoint, launch.scenario, launch.fleet, launch.progress)
            progress.start()
        finished = launch.wait(progress)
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
