"""The world as an OS process: ground truth, physics and radio, around the pure world step.

Each tick it delivers every live robot's observation (`begin_tick`), collects commands and broadcasts,
and finishes the tick (`finish_tick`: ground truth, proximity events, the channel model, integration),
the same two functions the in-process simulator calls. Ground truth and events are published once the
next tick's observations are out, off its critical path.

- lockstep: tick k is integrated once every live robot's command and broadcast for k have arrived.
  The run is then the in-process simulation, message for message.
- realtime: ticks follow the wall clock (`Pacer`: one tick per deadline, an overrun when the world itself
  starts a tick late, and no burst to catch up); each robot's newest command is held, for at most
  COMMAND_HOLD, then the robot is stopped. A robot-tick without that tick's command is a missed tick; a
  command that arrives after its tick is counted as late.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from formation.protocol.errors import DecodeError, Interrupted, TransportError
from formation.protocol.keys import FleetKeys
from formation.protocol.messages import Broadcast, Command, Event, Truth
from formation.protocol.stop import STOP
from formation.protocol.transport import (
    BLOCKING,
    DEFAULT_ENDPOINT,
    ProcessInfo,
    ZenohOptions,
    await_departure,
    await_tokens,
    collect_info,
    open_session,
    report,
    serve_info,
)
from formation.protocol.wire import (
    decode_broadcast,
    decode_command,
    decode_event,
    decode_stamp,
    encode_event,
    encode_map,
    encode_observation,
    encode_stamp,
    encode_truth,
)
from formation.world.faults import Fault
from formation.world.model import LinkStats, Pacer, WorldConfig, begin_tick, finish_tick

COMMAND_HOLD = 0.1
"""Seconds of simulated time a robot's last command is held (realtime) before the world stops it."""
WAKE_PERIOD = 0.1
"""Seconds between the watcher's wake-ups of an idle world, to check for overdue commands."""
STALL = 0.5
"""A gap this long between two turns of the watcher means the world process itself was stopped."""
RECORDER_LAG = 128
"""Lockstep: ticks the world may run ahead of the newest ground truth the recorder has written, so that a
killed recorder loses at most these and its flush interval (its queue, unbounded by this, held 1 200 ticks)."""
RECORDER_PATIENCE = 5.0
"""Seconds the world is held by a present recorder that does not catch up before it says so (on stderr)."""
LOCAL = ".world"
"""Robot-key chunk of the world's own wake-up samples (never a valid robot id)."""
TICK = b"tick"
"""The payload of the wake-up that says a realtime deadline has come."""
END_FLUSH = 3.0
"""Seconds the world waits, after its end notices, for the robots to leave (bounded: one may be frozen)."""
TIMING_EVERY = 100
"""Ticks per `world/timing` sample: the world's own measure of each robot's observation -> command latency."""
LATE_WINDOW = 8
"""Ticks after its own during which a late command is still timed and matched to the robot-tick it missed."""
FAULT_PATIENCE = 30.0
"""Seconds a lockstep world holds at a process fault's tick for the launcher to say it has carried it out."""
KILLING = ("crash", "leader-loss", "restart")
"""Process faults that kill a robot's process: the world fails the robot on the fault's own tick."""


@dataclass(frozen=True, slots=True)
class WorldOptions:
    """How the world process runs: its network, its clock, whom it waits for and when it fails a robot."""

    zenoh: ZenohOptions
    clock: str = "lockstep"
    await_services: tuple[str, ...] = ()
    start_timeout: float = 30.0
    command_timeout: float = 2.0
    faults: tuple[Fault, ...] = ()
    """Lockstep: the process faults of the plan, each held for at its due tick until the launcher's fault event
    says it is done, so that it lands on the same tick in every run (`await_faults`)."""


