"""The supervisor picks each mode of 4.2 in a situation built for it, with hysteresis on the way back."""

from __future__ import annotations

import math

import pytest

from formation.agents.geometry import desired_slot
from formation.agents.supervisor import Peer, SupervisorParams, SupervisorState, decide, rank, tracking_mode

FRESH = SupervisorState()
# The paper's rules: D = 3, d = 1, delta = 0.3 (unsafe at 8, clearance 11.3), no lookahead, no dwell.
P = SupervisorParams(lookahead=0.0, min_dwell=0.0)
R = Peer("R", 100.0, 0.0, 0.0, 2.5, 0.0, 0)


def run(pose, offset, peers=(), state=FRESH, e_theta=0.0, priority=2, cmd=(2.5, 0.0), params=P, t=0.0):  # type: ignore[no-untyped-def]
    return decide(params, state, pose, priority, offset, R, list(peers), e_theta, cmd, t)


def test_thresholds_follow_the_paper() -> None:
    assert P.body.unsafe_distance == 2 * (3.0 + 1.0)
    assert P.body.clearance == pytest.approx(2 * (3.0 + 1.0) + 3.0 + 0.3)


def test_vr_when_nothing_is_near() -> None:
    state, decision = run((60.0, -20.0, 0.0), (0.0, 15.0))
    assert decision.mode == "vr" and decision.leaders is None and state.mode == "vr"


def test_orientation_when_heading_error_reaches_90_degrees_with_hysteresis() -> None:
    state, decision = run((60.0, -20.0, 2.0), (0.0, 15.0), e_theta=math.radians(120))
    assert decision.mode == "orientation"
    _, decision = run((60.0, -20.0, 2.0), (0.0, 15.0), state=state, e_theta=math.radians(75))
    assert decision.mode == "orientation", "stays until below the exit threshold"
    _, decision = run((60.0, -20.0, 2.0), (0.0, 15.0), state=state, e_theta=math.radians(55))
    assert decision.mode == "vr"
    _, decision = run((60.0, -20.0, 2.0), (0.0, 15.0), e_theta=math.radians(75))
    assert decision.mode == "vr", "75 degrees does not enter orientation tracking"


def test_ll_reference_35_when_unsafe_with_the_reference() -> None:
    r, l = 0.0, 15.0
    _, decision = run((94.0, -3.0, 0.0), (r, l))
    assert decision.mode == "ll_reference"
    assert decision.leader_ids == ("R", "VRR")
    assert decision.desired == pytest.approx((11.3, abs(math.hypot(r, l) - 11.0) + 0.3))
    assert decision.leaders is not None
    assert (decision.leaders[1].x, decision.leaders[1].y) == pytest.approx(desired_slot(100.0, 0.0, 0.0, r, l))
    assert (decision.leaders[1].vx, decision.leaders[1].vy) == pytest.approx((2.5, 0.0))


def test_ll_follower_36_when_unsafe_with_a_higher_priority_follower() -> None:
    f1 = Peer("F1", 70.0, -10.0, 0.0, 2.5, 0.0, 1)
    _, decision = run((64.0, -14.0, 0.0), (0.0, 15.0), [f1])
    assert decision.mode == "ll_follower"
    assert decision.leader_ids == ("F1", "VRR")
    rho_vrr = math.hypot(85.0 - 70.0, 0.0 + 10.0)
    assert decision.desired == pytest.approx((11.3, abs(rho_vrr - 11.0) + 0.3))


def test_ll_rear_37_when_the_slot_is_beyond_the_line_and_the_leaders_are_close() -> None:
    # F1 just below-left of R; F2 below F1 with its slot above R: opposite half plane, |R F1| <= 4(D + d).
    f1 = Peer("F1", 92.0, -8.0, 0.0, 2.5, 0.0, 1)
    pose = (95.0, -14.0, 0.0)
    state, decision = run(pose, (-10.0, 0.0), [f1])
    assert decision.mode == "ll_rear"
    assert decision.desired == pytest.approx((11.3, 0.3))
    assert decision.leaders is not None
    px = decision.leaders[1]
    # P_x is 2(D+d)+D from F1, perpendicular to F1->F2, on the side away from R.
    assert math.hypot(px.x - f1.x, px.y - f1.y) == pytest.approx(11.0)
    assert (px.x - f1.x) * (pose[0] - f1.x) + (px.y - f1.y) * (pose[1] - f1.y) == pytest.approx(0.0, abs=1e-9)
    assert (px.x - f1.x) * (R.x - f1.x) + (px.y - f1.y) * (R.y - f1.y) < 0.0
    # The rear route is kept while the robot is still on the wrong side, even once it is safe.
    _, decision = run((105.0, -10.0, 0.0), (-10.0, 0.0), [f1], state=state)
    assert decision.mode == "ll_rear"
    # ... and left once it is on its slot's side of the line F1-R and safe.
    _, decision = run((80.0, 5.0, 0.0), (-10.0, 0.0), [f1], state=state)
    assert decision.mode == "vr"


