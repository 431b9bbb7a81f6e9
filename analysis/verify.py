"""`formation verify`: re-run every robot's controller on the observations recorded for it.

The agent step is pure, so a robot's commands and broadcasts are a function of its configuration and the
sequence of observations it was delivered. Replaying that sequence through `agent_step` must give the
recorded commands back bit for bit; the first field that differs is reported. With `--set` overrides
the check becomes a regression test of a controller change: where does the changed law first act?
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.agents.agent import AgentState, agent_step
from formation.analysis.log import LogRecords, read_run, segments
from formation.analysis.report import scenario_from_log
from formation.protocol.errors import DecodeError
from formation.protocol.messages import Broadcast, Command, Observation
from formation.protocol.wire import decode_broadcast, decode_command, decode_observation

COMMAND_FIELDS = ("v", "omega", "mode")
BROADCAST_FIELDS = ("x", "y", "theta", "v", "omega", "priority", "mode", "leaders")


@dataclass(frozen=True, slots=True)
class Divergence:
    robot: str
    tick: int
    message: str
    field: str
    recorded: Any
    recomputed: Any

    def __str__(self) -> str:
        return (
            f"{self.robot} tick {self.tick}: {self.message}.{self.field} recorded {self.recorded!r}, "
            f"recomputed {self.recomputed!r}"
        )


@dataclass(frozen=True, slots=True)
class Verdict:
    robots: dict[str, int]
    """Ticks checked per robot."""
    divergence: Divergence | None
    missing: dict[str, int]
    """Per robot, observations whose command is not in the log (not checked)."""
    undecodable: int = 0
    """Observation, command and pose samples that did not decode (damaged, or of another wire version)."""


def _recorded(path: Path) -> tuple[dict[str, dict[str, dict[int, Any]]], int]:
    """Per robot: its observations, commands and broadcasts by tick, decoded, from every segment; and how many
    such samples did not decode."""
    found: dict[str, dict[str, dict[int, Any]]] = {}
    undecodable = 0
    decoders: dict[str, Any] = {"obs": decode_observation, "cmd": decode_command, "pose": decode_broadcast}
    every = (r for part in segments(path) for r in LogRecords(part).messages())
    for record in every:
        topic = record[1].topic
        parts = topic.rsplit("/", 3)
        if len(parts) != 4 or parts[3] not in decoders or parts[1] not in ("world", "robot"):
            continue
        try:
            message = decoders[parts[3]](record[2].data)
        except DecodeError:
            undecodable += 1
            continue
        found.setdefault(parts[2], {"obs": {}, "cmd": {}, "pose": {}})[parts[3]].setdefault(message.tick, message)
    return found, undecodable


def verify(path: str | Path, overrides: Sequence[str] = ()) -> Verdict:
    path = Path(path)
    log = read_run(path)
    scenario = scenario_from_log(log, tuple(overrides))
    recorded, undecodable = _recorded(path)
    checked: dict[str, int] = {}
    missing: dict[str, int] = {}
    first: Divergence | None = None
    for rid in scenario.ids:
        cfg = scenario.agent_config(rid)
        streams = recorded.get(rid, {"obs": {}, "cmd": {}, "pose": {}})
        state = AgentState()
        checked[rid] = missing[rid] = 0
        restarts = sorted(
            e.t for e in log.events if e.kind == "fault" and e.robot == rid and e.detail.startswith("restart")
        )
        for tick in sorted(streams["obs"]):
            obs: Observation = streams["obs"][tick]
            cmd: Command | None = streams["cmd"].get(tick)
            if cmd is None:
                # Not answered: the robot was down, or skipped it as stale (it acts on the newest only).
                missing[rid] += 1
                continue
            if restarts and obs.t >= restarts[0]:
                restarts.pop(0)
                state = AgentState()  # a restarted process starts afresh
            out = agent_step(cfg, state, obs)
            state = out.state
            checked[rid] += 1
            found = _compare(rid, tick, "cmd", cmd, out.command, COMMAND_FIELDS)
            pose: Broadcast | None = streams["pose"].get(tick)
            if found is None and pose is not None:
                found = _compare(rid, tick, "pose", pose, out.broadcast, BROADCAST_FIELDS)
            if found is not None:
                if first is None or (found.tick, found.robot) < (first.tick, first.robot):
                    first = found
                break
    return Verdict(checked, first, missing, undecodable)


def _compare(
    rid: str, tick: int, name: str, recorded: Any, recomputed: Any, fields: tuple[str, ...]
) -> Divergence | None:
    for f in fields:
        a, b = getattr(recorded, f), getattr(recomputed, f)
        if a != b:
            return Divergence(rid, tick, name, f, a, b)
    return None