class World:
    """The world's state between messages; all physics and channel effects are the pure functions."""

    def __init__(self, config: WorldConfig, session: Any, keys: FleetKeys, clock: str, command_timeout: float) -> None:
        self.config, self.session, self.keys = config, session, keys
        self.params = config.params
        self.ids = self.params.ids
        self.command_timeout = command_timeout
        self.hold_ticks = max(1, round(COMMAND_HOLD / self.params.dt))
        self.priorities = dict(zip(self.ids, self.params.priorities, strict=True))
        self.tick_started = self.run_started = self.last_check = time.perf_counter()
        self.heard_at: dict[str, float] = {}
        self.rng = config.generator()
        self.state = config.initial_state()
        self.lost: set[str] = set()
        self.commands: dict[str, Command] = {}
        self.broadcasts: dict[str, Broadcast] = {}
        self.fresh: dict[str, Broadcast] = {}
        self.stats = LinkStats(clock)
        self.published: dict[int, float] = {}
        """When each recent tick's observations went out: answers are timed from it, late ones too."""
        self.missed: dict[int, set[str]] = {}
        """The robots each recent tick was integrated without: a late answer to one of them is counted."""
        self.started_late = False
        self.pacer: Pacer | None = None
        self.timing: list[tuple[int, str, float]] = []
        self.late_timing: list[tuple[int, str, float]] = []
        self.held_faults: list[tuple[int, str, Fault]] = []
        """Lockstep: (due tick, description, fault) of the process faults still to come, in tick order."""
        self.told: Any = None
        """Lockstep with held faults: the subscriber to the launcher's fault events (`hold_for`)."""
        self.obs_pubs = {rid: session.declare_publisher(keys.obs(rid), **BLOCKING) for rid in self.ids}
        self.truth_pub = session.declare_publisher(keys.truth, **BLOCKING)

    @property
    def tick(self) -> int:
        return self.state.tick

    @property
    def published_at(self) -> float:
        """When this tick's observations went out."""
        return self.published[self.tick]

    def begin_tick(self, deadline: float | None = None) -> None:
        """Deliver this tick's observations; `deadline` (realtime) is when they were due."""
        observations, self.state = begin_tick(self.params, self.state, self.rng)
        stamp = encode_stamp(self.state.time(self.params.dt))
        # Every observation encoded before the first goes out: a robot woken by its own would otherwise take the
        # cores from the world's encoding of the rest (at 100 robots the last then went out 15 ms after the first).
        outgoing = [(self.obs_pubs[rid], encode_observation(observations[rid])) for rid in self.ids]
        published = self.tick_started = time.perf_counter()
        k = self.tick
        self.published[k] = published
        self.published.pop(k - LATE_WINDOW, None)
        self.missed.pop(k - LATE_WINDOW, None)
        if deadline is not None:
            self.stats.publish_lateness.append(published - deadline)
        # Failed robots still get observations: a robot that answers in time again rejoins.
        for pub, payload in outgoing:
            pub.put(payload, attachment=stamp)

    def hold_for(self, faults: tuple[Fault, ...]) -> None:
        """Lockstep: wait at each of these process faults' due ticks for the launcher (`await_faults`)."""
        dt = self.params.dt
        held = [(f.due_tick(dt), f.describe(), f) for f in faults if f.holds_lockstep]
        self.held_faults = sorted(held, key=lambda h: h[0])
        # A ring, read only while holding: events nobody waits for (a thaw, a robot's own) never fill it, which
        # would block the session's receiving thread.
        self.told = self.session.declare_subscriber(self.keys.event("fault") + "/**", zenoh.handlers.RingChannel(256))

    def faults_due(self) -> bool:
        """Whether a held process fault is due at this tick (its observations not yet out)."""
        return bool(self.held_faults) and self.held_faults[0][0] <= self.tick

    def await_faults(self) -> None:
        """Hold this tick until the launcher's fault events say it has carried out every fault due now. A robot
        whose process it killed is failed at once, on this very tick, not when its liveliness goes."""
        due = {spec: f for k, spec, f in self.held_faults if k <= self.tick}
        self.held_faults = [held for held in self.held_faults if held[0] > self.tick]
        deadline = last = time.monotonic()
        deadline += FAULT_PATIENCE
        while due:
            now = time.monotonic()
            if now - last > STALL:
                deadline += now - last  # the world itself was stopped (a world-loss outage): not the launcher
            last = now
            sample = self.told.try_recv()  # after reading the clock: at the deadline the queue is looked at once more
            if sample is None:
                if now > deadline:
                    raise TransportError(
                        f"world: held at tick {self.tick} for {FAULT_PATIENCE:g} s: the launcher never said it "
                        f"carried out {', '.join(repr(spec) for spec in due)}"
                    )
                time.sleep(0.001)
                continue
            try:
                e = decode_event(sample.payload.to_bytes())
                if str(sample.key_expr) != self.keys.event(e.kind, e.robot):
                    # A robot may put events on its own key only: one naming another robot is not the launcher's.
                    raise DecodeError(f"a {e.kind} event of {e.robot!r} on {sample.key_expr}")
            except DecodeError:
                self.stats.invalid += 1
                continue
            fault = due.pop(e.detail, None) if e.kind == "fault" else None
            if fault is not None and fault.kind in KILLING and e.robot in self.priorities:
                self.fail(e.robot, f"its process was killed ({fault.kind}, the fault plan)")

    def fail(self, rid: str, why: str) -> None:
        """A robot is failed: it stops (v = 0) and stays in the world as an obstacle."""
        if rid in self.lost:
            return
        self.lost.add(rid)
        self.publish_event(Event("robot_failed", self.state.time(self.params.dt), rid, why))

    def rejoin(self, rid: str) -> None:
        if rid in self.lost:
            self.lost.discard(rid)
            self.publish_event(Event("robot_rejoined", self.state.time(self.params.dt), rid, "commands again"))

    def forgive(self, stall: float) -> None:
        """The world itself was stopped for `stall` seconds: the robots were not late meanwhile."""
        self.run_started += stall
        self.tick_started += stall
        self.heard_at = {rid: t + stall for rid, t in self.heard_at.items()}

    def check_timeouts(self) -> None:
        """Fail the live robots whose command for this tick is overdue by more than command_timeout."""
        now = time.perf_counter()
        gap, self.last_check = now - self.last_check, now
        if gap > STALL:
            # Checks come at least every WAKE_PERIOD; a longer gap means the world itself was stopped.
            self.forgive(gap)
        for rid in self.ids:
            if rid in self.lost:
                continue
            cmd = self.commands.get(rid)
            if cmd is not None and cmd.tick >= self.tick:
                continue
            if now - self.heard_at.get(rid, self.run_started) > self.command_timeout:
                self.fail(rid, f"no command for {self.command_timeout:g} s")

    def accept(self, key: str, payload: bytes) -> None:
        """A sample on formation/<fleet>/robot/<id>/<kind>: validated, counted if bad, else kept."""
        parts = key.rsplit("/", 2)
        if len(parts) != 3 or parts[1] not in self.obs_pubs:
            self.stats.invalid += 1
            return
        rid, kind = parts[1], parts[2]
        try:
            if kind == "cmd":
                cmd = decode_command(payload)
                if cmd.id != rid:
                    raise DecodeError(f"command of {cmd.id!r} on the key of {rid!r}")
                self._command(cmd)
            elif kind == "pose":
                b = decode_broadcast(payload)
                if b.id != rid:
                    raise DecodeError(f"broadcast of {b.id!r} on the key of {rid!r}")
                known = self.broadcasts.get(rid)
                if known is None or b.tick > known.tick:
                    self.broadcasts[rid] = self.fresh[rid] = b
            else:
                self.stats.invalid += 1
        except DecodeError:
            self.stats.invalid += 1

    def _command(self, cmd: Command) -> None:
        now = self.heard_at[cmd.id] = time.perf_counter()
        held = self.commands.get(cmd.id)
        if held is not None and cmd.tick == held.tick:
            return  # a repeat for a tick already answered (the robot's watchdog holding it): timed once, not kept
        if cmd.tick == self.tick:
            latency = now - self.published_at
            self.stats.latencies.append(latency)
            self.timing.append((cmd.tick, cmd.id, latency))
            self.rejoin(cmd.id)
        elif cmd.tick < self.tick:
            self.stats.late_commands += 1
            sent = self.published.get(cmd.tick)
            if sent is not None:
                self.stats.late_latencies.append(now - sent)
                self.late_timing.append((cmd.tick, cmd.id, now - sent))
            missed = self.missed.get(cmd.tick)
            if missed is not None and cmd.id in missed:
                missed.discard(cmd.id)
                self.stats.missed_answered_late += 1
            if self.tick - cmd.tick <= self.hold_ticks:
                # A failed robot answering again is behind: in lockstep the world no longer waits for it, so its
                # answers come a few ticks late; once rejoined it is waited for and catches up.
                self.rejoin(cmd.id)
        if held is None or cmd.tick > held.tick:
            self.commands[cmd.id] = cmd

    def ready(self) -> bool:
        """Lockstep: every live robot's command and broadcast for this tick are in."""
        k = self.tick
        for rid in self.ids:
            if rid in self.lost:
                continue
            cmd, b = self.commands.get(rid), self.broadcasts.get(rid)
            if cmd is None or cmd.tick != k or b is None or b.tick != k:
                return False
        return True

    def end_tick(self) -> tuple[Truth, tuple[Event, ...]]:
        """Integrate this tick; returns its ground truth and events, to publish once the next tick is under way."""
        k, dt = self.tick, self.params.dt
        t = self.state.time(dt)
        applied: list[tuple[float, float]] = []
        modes = []
        for i, rid in enumerate(self.ids):
            cmd = self.commands.get(rid)
            if rid in self.lost:
                applied.append((0.0, 0.0))
                modes.append("failed")
                x, y, th = self.state.poses[i]
                # What the others sense of a failed robot: where it stands, and that it is an obstacle.
                self.fresh[rid] = Broadcast(rid, k, t, x, y, th, 0.0, 0.0, self.priorities[rid], "failed", ())
                continue
            if cmd is None:
                applied.append((0.0, 0.0))
                modes.append("hold")
                continue
            if cmd.tick != k:
                self.stats.missed_ticks += 1
                self.stats.missed_on_time += not self.started_late
                self.missed.setdefault(k, set()).add(rid)
            if k - cmd.tick > self.hold_ticks:
                # Like a motor controller's command watchdog: a stale command is not driven on blindly.
                applied.append((0.0, 0.0))
                modes.append("hold")
                continue
            applied.append((cmd.v, cmd.omega))
            modes.append(cmd.mode)
        live = [rid not in self.lost for rid in self.ids]
        done = finish_tick(self.params, self.state, applied, modes, live, self.fresh, self.rng)
        self.fresh = {}
        self.state = done.state
        self.stats.ticks += 1
        return done.truth, done.events

    def publish_truth(self, truth: Truth, events: tuple[Event, ...]) -> None:
        """Ground truth and proximity events of a finished tick: off the critical path of the next one."""
        self.truth_pub.put(encode_truth(truth), attachment=encode_stamp(truth.t))
        for e in events:
            self.publish_event(e)
        if len(self.timing) >= TIMING_EVERY * len(self.ids):
            self.publish_timing()

    def publish_timing(self) -> None:
        """The latencies measured since the last timing sample, on the world's own clock; the answers that came
        after their tick had ended under late_tick, late_robot and late_latency."""
        if not self.timing and not self.late_timing:
            return
        doc: dict[str, list[Any]] = {"tick": [], "robot": [], "latency": []}
        for prefix, entries in (("", self.timing), ("late_", self.late_timing)):
            if entries:
                ticks, robots, latencies = zip(*entries, strict=True)
                doc.update({f"{prefix}tick": list(ticks), f"{prefix}robot": list(robots)})
                doc[f"{prefix}latency"] = list(latencies)
        stamp = encode_stamp(self.state.time(self.params.dt))
        self.put(self.keys.timing, encode_map("timing", doc), stamp)
        self.timing, self.late_timing = [], []

    def publish_event(self, e: Event) -> None:
        self.put(self.keys.event(e.kind, e.robot), encode_event(e), encode_stamp(e.t))

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Everything else the world says goes the same way as ground truth (blocking, one queue), so that it
        arrives in the order it was said: the end notice after the last tick's samples."""
        self.session.put(key, payload, attachment=attachment, **BLOCKING)


