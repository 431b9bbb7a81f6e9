"""The agent step's memory of neighbours: newest broadcast wins, a lost message is bridged, old data expires."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.agents.agent import (
    AgentState,
    agent_step,
    heading_settling_rate,
    peers_now,
    predict,
    remember,
    tracking_command,
    vr_command,
)
from formation.deploy.scenario import bundled, load_scenario
from formation.protocol.messages import MODES, Broadcast, Observation
from formation.protocol.unicycle import arc_step
from tests.conftest import scenario


def b(rid: str, tick: int, x: float = 0.0, priority: int = 0) -> Broadcast:
    return Broadcast(rid, tick, tick * 0.01, x, 0.0, 0.0, 2.0, 0.1, priority, "lead")


def obs(tick: int, *neighbours: Broadcast) -> Observation:
    return Observation("F1", tick, tick * 0.01, 0.0, -10.0, 0.0, neighbours)


def test_remember_keeps_the_newest_broadcast_per_neighbour_even_when_reordered() -> None:
    heard = remember((), obs(5, b("R", 4, 1.0), b("F2", 4, 3.0)), max_age=0.5)
    heard = remember(heard, obs(6, b("R", 3, 9.0)), max_age=0.5)
    assert {m.id: m.x for m in heard} == {"R": 1.0, "F2": 3.0}
    heard = remember(heard, obs(7, b("R", 6, 2.0)), max_age=0.5)
    assert {m.id: m.x for m in heard} == {"R": 2.0, "F2": 3.0}


def test_remember_forgets_data_older_than_max_age_and_ignores_its_own_echo() -> None:
    heard = remember((), obs(10, b("R", 9), Broadcast("F1", 9, 0.09, 0, 0, 0, 0, 0, 1, "vr")), max_age=0.05)
    assert [m.id for m in heard] == ["R"]
    assert [m.id for m in remember(heard, obs(13), 0.05)] == ["R"]  # 0.04 s old: still used
    assert remember(heard, obs(15), 0.05) == ()  # 0.06 s old: never used


def test_peers_are_predicted_along_their_arc_to_the_observation_time() -> None:
    (peer,) = peers_now((b("R", 10, 5.0),), 0.13)
    assert (peer.x, peer.y, peer.theta) == pytest.approx(arc_step(5.0, 0.0, 0.0, 2.0, 0.1, 0.03))


def test_a_lost_broadcast_is_bridged_instead_of_dropping_to_hold() -> None:
    sc = scenario("column")
    cfg = sc.agent_config("F1")
    r = sc.robot("R")
    leader = Broadcast("R", 0, 0.0, *r.pose, *r.velocity, 0, "lead", lead=True)
    first = agent_step(cfg, AgentState(), Observation("F1", 1, 0.01, *sc.robot("F1").pose, (leader,)))
    second = agent_step(cfg, first.state, Observation("F1", 2, 0.02, *sc.robot("F1").pose, ()))
    assert first.command.mode != "hold" and second.command.mode == first.command.mode
    assert second.command.v != 0.0


coordinate = st.floats(-1e6, 1e6, allow_nan=False)
heading = st.floats(-10.0, 10.0, allow_nan=False)
speed = st.floats(-100.0, 100.0, allow_nan=False)
peer = st.builds(
    Broadcast,
    st.sampled_from(["R", "F2", "X"]),
    st.integers(0, 100),
    st.floats(0.0, 1.0),
    coordinate,
    coordinate,
    heading,
    speed,
    speed,
    st.integers(0, 3),
    st.sampled_from(MODES),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(coordinate, coordinate, heading, st.lists(peer, max_size=4)), min_size=1, max_size=4))
def test_any_finite_observation_sequence_gives_finite_commands(steps) -> None:  # type: ignore[no-untyped-def]
    cfg = scenario("column").agent_config("F1")
    state = AgentState()
    for tick, (x, y, th, neighbours) in enumerate(steps):
        out = agent_step(cfg, state, Observation("F1", tick, tick * 0.01, x, y, th, tuple(neighbours)))
        state = out.state
        # The laws themselves stay finite: the last-resort guard (which would stop the robot) never fires.
        assert not [e for e in out.events if e.kind == "nonfinite_command"], out.events
        assert math.isfinite(out.command.v) and math.isfinite(out.command.omega)
        assert out.command.mode in MODES


def test_a_non_finite_command_is_replaced_by_a_stop_and_said() -> None:
    """The guard behind every law: positions near the float range overflow the VR law to inf."""
    sc = scenario("column")
    cfg = sc.agent_config("F1")
    r = sc.robot("R")
    leader = Broadcast("R", 0, 0.0, *r.pose, *r.velocity, 0, "lead", lead=True)
    out = agent_step(cfg, AgentState(), Observation("F1", 1, 0.01, -1e308, 1e308, 0.0, (leader,)))
    assert (out.command.v, out.command.omega) == (0.0, 0.0)
    assert [e.kind for e in out.events if e.kind == "nonfinite_command"] == ["nonfinite_command"]


def test_a_follower_out_of_the_leaders_range_learns_the_reference_from_a_relay() -> None:
    sc = scenario("column")
    cfg = sc.agent_config("F2")
    r = sc.robot("R")
    lead = Broadcast("R", 0, 0.0, *r.pose, *r.velocity, 0, "lead", lead=True)
    # F1 heard R and relays it; F2 hears only F1.
    f1 = Broadcast("F1", 0, 0.0, 70.0, -10.0, 0.0, 2.5, 0.0, 1, "vr", ref=lead)
    out = agent_step(cfg, AgentState(), Observation("F2", 1, 0.01, *sc.robot("F2").pose, (f1,)))
    assert out.command.mode != "hold" and out.broadcast.ref is not None and out.broadcast.ref.id == "R"
    direct = agent_step(cfg, AgentState(), Observation("F2", 1, 0.01, *sc.robot("F2").pose, (lead, f1)))
    assert (out.command.v, out.command.omega) == (direct.command.v, direct.command.omega)


def test_a_relayed_reference_ages_against_max_age_like_a_direct_broadcast() -> None:
    sc = scenario("column")
    cfg = sc.agent_config("F2")
    r = sc.robot("R")
    old = Broadcast("R", 0, 0.0, *r.pose, *r.velocity, 0, "lead", lead=True)
    # F1's broadcast is fresh, but the reference state it relays is older than max_age (0.5 s).
    f1 = Broadcast("F1", 60, 0.6, 70.0, -10.0, 0.0, 2.5, 0.0, 1, "vr", ref=old)
    out = agent_step(cfg, AgentState(), Observation("F2", 61, 0.61, *sc.robot("F2").pose, (f1,)))
    assert out.command.mode == "hold" and (out.command.v, out.command.omega) == (0.0, 0.0)


def test_a_reference_heard_failing_stops_being_the_reference_at_once_whatever_older_relays_say() -> None:
    sc = scenario("column")
    cfg = sc.agent_config("F1")
    r = sc.robot("R")
    lead = Broadcast("R", 0, 0.0, *r.pose, *r.velocity, 0, "lead", lead=True)
    state = agent_step(cfg, AgentState(), Observation("F1", 1, 0.01, *sc.robot("F1").pose, (lead,))).state
    assert [b.id for b in state.references] == ["R"]
    failed = Broadcast("R", 2, 0.02, *r.pose, 0.0, 0.0, 0, "failed")
    # F2 still relays R's state from before the failure; F1's direct news of the failure is newer.
    f2 = Broadcast("F2", 2, 0.02, 50.0, -15.0, 0.0, 2.5, 0.0, 2, "vr", ref=lead)
    out = agent_step(cfg, state, Observation("F1", 3, 0.03, *sc.robot("F1").pose, (failed, f2)))
    assert out.command.mode == "lead"


def test_only_a_robot_that_says_it_leads_is_a_reference() -> None:
    sc = scenario("column")
    f1 = Broadcast("F1", 0, 0.0, 70.0, -10.0, 0.0, 2.5, 0.0, 1, "vr")
    out = agent_step(sc.agent_config("F2"), AgentState(), Observation("F2", 1, 0.01, *sc.robot("F2").pose, (f1,)))
    assert out.command.mode == "hold"


def test_a_robot_without_progress_says_it_is_stuck_and_ranks_above_followers() -> None:
    sc = scenario("column", "progress.stuck_time=0.5")
    cfg = sc.agent_config("F2")
    r = sc.robot("R")
    state, stuck = AgentState(), None
    for k in range(1, 80):
        t = k * 0.01
        lead = Broadcast("R", k - 1, t - 0.01, *r.pose, 0.0, 0.0, 0, "lead", lead=True)  # R stands still
        # F2 is held where it is (as if boxed in): the same pose every tick, far from its slot.
        out = agent_step(cfg, state, Observation("F2", k, t, 50.0, -15.0, 0.0, (lead,)))
        state = out.state
        if stuck is None and out.broadcast.stuck:
            stuck = (t, [e for e in out.events if e.kind == "stuck"])
    assert stuck is not None and stuck[0] == pytest.approx(0.5 + 0.01, abs=0.011) and len(stuck[1]) == 1


def test_the_supervisor_predicts_with_the_command_the_motors_allow() -> None:
    # F2 12 m behind a standing F1, its slot 55 m ahead: feedback linearization asks 5.75 m/s, which would close
    # 5.75 m in the 1 s lookahead (predicted unsafe); motors of 3 m/s close 3 m (predicted 9 m: safe).
    R = Broadcast("R", 0, 0.0, 100.0, 0.0, 0.0, 2.5, 0.0, 0, "lead", lead=True)
    F1 = Broadcast("F1", 0, 0.0, 42.0, 0.0, 0.0, 0.0, 0.0, 1, "vr")
    modes = {}
    for v_max in ("inf", "3.0"):
        cfg = load_scenario(bundled("column"), [f"limits.v_max={v_max}"], controller="fl").agent_config("F2")
        out = agent_step(cfg, AgentState(), Observation("F2", 1, 0.0, 30.0, 0.0, 0.0, (R, F1)))
        modes[v_max] = out.command.mode
    assert modes == {"inf": "ll_follower", "3.0": "vr"}


def test_a_follower_parks_only_when_the_lead_stands_still() -> None:
    """Every slot stands still then; a slot at the centre of a lead turn (l = 0, r = -v / omega) stands still too,
    but its heading turns, so it is left to VR tracking; the paper's rules never park."""
    cfg = scenario("column").agent_config("F1")
    assert not cfg.parked
    assert replace(cfg, lead_velocity=(0.0, 0.0)).parked
    assert not replace(cfg, lead_velocity=(2.0, 0.1), offset=(-20.0, 0.0)).parked
    assert not replace(
        replace(cfg, lead_velocity=(0.0, 0.0)), supervisor=scenario("column", "supervisor.rules=paper").supervisor
    ).parked


