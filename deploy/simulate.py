"""The in-process simulator: the world step and every robot's agent step, looped in one process.

The distributed runtime calls exactly the same functions; only the transport differs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.agent import AgentState, agent_step
from analysis.metrics import MODE_CODE, MetricParams, Trajectory, summarize
from deploy.scenario import Scenario
from protocol.messages import Broadcast, Event
from world.model import WorldState, integrate, observe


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
    params = MetricParams(scenario.supervisor.D, scenario.supervisor.d, scenario.run.tolerance)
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


def simulate(scenario: Scenario) -> SimResult:
    """Run the scenario to the end in this process and return its ground truth."""
    started = time.perf_counter()
    world = scenario.world_params()
    ids = scenario.ids
    configs = [scenario.agent_config(rid) for rid in ids]
    states = [AgentState() for _ in ids]
    rng = np.random.default_rng(scenario.run.seed)
    ticks = scenario.run.ticks
    n = len(ids)
    pose_rows: list[tuple[tuple[float, float, float], ...]] = []
    command_rows: list[list[tuple[float, float]]] = []
    mode_rows: list[list[int]] = []
    events: list[Event] = []
    state = initial_state(scenario)
    broadcasts: dict[str, Broadcast] = {}
    for _ in range(ticks):
        observations = observe(world, state, broadcasts, rng)
        issued: dict[str, tuple[float, float]] = {}
        row_commands = []
        row_modes = []
        for i, cfg in enumerate(configs):
            out = agent_step(cfg, states[i], observations[cfg.id])
            states[i] = out.state
            cmd = out.command
            issued[cfg.id] = row_command = (cmd.v, cmd.omega)
            row_commands.append(row_command)
            row_modes.append(MODE_CODE[cmd.mode])
            broadcasts[cfg.id] = out.broadcast
            if out.events:
                events.extend(out.events)
        pose_rows.append(state.poses)
        command_rows.append(row_commands)
        mode_rows.append(row_modes)
        state = integrate(world, state, issued)
    leader = ids.index(scenario.leader.id)
    traj = Trajectory(
        ids=ids,
        dt=scenario.run.dt,
        ticks=np.arange(ticks, dtype=np.int64),
        poses=np.array(pose_rows, dtype=np.float64).reshape(ticks, n, 3),
        modes=np.array(mode_rows, dtype=np.int64).reshape(ticks, n),
        reference=np.full(ticks, leader, dtype=np.int64),
        offsets={r.id: r.offset for r in scenario.followers},
    )
    return SimResult(
        scenario,
        traj,
        np.array(command_rows, dtype=np.float64).reshape(ticks, n, 2),
        events,
        time.perf_counter() - started,
    )