class _Watcher(threading.Thread):
    """Polls robot liveliness and, in realtime, the wall clock; wakes the world's inbox with a local sample.

    Polling (every 5 ms) instead of a blocking recv: a zenoh receiver cannot be closed under a blocked reader.
    In realtime it sleeps to the pacer's next deadline and wakes the world once for it.
    """

    def __init__(self, session: Any, keys: FleetKeys, pacer: Pacer | None, dt: float) -> None:
        super().__init__(name="world-watcher", daemon=True)
        self.pacer = pacer
        self.alive = session.liveliness().declare_subscriber(
            f"{keys.prefix}/alive/*", history=True, handler=zenoh.handlers.FifoChannel(1024)
        )
        self.wake = session.declare_publisher(
            f"{keys.prefix}/robot/{LOCAL}/wake", allowed_destination=zenoh.Locality.SESSION_LOCAL
        )
        self.recorder = session.liveliness().declare_subscriber(
            keys.service("recorder"), history=True, handler=zenoh.handlers.FifoChannel(64)
        )
        self.recorder_up = True
        self.progress = session.declare_subscriber(keys.recorded, zenoh.handlers.FifoChannel(64))
        self.recorded_tick = -1
        """The newest tick whose ground truth the recorder says it has written (-1: none yet)."""
        self.dt_ns = dt * 1e9
        self.recorder_new = False
        """A recorder (re)appeared: it reports only once it has written ground truth, which the world must give it."""
        self.held = False
        """The world is waiting for the recorder to catch up: wake it when the recorder says it has."""
        self.held_since: float | None = None
        self.stopping = threading.Event()
        self.last_wake = 0.0
        self.lost: list[str] = []

    def run(self) -> None:
        last = time.perf_counter()
        woken_for = -1.0
        while not self.stopping.is_set():
            woke = False
            now = time.perf_counter()
            if now - last > STALL:
                woke = True  # the whole process was stopped (SIGSTOP): let the world look at once
            last = now
            while (sample := self.alive.try_recv()) is not None:
                rid = str(sample.key_expr).rsplit("/", 1)[-1]
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.lost.append(rid)
                    woke = True
            while (sample := self.recorder.try_recv()) is not None:
                up = sample.kind == zenoh.SampleKind.PUT
                self.recorder_new = self.recorder_new or (up and not self.recorder_up)  # its history repeats it
                self.recorder_up = up
                woke = True
            while (sample := self.progress.try_recv()) is not None:
                stamp = decode_stamp(None if sample.attachment is None else sample.attachment.to_bytes())
                if stamp is not None:
                    self.recorded_tick = round(stamp / self.dt_ns)
                    woke = woke or self.held  # set before `held` is read: a world that holds is always woken
            if time.perf_counter() - self.last_wake > WAKE_PERIOD:
                woke = True
            wait = 0.005
            if self.pacer is not None:
                due = self.pacer.due
                now = time.perf_counter()
                if now >= due and due != woken_for:
                    woken_for = due
                    self.wake.put(TICK)
                    continue
                wait = min(wait, due - now) if due != woken_for else wait
            if woke:
                self.last_wake = time.perf_counter()
                self.wake.put(b"")
            if wait > 0:
                time.sleep(wait)

    def recorder_ready(self, tick: int) -> bool:
        """Lockstep: whether the recorder is there and at most RECORDER_LAG ticks behind `tick`; if not, the
        watcher wakes the world when that changes."""
        self.held = True  # before the check: progress that arrives after it then wakes the world
        if self.recorder_new and self.recorder_up:
            # A new recorder starts from here: the old one's last report would hold the world before it can write.
            self.recorder_new = False
            self.recorded_tick = max(self.recorded_tick, tick - 1)
        if self.recorder_up and tick - self.recorded_tick <= RECORDER_LAG:
            self.held, self.held_since = False, None
            return True
        now = time.perf_counter()
        if self.held_since is None:
            self.held_since = now
        elif self.recorder_up and now - self.held_since > RECORDER_PATIENCE:
            self.held_since = now  # said again every RECORDER_PATIENCE while it lasts
            report(
                f"world: held at tick {tick} for {RECORDER_PATIENCE:g} s: the recorder's newest report "
                f"(record/progress) is tick {self.recorded_tick}, more than {RECORDER_LAG} behind"
            )
        return False

    def close(self) -> None:
        self.stopping.set()
        if self.is_alive():
            self.join(2.0)
        self.alive.undeclare()
        self.recorder.undeclare()
        self.progress.undeclare()
        self.wake.undeclare()