def test_the_slot_angle_comes_from_the_planned_lead_turn_not_the_references_momentary_one() -> None:
    """A reference that turns for a moment (its safety layer steering it) leaves the followers of a straight plan on
    the paper's VR tracking, to the bit; with a turning plan the same broadcast is tracked by the slot's heading."""
    straight = scenario("column").agent_config("F1")
    paper = replace(straight, supervisor=replace(straight.supervisor, slot_tracking=False))
    turning = replace(straight, lead_velocity=(2.5, 0.05))
    ref = Broadcast("R", 10, 0.1, 100.0, 0.0, 0.3, 1.2, 0.4, 0, "lead", (), None, True, False)
    obs = Observation("F1", 10, 0.1, 70.0, -10.0, 0.2, (ref,))
    commands = [agent_step(cfg, AgentState(), obs).command for cfg in (straight, paper, turning)]
    assert (commands[0].v, commands[0].omega) == (commands[1].v, commands[1].omega)
    assert commands[0].mode == commands[1].mode == "vr"
    assert (commands[2].v, commands[2].omega) != (commands[0].v, commands[0].omega)


def test_orientation_tracking_on_a_turn_keeps_pace_with_the_slot_not_the_reference() -> None:
    # The slot 40 m to the left of a lead at (2 m/s, 0.1 rad/s) lies beyond the turn's centre: it moves backwards at
    # 2 m/s, so a robot facing the way it moves drives forwards at 2 m/s (the reference's own speed would reverse it).
    cfg = replace(scenario("column").agent_config("F1"), lead_velocity=(2.0, 0.1), offset=(-40.0, 0.0))
    phi = cfg.slot_angle
    assert abs(phi) == pytest.approx(math.pi)
    reference = predict(Broadcast("R", 0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.1, 0, "lead", (), None, True, False), 0.0)
    for heading in (math.pi, math.pi - 0.5):
        v, _ = tracking_command(cfg, "orientation", (0.0, 40.0, heading), reference, 0.0, phi)
        assert v == pytest.approx(2.0 * math.cos(heading - math.pi), abs=1e-12)