def test_a_rear_route_is_left_once_its_robot_ranks_below() -> None:
    # Taken round F1 (rank 1) by F2 (rank 2); then F2 gets stuck and ranks above F1, which now yields to it.
    f1 = Peer("F1", 92.0, -8.0, 0.0, 2.5, 0.0, 1)
    state, decision = run((95.0, -14.0, 0.0), (-10.0, 0.0), [f1])
    assert decision.mode == "ll_rear" and state.rear_id == "F1"
    still_wrong_side = (105.0, -10.0, 0.0)
    _, decision = run(still_wrong_side, (-10.0, 0.0), [f1], state=state)
    assert decision.mode == "ll_rear"
    stuck = rank(2, stuck=True)
    f1_below = Peer("F1", 92.0, -8.0, 0.0, 2.5, 0.0, rank(1))
    assert stuck < f1_below.rank
    _, decision = run(still_wrong_side, (-10.0, 0.0), [f1_below], state=state, priority=stuck)
    assert decision.mode == "vr", "a route round a robot that yields to this one was kept (stuck followers ran away)"


def test_no_rear_route_when_the_leaders_are_far_apart() -> None:
    f1 = Peer("F1", 70.0, -8.0, 0.0, 2.5, 0.0, 1)  # 30 m from R > 4(D + d)
    _, decision = run((73.0, -14.0, 0.0), (-10.0, 0.0), [f1])
    assert decision.mode == "ll_follower"


def test_ll_safe_38_when_unsafe_with_two_robots() -> None:
    f1 = Peer("F1", 95.0, -12.0, 0.0, 2.5, 0.0, 1)
    _, decision = run((96.0, -6.0, 0.0), (0.0, 15.0), [f1])
    assert decision.mode == "ll_safe"
    assert set(decision.leader_ids) == {"R", "F1"}
    assert decision.desired == pytest.approx((11.3, 11.3))


def test_a_higher_priority_robot_does_not_yield() -> None:
    f2 = Peer("F2", 66.0, -12.0, 0.0, 2.5, 0.0, 2)
    _, decision = run((70.0, -10.0, 0.0), (0.0, 30.0), [f2], priority=1)
    assert decision.mode == "vr"


def test_release_needs_distance_or_an_opening_vr_command() -> None:
    f1 = Peer("F1", 70.0, -10.0, 0.0, 0.0, 0.0, 1)
    state, decision = run((64.0, -14.0, 0.0), (0.0, 15.0), [f1])
    assert decision.mode == "ll_follower"
    just_out = (70.0 - 8.2, -10.0, 0.0)  # 8.2 m: inside the release margin
    _, closing = run(just_out, (0.0, 15.0), [f1], state=state, cmd=(2.0, 0.0))
    assert closing.mode == "ll_follower", "VR tracking would drive straight back in"
    _, opening = run(just_out, (0.0, 15.0), [f1], state=state, cmd=(-2.0, 0.0))
    assert opening.mode == "vr"
    _, far = run((70.0 - 9.0, -10.0, 0.0), (0.0, 15.0), [f1], state=state, cmd=(2.0, 0.0))
    assert far.mode == "vr"


BEYOND = SupervisorParams()  # the defaults: 1 s lookahead, 1 s minimum dwell


def test_lookahead_enters_before_the_unsafe_distance() -> None:
    f1 = Peer("F1", 70.0, -10.0, 0.0, 0.0, 0.0, 1)
    pose = (58.0, -10.0, 0.0)  # 12 m behind F1, driving at it at 5 m/s: 7 m within 1 s
    _, paper = run(pose, (0.0, 15.0), [f1], cmd=(5.0, 0.0))
    assert paper.mode == "vr"
    _, early = run(pose, (0.0, 15.0), [f1], cmd=(5.0, 0.0), params=BEYOND)
    assert early.mode == "ll_follower"
    _, away = run(pose, (0.0, 15.0), [f1], cmd=(-5.0, 0.0), params=BEYOND)
    assert away.mode == "vr"


def test_lookahead_predicts_with_the_command_of_the_tracking_mode() -> None:
    f1 = Peer("F1", 70.0, -10.0, math.pi, 6.0, 0.0, 1)  # F1 drives at us at 6 m/s
    pose = (58.0, -10.0, 0.0)
    # Tracking that flees at 7 m/s keeps clear; tracking that turns on the spot would be caught within 1 s.
    _, fleeing = run(pose, (0.0, 15.0), [f1], cmd=(-7.0, 0.0), params=BEYOND)
    assert fleeing.mode == "vr"
    _, decision = run(pose, (0.0, 15.0), [f1], cmd=(0.0, 0.3), params=BEYOND)
    assert decision.mode == "ll_follower"