def run_world(config: WorldConfig, options: WorldOptions) -> int:
    keys = options.zenoh.keys
    ids = config.params.ids
    with open_session(options.zenoh.config(listen=[DEFAULT_ENDPOINT])) as session:
        inbox = session.declare_subscriber(f"{keys.prefix}/robot/**", zenoh.handlers.FifoChannel(1 << 16))
        info = serve_info(session, keys, ProcessInfo.here("world", "world"))
        token = session.liveliness().declare_token(keys.service("world"))
        world = World(config, session, keys, options.clock, options.command_timeout)
        if options.clock == "realtime":
            world.pacer = Pacer(config.params.dt, math.inf)
        watcher = _Watcher(session, keys, world.pacer, config.params.dt)
        if options.faults and options.clock == "lockstep":
            world.hold_for(options.faults)
        try:
            wanted = {keys.alive(rid) for rid in ids} | {keys.service(s) for s in options.await_services}
            await_tokens(session, wanted, options.start_timeout, "world")
            roster = collect_info(session, keys)
            world.put(keys.roster, encode_map("roster", {"processes": roster}))
            watcher.start()
            with STOP.interruptible():
                _loop(world, inbox, watcher, config.ticks, options.clock, "recorder" in options.await_services)
            world.publish_timing()
            world.put(keys.stats, encode_map("stats", world.stats.as_map()))
            world.publish_event(Event("end", world.state.time(config.params.dt), "", f"{world.stats.ticks} ticks"))
            end = encode_map("end", {"tick": world.tick})
            for rid in ids:
                world.put(keys.end(rid), end)
            # Through a router, a sample put just before close() can be lost: a robot leaving proves its end arrived.
            await_departure(session, [keys.alive(rid) for rid in ids], END_FLUSH)
        except Interrupted:
            pass
        finally:
            watcher.close()
            if world.told is not None:
                world.told.undeclare()
            token.undeclare()
            info.undeclare()
    return 0


