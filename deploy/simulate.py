"""The in-process simulator: the world step and every robot's agent step, looped in one process.

The distributed runtime calls exactly the same functions; only the transport differs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.agent import AgentState, agent_step
from analysis.metrics import Trajectory, summarize
from deploy.scenario import Scenario
from protocol.keys import FleetKeys
from protocol.messages import Broadcast, Event, Truth
from protocol.wire import encode_broadcast, encode_command, encode_event, encode_observation, encode_truth
from world.model import Pending, Proximity, WorldState, integrate, observe, proximity_events, transmit


@dataclass
class SimResult:
    scenario: Scenario
    trajectory: Trajectory
    commands: np.ndarray
    events: list[Event] = field(default_factory=list)
    wall_time: float = 0.0

    def summary(self, window: tuple[float, float] | None = None) -> dict[str, Any]:
        return build_summary(self.scenario, self.trajectory, self.wall_time, window)


def initial_state(scenario: Scenario) -> WorldState:
    return WorldState(0, tuple(r.pose for r in scenario.robots))


def controller_label(scenario: Scenario) -> str:
    kinds = sorted({r.controller for r in scenario.followers})
    return kinds[0] if len(kinds) == 1 else "mixed"


def build_summary(
    scenario: Scenario, traj: Trajectory, wall_time: float, window: tuple[float, float] | None = None
) -> dict[str, Any]:
    params = scenario.metric_params
    doc: dict[str, Any] = {
        "scenario": scenario.name,
        "duration": scenario.run.duration,
        "dt": scenario.run.dt,
        "controller": controller_label(scenario),
        "ticks": len(traj.ticks),
        "wall_time": wall_time,
    }
    doc.update(summarize(traj, params, window))
    return doc


Sink = Callable[[str, bytes, float], None]
"""Receives every message the run would put on the wire: (key, msgpack payload, simulated time)."""


def simulate(scenario: Scenario, sink: Sink | None = None, keys: FleetKeys | None = None) -> SimResult:
    """Run the scenario to the end in this process and return its ground truth.

    With a sink, every observation, broadcast, command, event and ground-truth message is also encoded
    exactly as the distributed runtime publishes it.
    """
    started = time.perf_counter()
    world = scenario.world_params()
    keys = keys or FleetKeys()
    ids = scenario.ids
    configs = [scenario.agent_config(rid) for rid in ids]
    states = [AgentState() for _ in ids]
    rng = np.random.default_rng(scenario.run.seed)
    dt = scenario.run.dt
    ticks = scenario.run.ticks
    live = (True,) * len(ids)
    truths: list[Truth] = []
    command_rows: list[tuple[tuple[float, float], ...]] = []
    events: list[Event] = []
    state = initial_state(scenario)
    pending: Pending = {}
    close: Proximity = frozenset()
    for _ in range(ticks):
        t = state.time(dt)
        observations, pending = observe(world, state, pending, rng)
        issued: dict[str, tuple[float, float]] = {}
        broadcasts: dict[str, Broadcast] = {}
        modes = []
        tick_events: list[Event] = []
        for i, cfg in enumerate(configs):
            obs = observations[cfg.id]
            out = agent_step(cfg, states[i], obs)
            states[i] = out.state
            cmd = out.command
            issued[cfg.id] = (cmd.v, cmd.omega)
            modes.append(cmd.mode)
            broadcasts[cfg.id] = out.broadcast
            tick_events.extend(out.events)
            if sink is not None:
                sink(keys.obs(cfg.id), encode_observation(obs), t)
                sink(keys.pose(cfg.id), encode_broadcast(out.broadcast), t)
                sink(keys.cmd(cfg.id), encode_command(cmd), t)
        commands = tuple(issued[rid] for rid in ids)
        truth = Truth(state.tick, t, ids, state.poses, commands, tuple(modes), live)
        proximity, close = proximity_events(world, state.poses, t, close)
        tick_events.extend(proximity)
        if sink is not None:
            sink(keys.truth, encode_truth(truth), t)
            for e in tick_events:
                sink(keys.event(e.kind, e.robot), encode_event(e), t)
        events.extend(tick_events)
        truths.append(truth)
        command_rows.append(commands)
        pending = transmit(world, pending, state.tick, broadcasts, rng)
        state = integrate(world, state, issued)
    traj = Trajectory.from_truth(truths, dt, scenario.offsets, scenario.priorities)
    return SimResult(
        scenario,
        traj,
        np.array(command_rows, dtype=np.float64).reshape(ticks, len(ids), 2),
        events,
        time.perf_counter() - started,
    )
