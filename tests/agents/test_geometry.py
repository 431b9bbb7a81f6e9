"""The slot on a lead turn: the heading on it, and the VR pose whose tracking keeps a follower on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation.agents.geometry import (
    desired_slot,
    rigid_velocity,
    slot_angle,
    slot_speed,
    slot_velocity,
    tracking_error,
    turning_reference,
)
from formation.protocol.unicycle import arc_step, wrap_angle

OFFSETS = [(0.0, 30.0), (10.0, 15.0), (-10.0, 0.0), (25.0, -12.0), (-4.0, 2.0)]
TURNS = [(2.5, 0.02), (2.5, -0.05), (1.0, 0.3), (3.0, -0.01), (0.5, -0.05), (-1.5, 0.04)]


def slot_at(pose_r: tuple[float, float, float], u_r: tuple[float, float], t: float, r: float, l: float) -> np.ndarray:
    return np.array(desired_slot(*arc_step(*pose_r, *u_r, t), r, l))


@pytest.mark.parametrize(("r", "l"), OFFSETS)
@pytest.mark.parametrize(("v_r", "w_r"), TURNS)
def test_the_slot_moves_along_its_heading(r: float, l: float, v_r: float, w_r: float) -> None:
    """Central differences of the slot on the reference's arc: its velocity is slot_velocity, its speed slot_speed,
    and it moves forwards along theta_r + phi, also where it moves opposite to the reference or the lead reverses."""
    pose_r, h = (12.0, -7.0, 0.8), 1e-6
    rate = (slot_at(pose_r, (v_r, w_r), h, r, l) - slot_at(pose_r, (v_r, w_r), -h, r, l)) / (2 * h)
    assert rate == pytest.approx(slot_velocity(*pose_r, v_r, w_r, r, l), abs=1e-6)
    assert float(np.hypot(*rate)) == pytest.approx(slot_speed(v_r, w_r, r, l), abs=1e-6)
    heading = pose_r[2] + slot_angle(v_r, w_r, r, l)
    along = rate @ [math.cos(heading), math.sin(heading)]
    assert abs(along) == pytest.approx(float(np.hypot(*rate)), rel=1e-7)
    assert along > 0


def test_straight_ahead_the_angle_is_zero_and_the_pose_to_track_is_the_reference_to_the_bit() -> None:
    pose_r, r, l = (3.0, 4.0, 0.3), 10.0, 15.0
    assert slot_angle(2.5, 0.0, r, l) == 0.0 and slot_angle(-2.5, 0.0, r, l) == math.pi
    assert turning_reference(*pose_r, 2.5, 0.1, r, l, 0.0) == (pose_r, (2.5 * math.cos(0.3), 2.5 * math.sin(0.3)))


@pytest.mark.parametrize(("r", "l"), OFFSETS)
@pytest.mark.parametrize(("v_r", "w_r"), TURNS)
def test_a_robot_on_its_slot_with_the_slots_heading_has_no_tracking_error(
    r: float, l: float, v_r: float, w_r: float
) -> None:
    """The returned pose is where the VR of a robot on its slot lies: the tracking error (14) is zero there, and the
    pose moves rigidly with the reference (its velocity by central differences), heading turning at omega_r, also
    when the reference moves otherwise than the lead's turn that phi was taken from (here slowed and turning back)."""
    pose_r, h, phi = (12.0, -7.0, 0.8), 1e-6, slot_angle(v_r, w_r, r, l)
    on_slot = (*desired_slot(*pose_r, r, l), pose_r[2] + phi)
    for u in ((v_r, w_r), (0.3 * v_r, -0.5)):
        pose_q, velocity = turning_reference(*pose_r, *u, r, l, phi)
        assert tracking_error(on_slot, pose_q, r, l) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
        fwd = turning_reference(*arc_step(*pose_r, *u, h), *u, r, l, phi)[0]
        back = turning_reference(*arc_step(*pose_r, *u, -h), *u, r, l, phi)[0]
        assert (np.array(fwd[:2]) - back[:2]) / (2 * h) == pytest.approx(velocity, abs=1e-6)
        assert wrap_angle(fwd[2] - back[2]) / (2 * h) == pytest.approx(u[1], abs=1e-6)
        assert velocity == pytest.approx(rigid_velocity(*pose_r, *u, *pose_q[:2]), abs=1e-12)


def test_a_slot_moving_sideways_is_a_quarter_turn_off() -> None:
    """r = -v_r / omega_r puts the slot where its motion along the reference cancels: it moves straight sideways."""
    assert slot_angle(2.0, 0.1, -20.0, 15.0) == pytest.approx(-math.pi / 2)
    assert slot_angle(2.0, 0.1, -20.0, 0.0) == 0.0  # and one at the turn's centre sits still
