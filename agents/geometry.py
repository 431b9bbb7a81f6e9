"""Virtual-robot geometry (4), the desired formation slot and the tracking error (14)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from formation.protocol.unicycle import wrap_angle


def sat(value: float) -> float:
    """The saturation of (13): value inside [-1, 1], its sign outside."""
    return -1.0 if value < -1.0 else (1.0 if value > 1.0 else value)


def vr_point(x: float, y: float, theta: float, r: float, l: float) -> tuple[float, float]:
    """Position of follower i's virtual robot, (4): r to the left and l ahead of the follower."""
    c, s = math.cos(theta), math.sin(theta)
    return x - r * s + l * c, y + r * c + l * s


def slot_point(x_r: Any, y_r: Any, cos_r: Any, sin_r: Any, r: float, l: float) -> tuple[Any, Any]:
    """The slot formula, for floats or numpy arrays alike: the reference position and heading (as its
    cosine and sine) to the point where follower i's VR sits on the reference with theta_i = theta_r."""
    return x_r + r * sin_r - l * cos_r, y_r - r * cos_r - l * sin_r


def desired_slot(x_r: float, y_r: float, theta_r: float, r: float, l: float) -> tuple[float, float]:
    """Where follower i must be for its VR to sit on the reference with theta_i = theta_r (the VRR)."""
    return slot_point(x_r, y_r, math.cos(theta_r), math.sin(theta_r), r, l)


def rigid_velocity(
    x_r: float, y_r: float, theta_r: float, v_r: float, omega_r: float, x: float, y: float
) -> tuple[float, float]:
    """Velocity of the point (x, y) rigidly attached to a reference moving as a unicycle at (v_r, omega_r)."""
    return v_r * math.cos(theta_r) - omega_r * (y - y_r), v_r * math.sin(theta_r) + omega_r * (x - x_r)


def slot_velocity(
    x_r: float, y_r: float, theta_r: float, v_r: float, omega_r: float, r: float, l: float
) -> tuple[float, float]:
    """Velocity of the desired slot (the VRR), a point rigidly attached to the moving reference."""
    x_s, y_s = desired_slot(x_r, y_r, theta_r, r, l)
    return rigid_velocity(x_r, y_r, theta_r, v_r, omega_r, x_s, y_s)


def slot_speed(v_lead: float, omega_lead: float, r: float, l: float) -> float:
    """How fast the slot at (r, l) moves while the formation keeps the lead velocity: |(v + omega r, -omega l)|."""
    return math.hypot(v_lead + omega_lead * r, omega_lead * l)


def fastest_slot(offsets: Sequence[tuple[float, float]], lead_velocity: tuple[float, float]) -> tuple[int, float]:
    """The index of the slot that moves fastest while the formation keeps the lead velocity, and its speed: on a
    lead turn a slot moves faster than the lead the farther out it lies (the loader and the generator refuse one
    beyond v_max)."""
    speeds = [slot_speed(*lead_velocity, r, l) for r, l in offsets]
    k = max(range(len(speeds)), key=speeds.__getitem__)
    return k, speeds[k]


def slot_angle(v_lead: float, omega_lead: float, r: float, l: float) -> float:
    """phi: from the reference's heading to the direction its slot moves in while the formation keeps the lead
    velocity, so that a follower on its slot drives forwards; 0 for a lead driving straight ahead (the paper's
    case, unchanged to the bit), pi for one reversing straight, and 0 where the slot stands still."""
    if omega_lead == 0.0:
        return 0.0 if v_lead >= 0.0 else math.pi
    along, across = v_lead + omega_lead * r, -omega_lead * l
    if along == 0.0 and across == 0.0:  # the slot sits still, at the centre of the turn
        return 0.0
    return math.atan2(across, along)


def turning_reference(
    x_r: float, y_r: float, theta_r: float, v_r: float, omega_r: float, r: float, l: float, phi: float
) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """The pose and point velocity a VR law must track for follower i to sit on its slot with the heading
    theta_r + phi (`slot_angle` of the lead's turn), the reference moving at (v_r, omega_r).

    On a turn a robot on its slot heads theta_r + phi, not theta_r, so its VR lies off the reference: tracking the
    reference itself would settle metres off the slot. The returned pose is where that VR lies, with that heading;
    it is rigidly attached to the reference, so it moves with whatever the reference does. With phi = 0 it is the
    reference itself, unchanged to the bit (the paper's VR tracking).
    """
    c_r, s_r = math.cos(theta_r), math.sin(theta_r)
    if phi == 0.0:
        return (x_r, y_r, theta_r), (v_r * c_r, v_r * s_r)
    heading = theta_r + phi
    x_s, y_s = slot_point(x_r, y_r, c_r, s_r, r, l)
    x_q, y_q = vr_point(x_s, y_s, heading, r, l)
    return (x_q, y_q, heading), rigid_velocity(x_r, y_r, theta_r, v_r, omega_r, x_q, y_q)


def tracking_error(
    pose_i: tuple[float, float, float], pose_r: tuple[float, float, float], r: float, l: float
) -> tuple[float, float, float]:
    """The error (14): VR pose minus reference pose, with the heading error wrapped to [-pi, pi)."""
    x_v, y_v = vr_point(pose_i[0], pose_i[1], pose_i[2], r, l)
    return x_v - pose_r[0], y_v - pose_r[1], wrap_angle(pose_i[2] - pose_r[2])
