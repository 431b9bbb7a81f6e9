"""Fault plans: what goes wrong, when, and where. Every fault kind is declared here, once.

A kind's declaration (`KINDS`) gives its keys, how each is read and validated, how it is described,
and where it acts. Its effect lives in one place too: channel faults inside the world's channel model
(`world/model.py`), process faults on the real processes, carried out by the launcher
(`deploy/launch.py`). Adding a kind touches `KINDS` and that effect.

A fault is active for at <= t < until (simulated seconds). `robot` limits a channel fault to the links
to and from that robot, `link` ("A-B") to that pair, in both directions; neither means every link.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import Any

from formation.protocol.errors import ScenarioError
from formation.protocol.frozen import fast_frozen_inits
from formation.protocol.tables import Table, describe_value, parse_value

CHANNEL = "channel"
"""Acts inside the world's channel model: a pure function of the world's state and its seeded generator."""
PROCESS = "process"
"""Acts on the real processes (signals, restarts): carried out by the launcher of `formation run`."""
REORDER_MAX_TICKS = 3
"""A reordered broadcast is held back 1 to this many extra ticks, so that later ones overtake it."""
COMMON_KEYS = ("kind", "at", "until", "robot", "link")


@dataclass(frozen=True, slots=True)
class Fault:
    kind: str
    at: float = 0.0
    until: float = math.inf
    robot: str = ""
    link: tuple[str, str] | None = None
    p: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    range: float = math.inf
    groups: tuple[tuple[str, ...], ...] = ()
    sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hold: float = 0.0
    """`for` of a freeze (simulated seconds) or of a world-loss (wall seconds: the world's clock stops with
    it): how long before the process is continued. A world-loss without it kills the world for good."""

    @property
    def is_channel(self) -> bool:
        return KINDS[self.kind].acts_in == CHANNEL

    def active(self, t: float) -> bool:
        return self.at <= t < self.until

    def first_tick(self, dt: float) -> int:
        """The first tick the fault acts on: for a channel fault the first at or after `at`, else `due_tick`."""
        return math.ceil(self.at / dt - 1e-9) if self.is_channel else self.due_tick(dt)

    def due_tick(self, dt: float) -> int:
        """The first tick at or after `at`, and not before tick 1 (a fault acts on a fleet that has started): where a
        lockstep world holds until the launcher has carried the fault out."""
        return max(1, math.ceil(self.at / dt - 1e-9))

    @property
    def holds_lockstep(self) -> bool:
        """A process fault that a lockstep world waits for at its due tick, so that it lands on that tick in every
        run: all but a world-loss, which stops the world itself."""
        return not self.is_channel and self.kind != "world-loss"

    def on_link(self, sender: str, receiver: str) -> bool:
        """Whether this fault affects what `receiver` hears from `sender`."""
        if self.link is not None and {sender, receiver} != set(self.link):
            return False
        if self.kind == "partition":
            return self._group(sender) != self._group(receiver)
        return not self.robot or self.robot in (sender, receiver)

    def _group(self, rid: str) -> int:
        for i, group in enumerate(self.groups):
            if rid in group:
                return i
        return -1

    def describe(self) -> str:
        """The fault in the --fault syntax (what the log's fault events say)."""
        kind = KINDS[self.kind]
        words = [self.kind, f"at={number_text(self.at)}"]
        if not math.isinf(self.until):
            words.append(f"until={number_text(self.until)}")
        if self.robot:
            words.append(f"robot={self.robot}")
        if self.link:
            words.append(f"link={self.link[0]}-{self.link[1]}")
        for key in kind.keys:
            value = getattr(self, key.field)
            if key.required or value != key.default:
                words.append(f"{key.name}={key.show(value)}")
        return " ".join(words)


# ---------------------------------------------------------------------------------------------
# How each kind's keys are read, validated and shown

Reader = Callable[[Table, str, Collection[str]], Any]


@dataclass(frozen=True, slots=True)
class FaultKey:
    name: str
    """The key in a [[faults]] table and on the command line."""
    field: str
    """The `Fault` attribute it sets."""
    read: Reader
    show: Callable[[Any], str]
    required: bool = True
    default: Any = None
    numeric: bool = True
    """Whether `formation sweep --vary KIND.KEY=...` may vary it."""


@dataclass(frozen=True, slots=True)
class FaultKind:
    name: str
    acts_in: str
    keys: tuple[FaultKey, ...] = ()
    needs_robot: bool = False
    summary: str = ""


def _probability(t: Table, name: str, ids: Collection[str]) -> float:
    return t.number(name, low=0.0, high=1.0)


def _seconds(default: float | None, positive: bool = False) -> Reader:
    def read(t: Table, name: str, ids: Collection[str]) -> float:
        return t.number(name, default, low=0.0, strict_low=positive)

    return read


def _metres(t: Table, name: str, ids: Collection[str]) -> float:
    return t.number(name, low=0.0)


def _sigma(t: Table, name: str, ids: Collection[str]) -> tuple[float, float, float]:
    raw = t.raw(name, required=True)
    if isinstance(raw, str):  # the command line's "0.1,0.1,0.01"
        t.data[name] = raw = [parse_value(v) for v in raw.split(",")]
    if isinstance(raw, int | float) and not isinstance(raw, bool):  # one sigma for x and y
        t.data[name] = [raw, raw, 0.0]
    x, y, th = t.vector(name, 3, low=0.0)
    return x, y, th


def _groups(t: Table, name: str, ids: Collection[str]) -> tuple[tuple[str, ...], ...]:
    raw = t.raw(name, required=True)
    if isinstance(raw, str):  # the command line's "A,B|C"
        raw = [g.split(",") for g in raw.split("|")]
    if not isinstance(raw, list) or not all(isinstance(g, list) for g in raw):
        raise t.fail(name, "must be an array of arrays of robot ids (or 'A,B|C' on the command line)")
    for group in raw:
        for rid in group:
            if rid not in ids:
                raise t.fail(name, f"no robot with id {rid!r}")
    return tuple(tuple(g) for g in raw)


def number_text(value: float) -> str:
    """A number as a fault's text gives it: short (`5`, `0.1`), and exact, so that the text reads back as the same
    fault (a lockstep world and its launcher must agree on a fault's tick to the last digit)."""
    short = f"{value:g}"
    return short if float(short) == value else repr(value)


P = FaultKey("p", "p", _probability, number_text)
FOR_ROBOT = FaultKey("for", "hold", _seconds(None, positive=True), number_text)

KINDS: dict[str, FaultKind] = {
    kind.name: kind
    for kind in (
        FaultKind("loss", CHANNEL, (P,), summary="each broadcast over a link is lost with probability p"),
        FaultKind(
            "latency",
            CHANNEL,
            (
                FaultKey("delay", "delay", _seconds(0.0), number_text, required=False, default=0.0),
                FaultKey("jitter", "jitter", _seconds(0.0), number_text, required=False, default=0.0),
            ),
            summary="broadcasts arrive delay s later, uniformly +- jitter",
        ),
        FaultKind("duplicate", CHANNEL, (P,), summary="a broadcast arrives twice (one tick apart) with probability p"),
        FaultKind(
            "reorder", CHANNEL, (P,), summary=f"a broadcast is held back 1-{REORDER_MAX_TICKS} ticks with probability p"
        ),
        FaultKind(
            "range", CHANNEL, (FaultKey("range", "range", _metres, number_text),), summary="the communication range (m)"
        ),
        FaultKind(
            "partition",
            CHANNEL,
            (FaultKey("groups", "groups", _groups, lambda g: "|".join(",".join(x) for x in g), numeric=False),),
            summary="links between the groups are cut",
        ),
        FaultKind(
            "noise",
            CHANNEL,
            (FaultKey("sigma", "sigma", _sigma, lambda s: ",".join(number_text(v) for v in s), numeric=False),),
            summary="a burst of Gaussian sensing noise [sx, sy, sth] on own poses and on what is heard",
        ),
        FaultKind("crash", PROCESS, needs_robot=True, summary="SIGKILL of the robot's process"),
        FaultKind("freeze", PROCESS, (FOR_ROBOT,), needs_robot=True, summary="SIGSTOP, then SIGCONT after for s"),
        FaultKind("restart", PROCESS, needs_robot=True, summary="start the robot's process again"),
        FaultKind(
            "link-down",
            PROCESS,
            (FOR_ROBOT,),
            needs_robot=True,
            summary="the robot's network link set down, up again after for s (formation run --netns)",
        ),
        FaultKind("leader-loss", PROCESS, summary="SIGKILL of the current reference robot"),
        FaultKind(
            "world-loss",
            PROCESS,
            (FaultKey("for", "hold", _seconds(0.0), number_text, required=False, default=0.0),),
            summary="SIGKILL of the world; with for, SIGSTOP and SIGCONT after for wall seconds (an outage)",
        ),
        FaultKind("recorder-loss", PROCESS, summary="SIGKILL of the recorder, restarted on a new segment"),
    )
}
CHANNEL_KINDS = tuple(name for name, kind in KINDS.items() if kind.acts_in == CHANNEL)
PROCESS_KINDS = tuple(name for name, kind in KINDS.items() if kind.acts_in == PROCESS)


# ---------------------------------------------------------------------------------------------
# Reading plans


def fault_table(spec: str, source: str = "--fault") -> dict[str, Any]:
    """`KIND key=value ...` (the --fault syntax) as the [[faults]] table it stands for."""
    words = spec.split()
    if not words:
        raise ScenarioError(source, "kind", "empty fault; expected 'KIND key=value ...'")
    table: dict[str, Any] = {"kind": words[0]}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or not key:
            raise ScenarioError(source, f"{words[0]}.{word}", "expected key=value")
        table[key] = parse_value(value)
    return table


def parse_fault(t: Table, ids: Collection[str]) -> Fault:
    """One [[faults]] table, validated against its kind's declaration."""
    kind = KINDS[t.string("kind", choices=KINDS)]
    at = t.number("at", 0.0, low=0.0)
    until = t.number("until", math.inf, low=0.0, finite=False)
    if until <= at:
        raise t.fail("until", f"must be later than at ({at:g}), got {until:g}")
    robot = t.string("robot", "")
    if robot and robot not in ids:
        raise t.fail("robot", f"no robot with id {robot!r}")
    if kind.needs_robot and not robot:
        raise t.fail("robot", f"a {kind.name} fault needs the robot it acts on")
    link = None
    if t.has("link"):
        text = t.string("link")
        ends = tuple(e for e in ids if text.startswith(e + "-") and text[len(e) + 1 :] in ids)
        if len(ends) != 1:
            raise t.fail("link", f"must be 'A-B' with two robot ids, got {text!r}")
        link = (ends[0], text[len(ends[0]) + 1 :])
    names = [key.name for key in kind.keys]
    for name in t.data:
        if name not in COMMON_KEYS and name not in names:
            raise t.fail(name, f"is not a key of a {kind.name} fault (its keys: {', '.join(names) or 'none'})")
    values = {key.field: key.read(t, key.name, ids) for key in kind.keys}
    t.finish()
    return Fault(kind.name, at, until, robot, link, **values)


def parse_fault_text(spec: str, source: str, ids: Collection[str]) -> Fault:
    """One fault in the --fault syntax, validated; its problems are named `source: KIND.KEY`."""
    return parse_fault(_text_table(spec, source), ids)


def _text_table(spec: str, source: str) -> Table:
    table = fault_table(spec, source)
    return Table(source, table["kind"], table)


def parse_plan(
    raw: Any,
    source: str,
    ids: Collection[str],
    prefix: str = "faults",
    flagged: Sequence[str] = (),
    run: tuple[float, int] | None = None,
) -> tuple[Fault, ...]:
    """The [[faults]] array of a scenario. Its last entries may be `flagged`, the --fault specs they were made from:
    their problems are named by the flag (`--fault: loss.p`), not by a place in a file that does not hold them.
    With the `run` (dt, ticks), a fault whose first tick is past the run's last is refused: it would never act."""
    if not isinstance(raw, list):
        raise ScenarioError(source, prefix, f"must be an array of tables, got {describe_value(raw)}")
    written = len(raw) - len(flagged)
    tables = [Table(source, f"{prefix}[{i}]", entry) for i, entry in enumerate(raw[:written])]
    faults = []
    for t in [*tables, *(_text_table(spec, "--fault") for spec in flagged)]:
        fault = parse_fault(t, ids)
        if run is not None and fault.first_tick(run[0]) >= run[1]:
            last = (run[1] - 1) * run[0]
            raise t.fail("at", f"{fault.at:g} s is after the run's last tick ({last:g} s): the fault would never act")
        faults.append(fault)
    return tuple(faults)


def refuse_process_faults(
    faults: Sequence[Fault], command: str, why: str = "runs in one process", flagged: bool = False
) -> None:
    """Process faults need real processes: an in-process run would silently ignore them. `flagged`: the faults are
    the --fault flags', and named by the flag."""
    for i, fault in enumerate(faults):
        if not fault.is_channel:
            raise ScenarioError(
                "--fault" if flagged else command,
                f"{fault.kind}.kind" if flagged else f"faults[{i}].kind",
                f"{fault.kind} is a process fault, carried out only by `formation run`; {command} {why}",
            )


fast_frozen_inits(__name__)
