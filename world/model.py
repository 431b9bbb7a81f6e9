"""The pure world step: world state + commands -> new state, and state + broadcasts -> observations.

Only the world holds ground truth. Robots receive an `Observation`: their own pose through the
sensing-noise model, and their neighbours' broadcasts through the channel model. A broadcast made at
tick k is `transmit`ted once (dropped per link with probability `loss`) and delivered by `observe` at
tick k + 1 + delay/dt, where the communication range, the deterministic perturbation of (40) and
Gaussian noise apply. All randomness comes from the generator passed in, drawn in a fixed order so
that a seed fixes the run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from formation.protocol.body import Body, Limits
from formation.protocol.frozen import fast_frozen_inits
from formation.protocol.messages import Broadcast, Event, Observation, Truth
from formation.protocol.spatial import pairs_within, within
from formation.protocol.stats import percentiles
from formation.protocol.unicycle import arc_step, wrap_angle
from formation.world.faults import REORDER_MAX_TICKS, Fault

if TYPE_CHECKING:  # a robot process loads this module for its scenario and never needs numpy at run time
    import numpy as np

Pose = tuple[float, float, float]
Triple = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Perturbation:
    """A sinusoidal error on one robot's broadcast pose as others hear it, as in (40)."""

    robot: str
    amplitude: Triple = (0.5, 0.5, 0.2)
    omega: float = 3.0
    phase: float = 0.0

    def offset(self, t: float) -> Triple:
        s = math.sin(self.omega * t + self.phase)
        return self.amplitude[0] * s, self.amplitude[1] * s, self.amplitude[2] * s


@dataclass(frozen=True, slots=True)
class ChannelParams:
    """How broadcasts reach other robots, and how each robot senses itself."""

    range: float = math.inf
    own_sigma: Triple = (0.0, 0.0, 0.0)
    neighbour_sigma: Triple = (0.0, 0.0, 0.0)
    perturbations: tuple[Perturbation, ...] = ()
    delay: float = 0.0
    loss: float = 0.0
    faults: tuple[Fault, ...] = ()
    """Channel faults of the fault plan (world/faults.py); process faults are the launcher's."""

    def active_faults(self, t: float) -> list[Fault]:
        return [f for f in self.faults if f.active(t)] if self.faults else []

    def lag_ticks(self, dt: float) -> int:
        """Ticks between a broadcast and its delivery: one for the exchange itself plus the delay."""
        return 1 + round(self.delay / dt)

    @property
    def noisy_own(self) -> bool:
        return any(s > 0.0 for s in self.own_sigma)

    @property
    def noisy_neighbour(self) -> bool:
        return any(s > 0.0 for s in self.neighbour_sigma)


@dataclass(frozen=True, slots=True)
class WorldParams:
    ids: tuple[str, ...]
    dt: float
    channel: ChannelParams = field(default_factory=ChannelParams)
    body: Body = field(default_factory=Body)
    priorities: tuple[int, ...] = ()
    """Per robot in ids order: what the world says of a robot it has failed (an obstacle of that priority)."""
    limits: Limits = field(default_factory=Limits)
    """The motors' bounds, enforced on every command the world integrates."""


@dataclass
class LinkStats:
    """What the world saw of the robots' traffic; published as `world/stats` at the end of the run."""

    clock: str
    ticks: int = 0
    wall_time: float = 0.0
    missed_ticks: int = 0
    """Robot-ticks integrated without that tick's command (realtime)."""
    missed_on_time: int = 0
    """Of those, the ones whose tick the world started on time: the robots' own misses."""
    missed_answered_late: int = 0
    """Of the missed robot-ticks, those whose command came after all (within LATE_WINDOW ticks): the others were
    never answered (the robot skipped that observation for a newer one, or was down)."""
    overruns: int = 0
    """Ticks the world itself started late (realtime; `Pacer`)."""
    late_commands: int = 0
    invalid: int = 0
    latencies: list[float] = field(default_factory=list)
    """Observation published -> command received, for the commands that came during their own tick."""
    late_latencies: list[float] = field(default_factory=list)
    """The same for the commands that came after their tick had ended, within LATE_WINDOW ticks of it."""
    publish_lateness: list[float] = field(default_factory=list)
    """Realtime: how long after the start of its slot each tick's observations went out (what the robots lost
    of dt); the slot of an overrun starts when the world started it (`Pacer` gives it a whole dt from then)."""

    def as_map(self) -> dict[str, Any]:
        return {
            "clock": self.clock,
            "ticks": self.ticks,
            "wall_time": self.wall_time,
            "missed_ticks": self.missed_ticks,
            "missed_on_time": self.missed_on_time,
            "missed_answered_late": self.missed_answered_late,
            "overruns": self.overruns,
            "late_commands": self.late_commands,
            "invalid": self.invalid,
            "latency": _spread(self.latencies, with_max=False),
            "late_latency": _spread(self.late_latencies),
            "publish_lateness": _spread(self.publish_lateness),
        }


