"""`formation run`: the recorder, the world and one process per robot, launched and shut down together.

Children are started with subprocess (Zenoh is not fork-safe) as `python -E -P -m formation.deploy.cli`
(with `--engine compiled`, the same under -E with the compiled build first on sys.path: deploy/compiled.py),
so that neither the current directory nor PYTHON* variables can replace a project module, each in its own
session so that a terminal's Ctrl-C reaches only the launcher, which then stops them in order: robots and
world first, the recorder last so that it records until the end and finishes its file. Each child also
asks the kernel to end it when the launcher dies, even by SIGKILL.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.deploy.compiled import child_command
from formation.deploy.netns import Namespaces
from formation.deploy.scenario import Scenario
from formation.protocol.errors import InputError
from formation.protocol.stop import PARENT_ENV, STOP
from formation.protocol.transport import BLOCKING, ZenohOptions, free_port, open_session
from formation.world.faults import Fault

WORLD_LOSS_GRACE = 5.0
"""Seconds the run goes on after the world was killed, so that the robots' reaction is recorded."""
END_WAIT = 5.0
"""Seconds the children get, after the world finished its run, to exit by themselves."""
TERM_WAIT = 3.0
"""Seconds a child gets to exit after SIGTERM, before SIGKILL."""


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
    profile: str = "local"
    certs: str | None = None
    connect: tuple[str, ...] = ()
    """Routers to use instead of starting one (hosts and secure profiles); clients fail over between them."""
    netns: Namespaces | None = None
    """With --netns, every process in a network namespace of its own (deploy/netns.py)."""
    build: Path | None = None
    """With --engine compiled, the compiled build (deploy/compiled.py) every child runs on."""
    children: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    injected: set[subprocess.Popen[bytes]] = field(default_factory=set)
    """Processes the fault plan killed: their exit is not a failure of the run."""
    stopped: set[subprocess.Popen[bytes]] = field(default_factory=set)
    """Processes the launcher stopped itself (after a signal, a failure or a lost world): not failures either."""
    hung: set[subprocess.Popen[bytes]] = field(default_factory=set)
    """Processes still running after a normal end, which the launcher had to stop: failures."""
    segments: int = 0
    endpoint: str = ""
    monitor_error: str = ""
    """Why the launcher's own view of the bus failed, if it did (the run then fails)."""

    def _scenario_args(self, *, controller: bool, faults: Iterable[str]) -> list[str]:
        args = ["--scenario", self.scenario_path, "--fleet", self.fleet]
        for item in self.overrides:
            args += ["--set", item]
        if controller and self.controller:
            args += ["--controller", self.controller]
        for spec in faults:
            args += ["--fault", spec]
        return args

    def _spawn(self, name: str, argv: list[str]) -> None:
        env = {**os.environ, PARENT_ENV: str(os.getpid())}
        # `ip netns exec` execs the program in place: the child is still the launcher's own.
        prefix = self.netns.prefix(name) if self.netns is not None else []
        # A child's stdout (zenoh's own log lines among them) goes to stderr: stdout is the launcher's summary.
        self.children[name] = subprocess.Popen(
            [*prefix, *child_command(self.build), *argv],
            stdin=subprocess.DEVNULL, stdout=sys.stderr, start_new_session=True, env=env,
        )  # fmt: skip

    @property
    def zenoh(self) -> ZenohOptions:
        """The launcher's own client options (its monitor), identity `launcher`."""
        connect = self.connect or (self.endpoint,)
        return ZenohOptions(
            "client", connect, fleet=self.fleet, profile=self.profile, certs=self.certs, identity="launcher"
        )

    @property
    def _profile(self) -> list[str]:
        return ["--profile", self.profile, *(["--certs", self.certs] if self.certs else [])]

    def start(self) -> str:
        """Start the router (unless routers were given), the recorder, the world and every robot; returns the
        endpoint the clients connect to."""
        if self.connect:
            self.endpoint = self.connect[0]
        else:
            if self.netns is not None:
                self.netns.create(["router", "recorder", "world", *self.scenario.ids])
                self.endpoint = f"tcp/{self.netns.address('router')}:{free_port()}"
            else:
                scheme = "tls" if self.profile == "secure" else "tcp"
                self.endpoint = self.listen or f"{scheme}/127.0.0.1:{free_port()}"
            self._spawn("router", ["router", "--listen", self.endpoint, "--fleet", self.fleet, *self._profile])
        self._spawn_recorder(self.out)
        channel = [spec for spec, f in zip(self.fault_specs, self.scenario.flag_faults, strict=True) if f.is_channel]
        world = ["world", "--clock", self.clock, *self._client, "--await", "recorder", *self._engine]
        held = self.held_faults
        if held:  # the world waits for the launcher's view of the bus, and at each fault's tick for the fault
            world += ["--await", "launcher", *(a for f in held for a in ("--hold-fault", f.describe()))]
        self._spawn("world", [*world, *self._scenario_args(controller=False, faults=channel)])
        for rid in self.scenario.ids:
            self._spawn_agent(rid)
        return self.endpoint

    @functools.cached_property
    def held_faults(self) -> tuple[Fault, ...]:
        """Lockstep: the process faults the world holds for at their due ticks, so that each lands on the same tick
        in every run; in realtime the wall clock does not wait, and a fault lands when the launcher sees its time."""
        if self.clock != "lockstep":
            return ()
        # None is due after the last tick: the loader refuses a fault that would act after the run (parse_plan).
        return tuple(f for f in self.scenario.process_faults if f.holds_lockstep)

    @property
    def _client(self) -> list[str]:
        """Every process but the router is a client of it: a star, whoever of them is lost."""
        connect = [a for e in (self.connect or (self.endpoint,)) for a in ("--connect", e)]
        return ["--mode", "client", *connect, *self._profile]

    @property
    def _engine(self) -> list[str]:
        """What the world and the robots must be running: they refuse to start on another engine."""
        return ["--engine", "python" if self.build is None else "compiled"]

    def _spawn_recorder(self, out: Path) -> None:
        recorder = ["record", "--out", str(out), "--clock", self.clock, *self._client]
        self._spawn("recorder", [*recorder, *self._scenario_args(controller=True, faults=self.fault_specs)])

    def _spawn_agent(self, rid: str) -> None:
        agent = ["agent", "--id", rid, *self._client, "--await", "recorder", *self._engine]
        self._spawn(rid, [*agent, *self._scenario_args(controller=True, faults=())])

    def failed_children(self) -> list[str]:
        return [
            f"{name} (still running after the run ended; stopped)"
            if p in self.hung
            else f"{name} (exit {p.returncode})"
            for name, p in self.children.items()
            if (p.returncode not in (None, 0) and p not in self.injected and p not in self.stopped) or p in self.hung
        ]

    def wait(self, monitor: Monitor | None = None, poll: float = 0.05) -> bool:
        """Wait for the world to finish; False if a child failed or a signal asked us to stop first."""
        pending = sorted(self.scenario.process_faults, key=lambda f: f.at)
        resume: list[tuple[float, Fault]] = []
        wall_resume: list[tuple[float, Fault]] = []
        world_lost_at = None
        while True:
            if STOP:
                return False
            if monitor is not None and monitor.error:
                self.monitor_error = monitor.error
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
                # Every pending fault is looked at: one not yet due (a world-loss at the next tick's time) must not
                # keep back a held one behind it, which the world is waiting for.
                for fault in [f for f in pending if self._due(f, monitor)]:
                    pending.remove(fault)
                    self._inject(fault, monitor)
                    if fault.kind in ("freeze", "link-down"):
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
                        if fault.kind == "link-down" and self.netns is not None:
                            self.netns.set_link(fault.robot, up=True)
                            monitor.event("fault", fault.robot, f"link up again after {fault.hold:g} s")
                        else:
                            self._signal(fault.robot, signal.SIGCONT)
                            monitor.event("fault", fault.robot, f"freeze over: SIGCONT after {fault.hold:g} s")
            time.sleep(poll)

    def _due(self, fault: Fault, monitor: Monitor) -> bool:
        """A held fault is due once the world has finished the tick before its own (the world waits there for it);
        any other once the ground truth reaches its time."""
        if fault in self.held_faults:
            return monitor.tick + 1 >= fault.due_tick(self.scenario.run.dt)
        return fault.at <= monitor.t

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
                from formation.analysis.log import segment_path

                self.segments += 1
                self._spawn_recorder(segment_path(self.out, self.segments))
        elif fault.kind == "freeze":
            self._signal(target, signal.SIGSTOP)
        elif fault.kind == "link-down" and self.netns is not None:
            self.netns.set_link(target, up=False)
        # A held fault is at its own tick's time; another when the launcher saw it due.
        at = fault.due_tick(self.scenario.run.dt) * self.scenario.run.dt if fault in self.held_faults else None
        monitor.event(
            "fault", target if fault.kind not in ("world-loss", "recorder-loss") else "", fault.describe(), at
        )

    def stop(self) -> None:
        """Stop every child, robots and world first and the recorder last; nothing is left running.

        After a normal end the children exit by themselves (the world's end notice), and one that does not within
        END_WAIT is stopped and counted as failed; otherwise (a signal, a failed child, a lost world) they are
        sent SIGTERM at once, and SIGKILL TERM_WAIT later.
        """
        world = self.children.get("world")
        ended = world is not None and world.returncode == 0
        self._end([p for name, p in self.children.items() if name not in ("recorder", "router")], ended, END_WAIT)
        if "recorder" in self.children:
            from formation.deploy.record import END_LIMIT  # imports the log writer (mcap): only now

            # The recorder listens on after the end for what is still in flight (at most END_LIMIT).
            self._end([self.children["recorder"]], ended, END_LIMIT + END_WAIT)
        router = self.children.get("router")
        if router is not None:
            # The router carries everything to the end; it has no end of its own, so it is always stopped.
            self.stopped.add(router)
            self._end([router], False, 0.0)

    def _end(self, procs: list[subprocess.Popen[bytes]], ended: bool, patience: float) -> None:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGCONT)  # a frozen child cannot act on SIGTERM
        for sig, wait in ((None, patience if ended else 0.0), (signal.SIGTERM, TERM_WAIT), (signal.SIGKILL, TERM_WAIT)):
            running = [p for p in procs if p.poll() is None]
            if not running:
                return
            for p in running:
                if sig is not None:
                    (self.hung if ended and not STOP else self.stopped).add(p)
                    with contextlib.suppress(ProcessLookupError):
                        p.send_signal(sig)
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(p.poll() is None for p in running):
                if STOP and sig is None:
                    break  # interrupted while waiting for a normal end: stop them now
                time.sleep(0.02)


