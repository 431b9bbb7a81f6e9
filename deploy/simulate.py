"""The in-process simulator: the world's tick and every robot's agent step, looped in one process.

The world process runs the very same `begin_tick` and `finish_tick` around the same `agent_step`s;
only the transport differs, which is why a lockstep run and this loop give byte-identical ground truth.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation.agents.agent import AgentState, agent_step
from formation.analysis.metrics import Trajectory, summary_document
from formation.deploy.scenario import Scenario
from formation.protocol.collector import collector_paused
from formation.protocol.errors import ScenarioError
from formation.protocol.keys import FleetKeys
from formation.protocol.messages import Broadcast, Event, Truth
from formation.protocol.wire import encode_broadcast, encode_command, encode_event, encode_observation, encode_truth
from formation.world.faults import refuse_process_faults
from formation.world.model import begin_tick, finish_tick


@dataclass
class SimResult:
    scenario: Scenario
    trajectory: Trajectory
    commands: np.ndarray
    events: list[Event] = field(default_factory=list)
    wall_time: float = 0.0

    def summary(self, window: tuple[float, float] | None = None) -> dict[str, Any]:
        return summary_document(self.scenario, self.trajectory, self.wall_time, window)


Sink = Callable[[str, bytes, float], None]
"""Receives every message the run would put on the wire: (key, msgpack payload, simulated time)."""


HELD_PER_ROBOT_TICK = 600
"""Bytes a run in process holds per robot and tick until it ends (its ground truth): 450-540 measured, column, grid9."""


def refuse_beyond_memory(scenario: Scenario) -> None:
    """Refuse, before it starts, a run whose ground truth cannot fit in this machine's memory: it would compute
    for hours and then be killed with nothing to show (a mistyped run.duration, for instance)."""
    robot_ticks = scenario.run.ticks * len(scenario.ids)
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if robot_ticks * HELD_PER_ROBOT_TICK > have:
        raise ScenarioError(
            scenario.source, "run.duration",
            f"{scenario.run.duration:g} s at dt = {scenario.run.dt:g} s is {robot_ticks:.3g} robot-ticks, whose ground "
            f"truth (about {HELD_PER_ROBOT_TICK} B each) would not fit in this machine's {have / 2**30:.1f} GiB",
        )  # fmt: skip


def simulate(scenario: Scenario, sink: Sink | None = None, keys: FleetKeys | None = None) -> SimResult:
    """Run the scenario to the end in this process and return its ground truth.

    With a sink, every observation, broadcast, command, event and ground-truth message is also encoded
    exactly as the distributed runtime publishes it. Process faults need real processes: refused here.
    """
    refuse_process_faults(scenario.faults, "simulate")
    refuse_beyond_memory(scenario)
    with collector_paused():  # a tick's messages and states are acyclic: reference counting frees them
        return _simulate(scenario, sink, keys or FleetKeys())


def _simulate(scenario: Scenario, sink: Sink | None, keys: FleetKeys) -> SimResult:
    started = time.perf_counter()
    config = scenario.world_config()
    world = config.params
    configs = [scenario.agent_config(rid) for rid in world.ids]
    states = [AgentState() for _ in configs]
    rng = config.generator()
    live = (True,) * len(configs)
    truths: list[Truth] = []
    events: list[Event] = []
    state = config.initial_state()
    for _ in range(config.ticks):
        t = state.time(world.dt)
        observations, state = begin_tick(world, state, rng)
        commands: list[tuple[float, float]] = []
        broadcasts: dict[str, Broadcast] = {}
        modes = []
        for i, cfg in enumerate(configs):
            obs = observations[cfg.id]
            out = agent_step(cfg, states[i], obs)
            states[i] = out.state
            cmd = out.command
            commands.append((cmd.v, cmd.omega))
            modes.append(cmd.mode)
            broadcasts[cfg.id] = out.broadcast
            events.extend(out.events)
            if sink is not None:
                sink(keys.obs(cfg.id), encode_observation(obs), t)
                sink(keys.pose(cfg.id), encode_broadcast(out.broadcast), t)
                sink(keys.cmd(cfg.id), encode_command(cmd), t)
                for e in out.events:
                    sink(keys.event(e.kind, e.robot), encode_event(e), t)
        done = finish_tick(world, state, commands, modes, live, broadcasts, rng)
        state = done.state
        truths.append(done.truth)
        events.extend(done.events)
        if sink is not None:
            sink(keys.truth, encode_truth(done.truth), t)
            for e in done.events:
                sink(keys.event(e.kind, e.robot), encode_event(e), t)
    traj = Trajectory.from_truth(truths, world.dt, scenario.offsets, scenario.priorities)
    return SimResult(
        scenario,
        traj,
        np.array([g.commands for g in truths], dtype=np.float64).reshape(config.ticks, len(configs), 2),
        events,
        time.perf_counter() - started,
    )