def _spread(values: list[float], with_max: bool = True) -> dict[str, Any] | None:
    """p50, p99 (and max) and the count of a list of durations; None when there are none."""
    if not values:
        return None
    return {**percentiles(values), **({"max": max(values)} if with_max else {}), "n": len(values)}


OVERRUN_SLACK = 0.5
"""A realtime tick that starts more than this fraction of dt after its deadline is an overrun."""


@dataclass
class Pacer:
    """The realtime schedule: one tick per deadline, dt apart, and never a burst of ticks to catch up.

    A tick that starts more than OVERRUN_SLACK dt after its deadline is an *overrun* (the world itself was
    late: a stall, a busy core); the deadlines it slept through are dropped and the schedule starts again
    from now, so that the robots always get a whole tick to answer. Simulated time then runs behind the wall
    clock by the time lost. (The alternative, one long tick over the elapsed interval, would break the fixed
    step every law and metric is built on.)
    """

    period: float
    due: float
    overruns: int = 0

    def start(self, now: float) -> bool:
        """A tick starts at `now` (at or after `due`); returns whether it is an overrun, and sets the next due."""
        late = now - self.due > OVERRUN_SLACK * self.period
        if late:
            self.overruns += 1
            self.due = now + self.period
        else:
            self.due += self.period
        return late


Pending = Mapping[int, tuple[tuple[Broadcast, ...], ...]]
"""Broadcasts in flight: delivery tick -> per receiver (in params.ids order), what arrives then."""
Proximity = frozenset[tuple[str, str, str]]
"""The (level, robot, robot) pairs currently closer than a limit: level is "contact" or "unsafe"."""


@dataclass(frozen=True, slots=True)
class WorldState:
    """Ground truth between two ticks: the poses, the speeds the motors ran at in the last tick, the broadcasts
    in flight, which pairs are close and which robots' commands the motors could not follow."""

    tick: int
    poses: tuple[Pose, ...]
    pending: Pending = field(default_factory=dict)
    close: Proximity = frozenset()
    velocities: tuple[tuple[float, float], ...] = ()
    """Applied (v, omega) of the last tick, per robot (empty before the first): where rate limits start."""
    saturated: frozenset[str] = frozenset()

    def time(self, dt: float) -> float:
        return self.tick * dt


@dataclass(frozen=True, slots=True)
class WorldConfig:
    """What a world needs to run a scenario: its parameters, where the robots start, how long, which seed."""

    params: WorldParams
    start: tuple[Pose, ...]
    ticks: int
    seed: int

    def initial_state(self) -> WorldState:
        return WorldState(0, self.start)

    def generator(self) -> np.random.Generator:
        import numpy as np

        return np.random.default_rng(self.seed)


def apply_limits(
    params: WorldParams, state: WorldState, commands: Sequence[tuple[float, float]]
) -> tuple[list[tuple[float, float]], list[bool]]:
    """What the motors apply this tick for each commanded (v, omega), and whether it differs from the command."""
    limits = params.limits
    if not limits.bounded:
        return list(commands), [False] * len(commands)
    previous = state.velocities or ((0.0, 0.0),) * len(commands)
    applied = [limits.enforce(v, omega, prev, params.dt) for (v, omega), prev in zip(commands, previous, strict=True)]
    return applied, [a != c for a, c in zip(applied, commands, strict=True)]


def integrate(
    params: WorldParams,
    state: WorldState,
    applied: Sequence[tuple[float, float]],
    *,
    pending: Pending | None = None,
    close: Proximity | None = None,
    saturated: frozenset[str] | None = None,
) -> WorldState:
    """Advance every robot by one tick under its applied command (in ids order), held over the tick; the
    pipe, the close pairs and the saturated set are carried over unless given."""
    moved = []
    for (x, y, th), (v, omega) in zip(state.poses, applied, strict=True):
        nx, ny, nth = arc_step(x, y, th, v, omega, params.dt)
        moved.append((nx, ny, wrap_angle(nth)))
    # Built directly rather than with dataclasses.replace, which costs as much again every tick.
    return WorldState(
        tick=state.tick + 1,
        poses=tuple(moved),
        pending=state.pending if pending is None else pending,
        close=state.close if close is None else close,
        velocities=tuple(applied),
        saturated=state.saturated if saturated is None else saturated,
    )