def test_minimum_dwell_keeps_an_avoidance_mode() -> None:
    f1 = Peer("F1", 70.0, -10.0, 0.0, 0.0, 0.0, 1)
    state, decision = run((64.0, -14.0, 0.0), (0.0, 15.0), [f1], params=BEYOND, t=10.0)
    assert decision.mode == "ll_follower" and state.since == 10.0
    clear = (55.0, -10.0, 0.0)  # 15 m away, VR opening
    _, early = run(clear, (0.0, 15.0), [f1], state=state, cmd=(-2.0, 0.0), params=BEYOND, t=10.5)
    assert early.mode == "ll_follower"
    _, late = run(clear, (0.0, 15.0), [f1], state=state, cmd=(-2.0, 0.0), params=BEYOND, t=11.1)
    assert late.mode == "vr"


def test_ll_safe_needs_two_robots_really_within_the_unsafe_distance() -> None:
    f1 = Peer("F1", 95.0, -14.0, 0.0, 0.0, 0.0, 1)
    pose = (96.0, -5.0, -math.pi / 2)  # 6.4 m from R; 9.1 m from F1, closing at 5 m/s
    state, decision = run(pose, (0.0, 15.0), [f1], cmd=(5.0, 0.0), params=BEYOND)
    assert state.conflicts == ("R", "F1")
    assert decision.mode == "ll_reference"


def test_lookahead_at_the_reference_stops_at_the_slot() -> None:
    # The slot 8.7 m behind R (just safe): 14 m behind R at 9 m/s, the straight-line guess would run 6.5 m in
    # within 1 s, past the slot, but tracking the slot never brings the robot nearer R than the slot is.
    offset = (0.0, 8.7)
    state, decision = run((86.0, 0.0, 0.0), offset, cmd=(9.0, 0.0), params=BEYOND, priority=1)
    assert decision.mode == "vr" and state.conflicts == ()
    # Held in ll_reference at the same place, it is released the same way (after the dwell).
    held = SupervisorState("ll_reference", ("R",), "", 0.0)
    _, released = run((86.0, 0.0, 0.0), offset, state=held, cmd=(9.0, 0.0), params=BEYOND, priority=1, t=5.0)
    assert released.mode == "vr"
    # A way to the slot that passes the reference keeps the guess: from 12 m ahead, driving back through R.
    _, through = run((112.0, 0.0, math.pi), offset, cmd=(9.0, 0.0), params=BEYOND, priority=1)
    assert through.mode == "ll_reference"
    # Nor does another robot's nearness count from the way to the slot: only the reference carries the slot.
    f1 = Peer("F1", 89.0, 9.0, 0.0, 0.0, 0.0, 1)  # 9 m from the way, 9.5 m away, closing at 2.8 m/s
    _, follower = run((86.0, 0.0, 0.0), offset, [f1], cmd=(9.0, 0.0), params=BEYOND)
    assert follower.mode == "ll_follower"
    # Nor does the slot excuse a robot already within 2(D + d).
    _, inside = run((93.0, 0.0, 0.0), offset, cmd=(0.0, 0.0), params=BEYOND, priority=1)
    assert inside.mode == "ll_reference"


APPROACHING = SupervisorParams(approach=10.0)


@pytest.mark.parametrize(
    ("previous", "distance", "e_deg", "expected"),
    [
        ("vr", 12.0, 0.0, "approach"),  # beyond `approach`: from any mode
        ("approach", 7.0, 0.0, "approach"),  # hysteresis: kept until within half of it ...
        ("approach", 3.0, 30.0, "approach"),  # ... and aligned within 20 degrees
        ("approach", 3.0, 10.0, "vr"),
        ("vr", 7.0, 70.0, "vr"),  # VR tracking goes back to approach only beyond `approach`
        ("orientation", 7.0, 100.0, "orientation"),
        ("ll_reference", 7.0, 70.0, "approach"),  # released from an l-l mode, far or misaligned: approach
        ("ll_follower", 3.0, 30.0, "approach"),
        ("ll_safe", 3.0, 10.0, "vr"),  # near and aligned: VR tracking, as before
        ("hold", 7.0, 0.0, "approach"),
    ],
)
def test_tracking_mode_approaches_after_a_conflict_until_near_and_aligned(
    previous: str, distance: float, e_deg: float, expected: str
) -> None:
    assert tracking_mode(APPROACHING, previous, math.radians(e_deg), distance) == expected


@pytest.mark.parametrize(
    ("previous", "e_deg", "expected"), [("ll_reference", 70.0, "vr"), ("hold", 100.0, "orientation")]
)
def test_without_an_approach_distance_no_mode_approaches(previous: str, e_deg: float, expected: str) -> None:
    assert tracking_mode(P, previous, math.radians(e_deg), 7.0) == expected