class Monitor(threading.Thread):
    """The launcher's view of the bus: simulated time, robots alive, modes and the current reference from
    the ground truth; optionally a live status line; and the channel for the launcher's own fault events."""

    def __init__(self, options: ZenohOptions, scenario: Scenario, show: bool) -> None:
        super().__init__(name="monitor", daemon=True)
        self.options, self.scenario, self.show = options, scenario, show
        self.latest: bytes | None = None
        self.t = -1.0
        self.tick = -1
        """The newest tick of ground truth seen (-1: none yet)."""
        self.reference = ""
        self.stopping = threading.Event()
        self.outbox: list[tuple[str, str, str, float | None]] = []
        self.error = ""
        """Why the monitor could not watch the bus ("" while it can): faults would go uninjected."""

    def event(self, kind: str, robot: str, detail: str, t: float | None = None) -> None:
        """Put an event of the launcher's on the bus, at time t (None: the newest ground truth's)."""
        self.outbox.append((kind, robot, detail, t))

    def run(self) -> None:

        from formation.analysis.metrics import reference_of
        from formation.protocol.messages import Event
        from formation.protocol.wire import decode_truth, encode_event, encode_stamp

        options = self.options
        keys = options.keys
        priorities = self.scenario.priorities
        total = self.scenario.run.ticks * self.scenario.run.dt

        def keep(sample: Any) -> None:
            self.latest = sample.payload.to_bytes()

        with open_session(options.config()) as session:
            sub = session.declare_subscriber(keys.truth, keep)
            # Declared after the subscriber: a world that waits for it then sends no truth this monitor misses.
            token = session.liveliness().declare_token(keys.service("launcher"))
            while not self.stopping.wait(0.02):
                while self.outbox:
                    kind, robot, detail, at = self.outbox.pop(0)
                    e = Event(kind, max(self.t, 0.0) if at is None else at, robot, detail)
                    session.put(keys.event(kind, robot), encode_event(e), attachment=encode_stamp(e.t), **BLOCKING)
                if self.latest is None:
                    continue
                try:
                    truth = decode_truth(self.latest)
                except ValueError:
                    continue
                alive = [rid for rid, live in zip(truth.ids, truth.live, strict=True) if live]
                order = [priorities[rid] for rid in truth.ids]
                self.reference = truth.ids[reference_of(truth.live, order)] if alive else ""
                # The tick last: a fault the launcher fires for this tick then sees this tick's reference.
                self.t, self.tick = truth.t, truth.tick
                if self.show:
                    modes = " ".join(f"{rid}:{m}" for rid, m in zip(truth.ids, truth.modes, strict=True))
                    line = f"t = {truth.t:7.2f} / {total:g} s  alive {len(alive)}/{len(truth.ids)}  {modes}"
                    sys.stderr.write("\r" + line[:160].ljust(80))
                    sys.stderr.flush()
            token.undeclare()
            sub.undeclare()
        if self.show:
            sys.stderr.write("\n")

    def close(self) -> None:
        self.stopping.set()
        self.join(3.0)


