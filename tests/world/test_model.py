"""The world step: exact integration, delay and loss, range filtering, the (40) perturbation, seeded noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation.protocol.body import Body
from formation.protocol.messages import Broadcast
from formation.protocol.unicycle import arc_step
from formation.world.model import (
    ChannelParams,
    Perturbation,
    WorldParams,
    WorldState,
    integrate,
    observe,
    proximity_events,
    transmit,
)


def broadcast(rid: str, x: float, y: float, t: float = 0.0, priority: int = 0, tick: int = 0) -> Broadcast:
    return Broadcast(rid, tick, t, x, y, 0.0, 1.0, 0.0, priority, "vr")


def in_flight(params: WorldParams, state: WorldState, heard: dict[str, Broadcast], rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """The broadcasts of the previous tick, transmitted so that they arrive at state.tick."""
    return transmit(params, {}, state.tick - 1, heard, rng, state.poses)


def test_integrate_carries_every_other_field_of_the_state() -> None:
    """integrate builds the next state field by field (no dataclasses.replace): a field it forgot would be reset
    to its default every tick. Every field here is away from its default, so a forgotten one fails."""
    import dataclasses

    params = WorldParams(("A",), 0.1)
    state = WorldState(
        7, ((1.0, 2.0, 0.3),), {9: ((),)}, frozenset({("unsafe", "A", "B")}), ((1.0, 0.0),), frozenset({"A"})
    )
    defaults = WorldState(0, ())
    assert all(getattr(state, f.name) != getattr(defaults, f.name) for f in dataclasses.fields(WorldState))
    moved = integrate(params, state, [(0.0, 0.0)])
    advanced = {"tick", "poses", "velocities"}
    for f in dataclasses.fields(WorldState):
        if f.name not in advanced:
            assert getattr(moved, f.name) == getattr(state, f.name), f.name
    assert (moved.tick, moved.velocities) == (8, ((0.0, 0.0),))


def test_integrate_is_the_exact_arc_and_a_zero_command_stands_still() -> None:
    params = WorldParams(("A", "B"), 0.1)
    state = WorldState(3, ((0.0, 0.0, 0.0), (5.0, 5.0, 1.0)))
    new = integrate(params, state, [(2.0, 0.5), (0.0, 0.0)])
    assert new.tick == 4
    assert new.poses[0] == pytest.approx(arc_step(0.0, 0.0, 0.0, 2.0, 0.5, 0.1))
    assert new.poses[1] == (5.0, 5.0, 1.0)


def test_observations_carry_own_pose_and_only_neighbours_in_range(rng: np.random.Generator) -> None:
    params = WorldParams(("A", "B", "C"), 0.1, ChannelParams(range=10.0))
    state = WorldState(2, ((0.0, 0.0, 0.0), (6.0, 0.0, 0.0), (20.0, 0.0, 0.0)))
    heard = {rid: broadcast(rid, *state.poses[i][:2]) for i, rid in enumerate(params.ids)}
    obs, remaining = observe(params, state, in_flight(params, state, heard, rng), rng)
    assert remaining == {}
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
    obs, _ = observe(params, state, in_flight(params, state, heard, rng), rng)
    got = obs["B"].neighbours[0]
    s = math.sin(3.0 * t)
    assert got.pose == pytest.approx((1.0 + 0.5 * s, 2.0 + 0.5 * s, 0.3 + 0.2 * s))
    assert obs["A"].neighbours[0].pose == (9.0, 0.0, 0.0)


def test_noise_is_seeded() -> None:
    params = WorldParams(("A", "B"), 0.01, ChannelParams(own_sigma=(0.1, 0.1, 0.01), neighbour_sigma=(0.2, 0.2, 0.0)))
    state = WorldState(0, ((0.0, 0.0, 0.0), (5.0, 0.0, 0.0)))
    heard = {"A": broadcast("A", 0.0, 0.0), "B": broadcast("B", 5.0, 0.0)}
    pending = transmit(params, {}, -1, heard, np.random.default_rng(0), state.poses)
    one = observe(params, state, pending, np.random.default_rng(5))
    two = observe(params, state, pending, np.random.default_rng(5))
    three = observe(params, state, pending, np.random.default_rng(6))
    assert one == two
    assert one != three
    assert one[0]["A"].pose != (0.0, 0.0, 0.0)


def test_delay_holds_a_broadcast_for_its_ticks_then_delivers_it_once(rng: np.random.Generator) -> None:
    params = WorldParams(("A", "B"), 0.01, ChannelParams(delay=0.05))
    assert params.channel.lag_ticks(params.dt) == 6
    poses = ((0.0, 0.0, 0.0), (5.0, 0.0, 0.0))
    pending = transmit(params, {}, 10, {"A": broadcast("A", 0.0, 0.0, 0.10, tick=10)}, rng, poses)
    delivered = []
    for tick in range(11, 20):
        obs, pending = observe(params, WorldState(tick, poses), pending, rng)
        delivered += [(tick, b.id) for b in obs["B"].neighbours]
        assert obs["A"].neighbours == ()
    assert delivered == [(16, "A")]
    assert pending == {}


@pytest.mark.parametrize("p", [0.0, 0.3, 1.0])
def test_loss_drops_each_link_with_its_probability(p: float) -> None:
    ids = tuple(f"R{i}" for i in range(5))
    params = WorldParams(ids, 0.01, ChannelParams(loss=p))
    heard = {rid: broadcast(rid, float(i), 0.0) for i, rid in enumerate(ids)}
    rng = np.random.default_rng(3)
    trials, arrived = 400, 0
    for _ in range(trials):
        rows = transmit(params, {}, 0, heard, rng, [(b.x, b.y, b.theta) for b in heard.values()])[1]
        arrived += sum(len(row) for row in rows)
    links = trials * len(ids) * (len(ids) - 1)
    # The delivered fraction has a binomial standard deviation of at most 0.0056 here: over 5 sigma.
    assert arrived / links == pytest.approx(1.0 - p, abs=0.03)


def test_proximity_events_fire_once_on_entry_per_level() -> None:
    params = WorldParams(("A", "B"), 0.01, body=Body(D=3.0, d=1.0))
    far, unsafe, contact = (
        ((0.0, 0.0, 0.0), (9.0, 0.0, 0.0)),
        ((0.0, 0.0, 0.0), (7.0, 0.0, 0.0)),
        (
            (0.0, 0.0, 0.0),
            (5.0, 0.0, 0.0),
        ),
    )
    events, close = proximity_events(params, far, 0.0, frozenset())
    assert events == [] and close == frozenset()
    events, close = proximity_events(params, unsafe, 0.1, close)
    assert [e.kind for e in events] == ["unsafe"] and events[0].detail.startswith("A-B at 7.000")
    events, close = proximity_events(params, contact, 0.2, close)
    assert [e.kind for e in events] == ["contact"]
    events, close = proximity_events(params, contact, 0.3, close)
    assert events == []


def test_the_world_clamps_an_over_limit_command_and_says_so_once() -> None:
    from formation.protocol.body import Limits
    from formation.world.model import begin_tick, finish_tick

    params = WorldParams(("A", "B"), 0.1, limits=Limits(v_max=5.0, omega_max=0.5, a_max=10.0))
    state = WorldState(0, ((0.0, 0.0, 0.0), (50.0, 0.0, 0.0)))
    rng = np.random.default_rng(0)
    kinds = []
    for k in range(3):
        _, state = begin_tick(params, state, rng)
        done = finish_tick(params, state, [(300.0, -4.0), (1.0, 0.0)], ["vr", "vr"], [True, True], {}, rng)
        state = done.state
        kinds += [(k, e.kind, e.robot) for e in done.events]
        # What the world integrated is what the motors can do: at most a_max dt faster than the tick before.
        assert done.truth.commands[0] == (min(5.0, 1.0 * (k + 1)), -0.5)
        assert done.truth.commands[1] == (1.0, 0.0) and done.truth.saturated == (True, False)
    assert kinds == [(0, "saturation", "A")]  # an event when it starts, not every tick
