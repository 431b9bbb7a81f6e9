"""The safety layer keeps every pair at least 2D + margin apart, on received data only, and slides past."""

from __future__ import annotations

import math

import pytest

from formation.agents.safety import SafetyParams, guard
from formation.agents.supervisor import Peer, rank
from formation.protocol.body import Body, Limits
from formation.protocol.unicycle import arc_step

BODY = Body()
LIMITS = Limits(v_max=5.0, omega_max=1.0)
SAFE = SafetyParams()
DT = 0.05
STOP = BODY.contact_distance + SAFE.margin


def peer(rid: str, pose: tuple[float, float, float], v: float, omega: float = 0.0, priority: int = 1) -> Peer:
    return Peer(rid, *pose, v, omega, rank(priority), DT)


@pytest.mark.parametrize("aim", [0.0, 0.3, -0.6])
def test_two_robots_driving_into_each_other_keep_the_stop_distance(aim: float) -> None:
    """Each applies the rule to itself, knowing the other only by last tick's broadcast (one tick old)."""
    a, b = (0.0, 0.0, aim), (20.0, 1.0, math.pi - aim)
    sent_a, sent_b = (a, 0.0), (b, 0.0)  # what each broadcast last tick: pose and speed
    closest = math.inf
    for _ in range(400):
        heard_b = peer("B", arc_step(*sent_b[0], sent_b[1], 0.0, DT), sent_b[1], priority=2)
        heard_a = peer("A", arc_step(*sent_a[0], sent_a[1], 0.0, DT), sent_a[1], priority=1)
        va = guard(SAFE, BODY, LIMITS, DT, a, 5.0, 0.0, [heard_b])
        vb = guard(SAFE, BODY, LIMITS, DT, b, 5.0, 0.0, [heard_a])
        sent_a, sent_b = (a, va.v), (b, vb.v)
        a, b = arc_step(*a, va.v, va.omega, DT), arc_step(*b, vb.v, vb.omega, DT)
        closest = min(closest, math.dist(a[:2], b[:2]))
    assert STOP - 1e-6 <= closest < STOP + 0.5


def test_standing_still_always_meets_the_rule_and_far_neighbours_change_nothing() -> None:
    here = (0.0, 0.0, 0.0)
    boxed = [peer("N", (STOP, 0.0, math.pi), 5.0), peer("S", (-STOP, 0.0, 0.0), 5.0)]
    held = guard(SAFE, BODY, LIMITS, DT, here, 5.0, 0.0, boxed)
    assert held.v == 0.0 and held.binding in ("N", "S")
    assert guard(SAFE, BODY, LIMITS, DT, here, 5.0, 0.2, [peer("F", (60.0, 0.0, 0.0), 5.0)]).binding == ""
    off = SafetyParams(enabled=False)
    assert guard(off, BODY, LIMITS, DT, here, 5.0, 0.2, boxed).v == 5.0


def test_a_held_back_robot_turns_to_the_tangent_of_what_holds_it() -> None:
    # A failed robot stands right ahead; driving at it, the robot is stopped and steered along its edge.
    obstacle = Peer("X", STOP + 0.1, 0.3, 0.0, 0.0, 0.0, rank(1, failed=True), DT)
    pose = (0.0, 0.0, 0.0)
    held = guard(SAFE, BODY, LIMITS, DT, pose, 5.0, 0.0, [obstacle])
    assert held.binding == "X" and held.v < 2.5
    assert held.omega < 0.0  # the obstacle is slightly to the left: turn right, round its near side