def test_far_from_its_slot_a_robot_turns_at_omega_max_and_keeps_its_speed() -> None:
    """Approach asks for more turn than a slow-turning robot has whenever its heading is off; scaling v down with
    omega (as every other mode does, keeping the curvature) made such robots crawl behind the formation."""
    cfg = load_scenario(bundled("column"), ["limits.v_max=8.0", "limits.omega_max=0.5", "supervisor.approach=10"])
    f1 = cfg.agent_config("F1")
    R = Broadcast("R", 0, 0.0, 100.0, 0.0, 0.0, 2.5, 0.0, 0, "lead", lead=True)
    out = agent_step(f1, AgentState(), Observation("F1", 1, 0.0, 0.0, -10.0, 0.6, (R,)))
    assert out.command.mode == "approach"
    assert out.command.omega == -0.5 and out.command.v == 8.0
    # Near the slot, VR tracking: scaled by one factor, on the path the law asked for.
    pose = (68.0, 2.0, -1.2)
    near = agent_step(f1, AgentState(), Observation("F1", 1, 0.0, *pose, (R,)))
    asked = vr_command(f1, pose, predict(R, 0.0), 0.0)
    assert near.command.mode == "vr" and abs(asked[1]) > 0.5  # 0.56 rad/s asked
    assert (near.command.v, near.command.omega) == f1.limits.scale(*asked)