def transmit(
    params: WorldParams,
    pending: Pending,
    tick: int,
    broadcasts: Mapping[str, Broadcast],
    rng: np.random.Generator,
    poses: Sequence[Pose],
) -> dict[int, tuple[tuple[Broadcast, ...], ...]]:
    """Put the broadcasts made at `tick` in flight to every other robot in range.

    A broadcast reaches the robots within the communication range of its sender when it is sent (`poses`, the
    true poses of that tick; a spatial grid finds them), each link losing it with p = loss; the active channel
    faults then drop, delay, duplicate or hold back what crosses their links (random draws only while a fault
    is active, so a plan without faults leaves the run exactly as it was).
    """
    channel = params.channel
    dt = params.dt
    ids = params.ids
    due = tick + channel.lag_ticks(dt)
    faults = channel.active_faults(tick * dt)
    ranges = [f for f in faults if f.kind == "range"]
    sent = [broadcasts.get(rid) for rid in ids]
    n = len(ids)
    reach = within(poses, channel.range) if math.isfinite(channel.range) else None
    everyone = range(n)
    loss = channel.loss
    rows: dict[int, list[list[Broadcast]]] = {due: [[] for _ in everyone]}
    for i, rid in enumerate(ids):
        row = rows[due][i]
        for j in everyone if reach is None else reach[i]:
            b = sent[j]
            if b is None or j == i:
                continue
            if ranges and _out_of_range(ranges, poses, j, i, ids[j], rid):
                continue
            if loss > 0.0 and rng.random() < loss:
                continue
            if not faults:
                row.append(b)
                continue
            for arrival in _through_faults(faults, b.id, rid, due, dt, rng):
                if arrival not in rows:
                    rows[arrival] = [[] for _ in everyone]
                rows[arrival][i].append(b)
    out = dict(pending)
    for arrival, lists in rows.items():
        earlier = out.get(arrival)
        if earlier is None:
            out[arrival] = tuple(map(tuple, lists))
        else:
            out[arrival] = tuple((*earlier[i], *lists[i]) if lists[i] else earlier[i] for i in everyone)
    return out


def _out_of_range(ranges: list[Fault], poses: Sequence[Pose], j: int, i: int, sender: str, receiver: str) -> bool:
    """Whether an active range fault on this link puts the receiver out of the sender's reach."""
    reach = min((f.range for f in ranges if f.on_link(sender, receiver)), default=math.inf)
    return math.hypot(poses[i][0] - poses[j][0], poses[i][1] - poses[j][1]) > reach


def _through_faults(
    faults: list[Fault], sender: str, receiver: str, due: int, dt: float, rng: np.random.Generator
) -> list[int]:
    """The ticks at which one broadcast arrives over one link under the active faults (none if dropped)."""
    arrivals = [due]
    for f in faults:
        if not f.on_link(sender, receiver):
            continue
        if f.kind == "partition" or (f.kind == "loss" and rng.random() < f.p):
            return []
        if f.kind == "latency":
            extra = f.delay + (rng.uniform(-f.jitter, f.jitter) if f.jitter > 0.0 else 0.0)
            arrivals = [a + max(0, round(extra / dt)) for a in arrivals]
        elif f.kind == "reorder" and rng.random() < f.p:
            arrivals = [a + int(rng.integers(1, REORDER_MAX_TICKS + 1)) for a in arrivals]
        elif f.kind == "duplicate" and rng.random() < f.p:
            arrivals = [*arrivals, arrivals[-1] + 1]
    return arrivals


def _noisy(pose: Pose, sigma: Triple, rng: np.random.Generator) -> Pose:
    n = rng.normal(0.0, 1.0, 3)
    return pose[0] + sigma[0] * float(n[0]), pose[1] + sigma[1] * float(n[1]), pose[2] + sigma[2] * float(n[2])