def _loop(world: World, inbox: Any, watcher: _Watcher, ticks: int, clock: str, recorded: bool) -> None:
    started = world.run_started = world.last_check = time.perf_counter()
    lockstep = clock == "lockstep"
    pacer = world.pacer
    world.begin_tick()
    if pacer is not None:
        pacer.due = started + pacer.period
    while world.tick < ticks:
        sample = inbox.recv()
        key = str(sample.key_expr)
        if f"/{LOCAL}/" in key:
            while watcher.lost:
                world.fail(watcher.lost.pop(0), "liveliness lost")
            world.check_timeouts()
            if pacer is not None and sample.payload.to_bytes() == TICK and time.perf_counter() >= pacer.due:
                late = pacer.start(time.perf_counter())
                _advance(world, ticks, late, pacer.due - pacer.period)  # the slot's start (an overrun's: now)
        else:
            world.accept(key, sample.payload.to_bytes())
        # Lockstep also waits for the recorder, when there is one, to be there and to keep up: its loss is bounded.
        if lockstep and world.ready() and (not recorded or watcher.recorder_ready(world.tick)):
            _advance(world, ticks, False)
    world.stats.wall_time = time.perf_counter() - started
    world.stats.overruns = pacer.overruns if pacer is not None else 0


def _advance(world: World, ticks: int, late: bool, deadline: float | None = None) -> None:
    truth, events = world.end_tick()
    world.started_late = late
    holding = world.tick < ticks and world.faults_due()
    if holding:
        world.publish_truth(truth, events)  # first: the launcher injects a fault once it sees the tick before it
        world.await_faults()
    if world.tick < ticks:
        world.begin_tick(deadline)
    if not holding:
        world.publish_truth(truth, events)