@pytest.mark.parametrize(
    ("controller", "offset"),
    [("vss", (10.0, -9.9)), *((law, o) for law in ("vss", "fl") for o in ((0.0, 15.0), (8.0, 3.0), (-12.0, 20.0)))],
)
def test_the_heading_settles_at_u_over_det_on_a_straight_lead(controller: str, offset: tuple[float, float]) -> None:
    r, l = offset
    cfg = replace(scenario("column").agent_config("F1"), offset=offset, controller=controller, lead_velocity=(2.0, 0.0))
    det = l if controller == "fl" else abs(r) + l
    assert heading_settling_rate(cfg) == pytest.approx(2.0 / det, rel=1e-6)


def test_a_reference_held_back_by_a_follower_slows_on_its_path_and_is_not_steered_off_it() -> None:
    # Steered round followers that press on it, the reference of a tight generated line turned with them in a
    # circle for 600 s (bench/generated.py --turning seed 7046); followers yield to it, so it only slows.
    sc = scenario("column")
    cfg = sc.agent_config("R")
    x, y, th = sc.robot("R").pose
    v_lead, omega_lead = sc.robot("R").velocity
    pressing = Broadcast("F1", 0, 0.0, x + 6.33, y + 0.2, math.pi, 2.5, 0.0, 1, "ll_reference")
    out = agent_step(cfg, AgentState(), Observation("R", 1, 0.01, x, y, th, (pressing,)))
    assert out.command.mode == "lead" and out.state.guarded == "F1"
    assert 0.0 <= out.command.v < 0.5 * v_lead
    assert out.command.omega == omega_lead
