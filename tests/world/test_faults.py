"""Channel faults inside the world's channel model: each acts on its links, in its window, and only then."""

from __future__ import annotations

import numpy as np
import pytest

from formation.protocol.errors import ScenarioError
from formation.protocol.messages import Broadcast
from formation.world.faults import (
    CHANNEL_KINDS,
    KINDS,
    PROCESS_KINDS,
    Fault,
    fault_table,
    parse_plan,
    refuse_process_faults,
)
from formation.world.model import ChannelParams, WorldParams, WorldState, observe, transmit

IDS = ("A", "B", "C")
POSES = ((0.0, 0.0, 0.0), (5.0, 0.0, 0.0), (10.0, 0.0, 0.0))


def world(*faults: Fault) -> WorldParams:
    return WorldParams(IDS, 0.01, ChannelParams(faults=faults))


def sent(tick: int) -> dict[str, Broadcast]:
    return {rid: Broadcast(rid, tick, tick * 0.01, *POSES[i], 1.0, 0.0, i, "vr") for i, rid in enumerate(IDS)}


def deliveries(params: WorldParams, ticks: int, seed: int = 1) -> list[tuple[int, str, str, int]]:
    """(arrival tick, receiver, sender, sent tick) for broadcasts sent at ticks 0..ticks-1."""
    rng = np.random.default_rng(seed)
    pending: dict[int, tuple[tuple[Broadcast, ...], ...]] = {}
    got = []
    for k in range(ticks + 40):
        obs, pending = observe(params, WorldState(k, POSES), pending, rng)
        got += [(k, rid, b.id, b.tick) for rid in IDS for b in obs[rid].neighbours]
        if k < ticks:
            pending = transmit(params, pending, k, sent(k), rng, POSES)
    return got


def test_no_fault_delivers_everything_once_one_tick_later() -> None:
    got = deliveries(world(), 10)
    assert len(got) == 10 * 6 and all(arrival == sent + 1 for arrival, _, _, sent in got)


def test_partition_cuts_only_the_links_between_groups_and_only_in_its_window() -> None:
    got = deliveries(world(Fault("partition", at=0.05, until=0.08, groups=(("A", "B"), ("C",)))), 12)
    cut = {(r, s, k) for _, r, s, k in got if {r, s} & {"C"} and {r, s} != {"C"}}
    assert all((r, s, k) in cut for r, s in (("A", "C"), ("C", "B")) for k in (0, 4, 8, 11))
    assert not any((r, s, k) in cut for r, s in (("A", "C"), ("C", "B")) for k in (5, 6, 7))
    assert sum(1 for _, r, s, k in got if {r, s} == {"A", "B"}) == 24


def test_a_link_fault_touches_that_pair_alone() -> None:
    got = deliveries(world(Fault("loss", p=1.0, link=("A", "C"))), 10)
    pairs = {frozenset((r, s)) for _, r, s, _ in got}
    assert frozenset(("A", "C")) not in pairs and len(pairs) == 2


def test_latency_with_jitter_stays_within_its_bounds() -> None:
    got = deliveries(world(Fault("latency", delay=0.1, jitter=0.02)), 200)
    lags = np.array([arrival - sent for arrival, _, _, sent in got])
    assert lags.min() >= 1 + 8 and lags.max() <= 1 + 12 and len(set(lags)) >= 4
    assert np.mean(lags) == pytest.approx(11.0, abs=0.3)


def test_duplicate_and_reorder_change_arrivals_as_specified() -> None:
    dup = deliveries(world(Fault("duplicate", p=0.5)), 200)
    assert len(dup) == pytest.approx(200 * 6 * 1.5, rel=0.05)
    late = deliveries(world(Fault("reorder", p=0.5)), 200)
    lags = np.array([arrival - sent for arrival, _, _, sent in late])
    assert len(late) == 1200 and set(lags) <= {1, 2, 3, 4} and np.mean(lags > 1) == pytest.approx(0.5, abs=0.05)


