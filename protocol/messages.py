"""Messages exchanged between robots and the world. The wire codec (msgpack) lives in protocol/wire.py."""

from __future__ import annotations

from dataclasses import dataclass

from formation.protocol.frozen import fast_frozen_inits

MODES = (
    "vr", "orientation", "ll_reference", "ll_follower", "ll_rear", "ll_safe", "lead", "hold", "failed", "approach",
    "park",
)  # fmt: skip
"""Modes a robot reports: the paper's six, plus `lead` (the reference robot), `hold` (no data, v = 0),
`failed`, which only the world reports, for a robot it considers dead (stopped, an obstacle to the rest),
`approach` (far from its slot, the robot tracks it with its castor: docs/reactive.md) and `park` (its slot
stands still: a parking law brings it there, heading included). New modes go last: logs store their indices."""
CLOCKS = ("lockstep", "realtime")
"""How the world's ticks advance: when every live robot has answered, or with the wall clock."""


@dataclass(frozen=True, slots=True)
class Broadcast:
    """What a robot tells everyone each tick: the only thing other robots may learn about it."""

    id: str
    tick: int
    t: float
    x: float
    y: float
    theta: float
    v: float
    omega: float
    priority: int
    mode: str
    leaders: tuple[str, ...] = ()
    ref: Broadcast | None = None
    """The newest state of the reference this robot knows (the reference's own broadcast, heard directly or
    relayed): how robots out of the reference's range still learn where it is. Its `t` gives its age."""
    lead: bool = False
    """This robot is acting as the reference (the leader, or a follower that took over from a failed one)."""
    stuck: bool = False
    """This robot has made no progress towards its slot for a while: robots of lower priority in its way
    yield to it as if it ranked above them (docs/reactive.md)."""

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.theta


@dataclass(frozen=True, slots=True)
class Observation:
    """What the world delivers to one robot for one tick: its sensed pose and what it heard."""

    id: str
    tick: int
    t: float
    x: float
    y: float
    theta: float
    neighbours: tuple[Broadcast, ...] = ()

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.theta


@dataclass(frozen=True, slots=True)
class Command:
    """A robot's velocity command for one tick, with the mode that produced it."""

    id: str
    tick: int
    v: float
    omega: float
    mode: str


@dataclass(frozen=True, slots=True)
class Event:
    """Something worth a line in the log: a mode switch with its reason, a contact, a fault."""

    kind: str
    t: float
    robot: str
    detail: str


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth for one tick, published by the world: every robot's true pose at the start of the tick
    and the command its motors applied during the tick. Only the recorder consumes it."""

    tick: int
    t: float
    ids: tuple[str, ...]
    poses: tuple[tuple[float, float, float], ...]
    commands: tuple[tuple[float, float], ...]
    modes: tuple[str, ...]
    live: tuple[bool, ...]
    saturated: tuple[bool, ...] = ()
    """Per robot: the motors could not follow its command this tick (empty: none could not)."""


fast_frozen_inits(__name__)
