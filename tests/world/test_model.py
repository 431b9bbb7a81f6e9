"""The world step: exact integration, range filtering, the (40) perturbation, seeded noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.messages import Broadcast
from protocol.unicycle import arc_step
from world.model import ChannelParams, Perturbation, WorldParams, WorldState, integrate, observe


def broadcast(rid: str, x: float, y: float, t: float = 0.0, priority: int = 0) -> Broadcast:
    return Broadcast(rid, 0, t, x, y, 0.0, 1.0, 0.0, priority, "vr")


def test_integrate_is_the_exact_arc_and_a_missing_command_stands_still() -> None:
    params = WorldParams(("A", "B"), 0.1)
    state = WorldState(3, ((0.0, 0.0, 0.0), (5.0, 5.0, 1.0)))
    new = integrate(params, state, {"A": (2.0, 0.5)})
    assert new.tick == 4
    assert new.poses[0] == pytest.approx(arc_step(0.0, 0.0, 0.0, 2.0, 0.5, 0.1))
    assert new.poses[1] == (5.0, 5.0, 1.0)


def test_observations_carry_own_pose_and_only_neighbours_in_range(rng: np.random.Generator) -> None:
    params = WorldParams(("A", "B", "C"), 0.1, ChannelParams(range=10.0))
    state = WorldState(2, ((0.0, 0.0, 0.0), (6.0, 0.0, 0.0), (20.0, 0.0, 0.0)))
    heard = {rid: broadcast(rid, *state.poses[i][:2]) for i, rid in enumerate(params.ids)}
    obs = observe(params, state, heard, rng)
    assert obs["A"].pose == (0.0, 0.0, 0.0) and obs["A"].t == pytest.approx(0.2)
    assert [b.id for b in obs["A"].neighbours] == ["B"]
    assert [b.id for b in obs["B"].neighbours] == ["A"]
    assert obs["C"].neighbours == ()


def test_perturbation_40_is_applied_to_the_broadcast_as_heard(rng: np.random.Generator) -> None:
    pert = Perturbation("A", (0.5, 0.5, 0.2), 3.0)
    params = WorldParams(("A", "B"), 0.01, ChannelParams(perturbations=(pert,)))
    state = WorldState(0, ((1.0, 2.0, 0.3), (9.0, 0.0, 0.0)))
    t = 0.37
    heard = {"A": Broadcast("A", 37, t, 1.0, 2.0, 0.3, 2.5, 0.0, 0, "lead"), "B": broadcast("B", 9.0, 0.0, t, 1)}
    got = observe(params, state, heard, rng)["B"].neighbours[0]
    s = math.sin(3.0 * t)
    assert got.pose == pytest.approx((1.0 + 0.5 * s, 2.0 + 0.5 * s, 0.3 + 0.2 * s))
    assert observe(params, state, heard, rng)["A"].neighbours[0].pose == (9.0, 0.0, 0.0)


def test_noise_is_seeded() -> None:
    params = WorldParams(("A", "B"), 0.01, ChannelParams(own_sigma=(0.1, 0.1, 0.01), neighbour_sigma=(0.2, 0.2, 0.0)))
    state = WorldState(0, ((0.0, 0.0, 0.0), (5.0, 0.0, 0.0)))
    heard = {"A": broadcast("A", 0.0, 0.0), "B": broadcast("B", 5.0, 0.0)}
    one = observe(params, state, heard, np.random.default_rng(5))
    two = observe(params, state, heard, np.random.default_rng(5))
    three = observe(params, state, heard, np.random.default_rng(6))
    assert one == two
    assert one != three
    assert one["A"].pose != (0.0, 0.0, 0.0)