def run_launch(launch: Launch, window: tuple[float, float] | None = None) -> tuple[int, dict[str, Any] | None]:
    """Run everything to the end; returns the exit code and the summary (None if the log holds no ground truth,
    which is a failure: exit 1)."""
    monitor = None
    try:
        launch.start()
        # The log tools (numpy, mcap: 0.3-0.6 s to import) only after every child is started: they start meanwhile.
        from formation.analysis.log import NotALogError, read_run
        from formation.analysis.report import summary_from_log

        if launch.progress or launch.scenario.process_faults:
            monitor = Monitor(launch.zenoh, launch.scenario, launch.progress)
            monitor.start()
        finished = launch.wait(monitor)
    finally:
        if monitor is not None:
            monitor.close()
        launch.stop()
        if launch.netns is not None:
            launch.netns.close()
    summary = None
    if launch.out.exists():
        try:
            log = read_run(launch.out)
        except NotALogError:  # the recorder died before it wrote anything: a failed process, said by the caller
            log = None
        if log is not None and log.truths:
            try:
                summary = summary_from_log(launch.scenario, log, window)
            except InputError:  # checked before the run, the window can miss only a run cut short: its default then
                summary = summary_from_log(launch.scenario, log, None)
    if STOP:
        return 130, summary
    return (1 if launch.failed_children() or not finished or summary is None else 0), summary