def observe(
    params: WorldParams, state: WorldState, pending: Pending, rng: np.random.Generator
) -> tuple[dict[str, Observation], dict[int, tuple[tuple[Broadcast, ...], ...]]]:
    """Each robot's observation for this tick (its sensed pose, the broadcasts arriving in range) and what
    stays in flight."""
    channel = params.channel
    t = state.time(params.dt)
    ids = params.ids
    arriving: list[list[Broadcast]] = [[] for _ in ids]
    remaining = {}
    for due, rows in pending.items():
        if due > state.tick:
            remaining[due] = rows
            continue
        for i, row in enumerate(rows):
            arriving[i].extend(row)
    perturbed = {p.robot: p for p in channel.perturbations}
    faults = channel.active_faults(t)
    bursts = [f for f in faults if f.kind == "noise"]
    index = {rid: j for j, rid in enumerate(ids)}
    noisy_own, noisy_neighbour = channel.noisy_own, channel.noisy_neighbour
    observations = {}
    for i, rid in enumerate(ids):
        own = state.poses[i]
        if noisy_own:
            own = _noisy(own, channel.own_sigma, rng)
        for f in bursts:
            if not f.robot or f.robot == rid:
                own = _noisy(own, f.sigma, rng)
        neighbours = []
        for b in arriving[i]:
            if b.id not in index:
                continue
            p = perturbed.get(b.id)
            if p is not None:
                ox, oy, oth = p.offset(b.t)
                b = _replace_pose(b, (b.x + ox, b.y + oy, b.theta + oth))
            if noisy_neighbour:
                b = _replace_pose(b, _noisy(b.pose, channel.neighbour_sigma, rng))
            for f in bursts:
                if f.on_link(b.id, rid):
                    b = _replace_pose(b, _noisy(b.pose, f.sigma, rng))
            neighbours.append(b)
        observations[rid] = Observation(rid, state.tick, t, own[0], own[1], own[2], tuple(neighbours))
    return observations, remaining


def _replace_pose(b: Broadcast, pose: Pose) -> Broadcast:
    return replace(b, x=pose[0], y=pose[1], theta=pose[2])


def proximity_events(
    params: WorldParams, poses: tuple[Pose, ...], t: float, before: Proximity
) -> tuple[list[Event], Proximity]:
    """Events for pairs that came into contact (closer than 2D) or unsafe (within 2(D + d)) at this tick."""
    ids = params.ids
    body = params.body
    now = set()
    events = []
    for i, j in pairs_within(poses, body.unsafe_distance):
        dist = math.hypot(poses[j][0] - poses[i][0], poses[j][1] - poses[i][1])
        for level, close in (("contact", body.contact(dist)), ("unsafe", body.unsafe(dist))):
            if close:
                key = (level, ids[i], ids[j])
                now.add(key)
                if key not in before:
                    events.append(Event(level, t, ids[i], f"{ids[i]}-{ids[j]} at {dist:.3f} m"))
    return events, frozenset(now)


# ---------------------------------------------------------------------------------------------
# One tick, as the in-process simulator and the world process both run it


def begin_tick(
    params: WorldParams, state: WorldState, rng: np.random.Generator
) -> tuple[dict[str, Observation], WorldState]:
    """Every robot's observation for this tick; what arrived leaves the pipe."""
    observations, pending = observe(params, state, state.pending, rng)
    # Built directly, as in integrate: dataclasses.replace was a twentieth of a compiled tick.
    return observations, WorldState(state.tick, state.poses, pending, state.close, state.velocities, state.saturated)


@dataclass(frozen=True, slots=True)
class TickResult:
    state: WorldState
    truth: Truth
    events: tuple[Event, ...]


def finish_tick(
    params: WorldParams,
    state: WorldState,
    commands: Sequence[tuple[float, float]],
    modes: Sequence[str],
    live: Sequence[bool],
    broadcasts: Mapping[str, Broadcast],
    rng: np.random.Generator,
) -> TickResult:
    """Finish the tick: the motors' limits on the commands (in ids order), its ground truth, its proximity and
    saturation events, the broadcasts put in flight, and the integration under the applied commands."""
    t = state.time(params.dt)
    applied, saturated = apply_limits(params, state, commands)
    truth = Truth(
        state.tick, t, params.ids, state.poses, tuple(applied), tuple(modes), tuple(live),
        tuple(saturated) if any(saturated) else (),
    )  # fmt: skip
    events, close = proximity_events(params, state.poses, t, state.close)
    now_saturated = frozenset(rid for rid, s in zip(params.ids, saturated, strict=True) if s)
    for i, rid in enumerate(params.ids):
        if rid in now_saturated and rid not in state.saturated:
            (v, omega), (av, aomega) = commands[i], applied[i]
            detail = f"commanded ({v:.3f}, {omega:.3f}), applied ({av:.3f}, {aomega:.3f})"
            events.append(Event("saturation", t, rid, detail))
    pending = transmit(params, state.pending, state.tick, broadcasts, rng, state.poses)
    moved = integrate(params, state, applied, pending=pending, close=close, saturated=now_saturated)
    return TickResult(moved, truth, tuple(events))


fast_frozen_inits(__name__)