def test_range_fault_shrinks_the_reach_and_noise_burst_only_adds_noise_in_its_window() -> None:
    got = deliveries(world(Fault("range", range=6.0)), 5)
    assert {frozenset((r, s)) for _, r, s, _ in got} == {frozenset(("A", "B")), frozenset(("B", "C"))}
    params = world(Fault("noise", at=0.0, until=0.02, sigma=(1.0, 1.0, 0.0)))
    rng = np.random.default_rng(3)
    noisy, _ = observe(params, WorldState(1, POSES), {}, rng)
    quiet, _ = observe(params, WorldState(5, POSES), {}, rng)
    assert noisy["A"].pose != POSES[0] and quiet["A"].pose == POSES[0]


def test_a_plan_without_active_faults_draws_nothing_from_the_generator() -> None:
    params = world(Fault("loss", p=0.5, at=100.0))
    rng = np.random.default_rng(9)
    transmit(params, {}, 0, sent(0), rng, POSES)
    assert rng.random() == np.random.default_rng(9).random()


PLAN = [
    "loss p=0.2 link=A-B",
    "latency delay=0.1 jitter=0.01 at=5 until=9",
    "duplicate p=0.5 robot=C",
    "reorder p=0.3",
    "range range=12",
    "partition groups=A,B|C",
    "noise sigma=0.5,0.5,0.01 at=1 until=2",
    "crash robot=A at=50",
    "freeze robot=B at=3 for=2",
    "restart robot=A at=60",
    "link-down robot=B at=4 for=3",
    "leader-loss at=20",
    "world-loss at=10 for=5",
    "recorder-loss at=30",
]


@pytest.mark.parametrize("spec", PLAN)
def test_every_kind_reads_back_from_its_own_description(spec: str) -> None:
    (fault,) = parse_plan([fault_table(spec)], "--fault", IDS)
    (again,) = parse_plan([fault_table(fault.describe())], "--fault", IDS)
    assert again == fault and fault.kind == spec.split()[0]


def test_every_kind_is_declared_once_and_acts_in_one_place() -> None:
    assert set(KINDS) == {spec.split()[0] for spec in PLAN}
    assert set(CHANNEL_KINDS) | set(PROCESS_KINDS) == set(KINDS) and not set(CHANNEL_KINDS) & set(PROCESS_KINDS)
    for kind in KINDS.values():
        assert kind.summary and {key.field for key in kind.keys} <= set(Fault.__dataclass_fields__)


def test_an_in_process_run_refuses_process_faults() -> None:
    (crash,) = parse_plan([fault_table("crash robot=A")], "--fault", IDS)
    with pytest.raises(ScenarioError, match="crash is a process fault"):
        refuse_process_faults((Fault("loss", p=0.1), crash), "simulate")
    refuse_process_faults((Fault("loss", p=0.1),), "simulate")


def test_a_process_fault_is_due_on_the_first_tick_at_or_after_its_time_and_never_before_tick_1() -> None:
    cases = [(5.0, 0.01, 500), (7.005, 0.01, 701), (0.3, 0.1, 3), (0.7, 0.1, 7), (0.0, 0.05, 1), (0.049, 0.05, 1)]
    for at, dt, tick in cases:
        fault = Fault("crash", at=at, robot="F1")
        assert fault.due_tick(dt) == tick, (at, dt)
        assert tick * dt >= at - 1e-12 and (tick == 1 or (tick - 1) * dt < at)
    held = {kind: Fault(kind, robot="F1").holds_lockstep for kind in ("crash", "freeze", "restart", "leader-loss")}
    assert all(held.values())
    assert not Fault("world-loss").holds_lockstep and not Fault("loss", p=0.1).holds_lockstep


def test_a_fault_s_text_reads_back_as_the_same_fault_to_the_last_digit() -> None:
    # The launcher gives the world its held faults as text: both must find the same tick (100.0004 s is tick 10001).
    for at in (5.0, 0.1, 100.0004, 0.1 + 0.2, 1e-7, 12345678.9):
        fault = Fault("crash", at=at, until=at + 1.0 / 3.0, robot="A")
        back = parse_plan([fault_table(fault.describe())], "test", IDS)[0]
        assert back == fault and back.due_tick(0.01) == fault.due_tick(0.01), fault.describe()
    assert Fault("crash", at=5.0, robot="A").describe() == "crash at=5 robot=A"
