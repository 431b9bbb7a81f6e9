"""The pure world step: world state + commands -> new state, and state + broadcasts -> observations.

Only the world holds ground truth. Robots receive an `Observation`: their own pose through the
sensing-noise model, and their neighbours' broadcasts through the channel model (communication
range, the deterministic perturbation of (40), Gaussian noise). All randomness comes from the
generator passed in, drawn in a fixed order so that a seed fixes the run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from protocol.messages import Broadcast, Observation
from protocol.unicycle import arc_step, wrap_angle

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


@dataclass(frozen=True, slots=True)
class WorldState:
    tick: int
    poses: tuple[Pose, ...]

    def time(self, dt: float) -> float:
        return self.tick * dt


def integrate(params: WorldParams, state: WorldState, commands: Mapping[str, tuple[float, float]]) -> WorldState:
    """Advance every robot by one tick under its held command; a robot with no command stands still."""
    dt = params.dt
    poses = []
    for rid, (x, y, th) in zip(params.ids, state.poses, strict=True):
        v, omega = commands.get(rid, (0.0, 0.0))
        nx, ny, nth = arc_step(x, y, th, v, omega, dt)
        poses.append((nx, ny, wrap_angle(nth)))
    return WorldState(state.tick + 1, tuple(poses))


def _noisy(pose: Pose, sigma: Triple, rng: np.random.Generator) -> Pose:
    n = rng.normal(0.0, 1.0, 3)
    return pose[0] + sigma[0] * float(n[0]), pose[1] + sigma[1] * float(n[1]), pose[2] + sigma[2] * float(n[2])


def observe(
    params: WorldParams, state: WorldState, broadcasts: Mapping[str, Broadcast], rng: np.random.Generator
) -> dict[str, Observation]:
    """Each robot's observation for this tick: its sensed pose and the broadcasts in range."""
    channel = params.channel
    t = state.time(params.dt)
    heard: dict[str, Broadcast] = dict(broadcasts)
    for p in channel.perturbations:
        b = heard.get(p.robot)
        if b is not None:
            ox, oy, oth = p.offset(b.t)
            heard[p.robot] = _replace_pose(b, (b.x + ox, b.y + oy, b.theta + oth))
    limited = math.isfinite(channel.range)
    noisy_own, noisy_neighbour = channel.noisy_own, channel.noisy_neighbour
    observations = {}
    for i, rid in enumerate(params.ids):
        own = state.poses[i]
        if noisy_own:
            own = _noisy(own, channel.own_sigma, rng)
        neighbours = []
        for j, other in enumerate(params.ids):
            b = heard.get(other)
            if j == i or b is None:
                continue
            if limited:
                xi, yi, _ = state.poses[i]
                xj, yj, _ = state.poses[j]
                if math.hypot(xi - xj, yi - yj) > channel.range:
                    continue
            if noisy_neighbour:
                b = _replace_pose(b, _noisy(b.pose, channel.neighbour_sigma, rng))
            neighbours.append(b)
        observations[rid] = Observation(rid, state.tick, t, own[0], own[1], own[2], tuple(neighbours))
    return observations


def _replace_pose(b: Broadcast, pose: Pose) -> Broadcast:
    return Broadcast(b.id, b.tick, b.t, pose[0], pose[1], pose[2], b.v, b.omega, b.priority, b.mode, b.leaders)
