"""The paper's control laws and their baselines, as pure functions of poses, velocities and gains.

Every law returns a command (v, omega). Derivations are in docs/derivations.md; the tests in
tests/agents/test_laws.py check each one against the reaching law it was designed for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from formation.agents.geometry import sat, tracking_error
from formation.protocol.errors import ControlError
from formation.protocol.frozen import fast_frozen_inits
from formation.protocol.unicycle import wrap_angle

Pose = tuple[float, float, float]
Vec2 = tuple[float, float]


@dataclass(frozen=True, slots=True)
class VssGains:
    """Reaching law (13) for VR tracking: dS/dt = -K S - Q sat(S / epsilon)."""

    K: Vec2 = (0.5, 0.5)
    Q: Vec2 = (0.01, 0.01)
    epsilon: float = 0.01


@dataclass(frozen=True, slots=True)
class OrientationGains:
    """Orientation tracking (25)-(27); epsilon is the paper's unnamed epsilon_2."""

    lam: float = 0.01
    eta1: float = 0.005
    eta2: float = 0.05
    epsilon: float = 0.01


@dataclass(frozen=True, slots=True)
class LLGains:
    """Sliding-mode l-l control (33) and the guard of its singularity sin(gamma2 - gamma1) = 0."""

    H: Vec2 = (0.1, 0.1)
    Lambda: Vec2 = (0.6, 0.6)
    epsilon: float = 0.01
    singular_sin: float = 0.1
    singular_damping: float = 0.5


@dataclass(frozen=True, slots=True)
class FlGains:
    """Proportional gains of the feedback-linearization baselines ([12] VR tracking, [6] l-l).

    The paper gives none. k defaults to 1.5 = K + Q/epsilon, the slope of the VSS reaching law inside its
    boundary layer (the same small-signal pole); outside it, where the VSS law spends Section 5.2's window,
    its slope is K = 0.5 (docs/derivations.md).
    """

    k: Vec2 = (1.5, 1.5)
    k_theta: float = 0.5
    k_ll: Vec2 = (0.6, 0.6)


@dataclass(frozen=True, slots=True)
class ParkGains:
    """Parking at a slot that stands still (`park`): the distance's rate gamma, the bearing's k, the weight h of the
    slot's heading in the Lyapunov function, and heading_within, the distance (m) within which that heading counts.
    Near the goal the bearings obey a' = -k a - gamma h t, t' = gamma a: k = 2, gamma^2 h = 1 puts both poles at -1,
    faster than the distance's -gamma, so the heading settles first."""

    gamma: float = 0.5
    k: float = 2.0
    h: float = 4.0
    heading_within: float = 0.5

    def scaled(self, factor: float) -> ParkGains:
        """The same with its distance times `factor` (`Body.scale`: the law for robots of another size)."""
        return ParkGains(self.gamma, self.k, self.h, self.heading_within * factor)

    def heading_weight(self, distance: float) -> float:
        """h within heading_within of the goal, 0 beyond: far out the robot drives to the point on a straight path."""
        return self.h if distance <= self.heading_within else 0.0


# ---------------------------------------------------------------------------------------------
# VR tracking


def sliding_surface(pose_i: Pose, pose_r: Pose, r: float, l: float) -> Vec2:
    """S = C e of (16)-(17), with the errata's S_2 = e_y + e_theta |r| cos(theta_i)."""
    e_x, e_y, e_th = tracking_error(pose_i, pose_r, r, l)
    ar = abs(r)
    return e_x - e_th * ar * math.sin(pose_i[2]), e_y + e_th * ar * math.cos(pose_i[2])


def _point_velocity(pose_r: Pose, v_r: float, velocity_r: Vec2 | None) -> Vec2:
    """The reference point's velocity: given (a virtual reference), or v_r along its heading (a unicycle)."""
    if velocity_r is not None:
        return velocity_r
    return v_r * math.cos(pose_r[2]), v_r * math.sin(pose_r[2])


def vss_vr(
    pose_i: Pose, pose_r: Pose, u_r: Vec2, r: float, l: float, gains: VssGains, velocity_r: Vec2 | None = None
) -> Vec2:
    """Sliding-mode VR tracking: u solves dS/dt = -K S - Q sat(S / epsilon) exactly.

    The reference moves as a unicycle with u_r = (v_r, omega_r), or, given velocity_r, its point moves at
    velocity_r while its heading turns at omega_r (a virtual reference, `geometry.turning_reference`).

    dS/dt = C B_i u + (dC/dt) e - C B_r u_r, and dC/dt e = G u is linear in omega_i, so the
    equivalent control of (19) is implicit; moving G into the input matrix, M = C B_i + G, gives
    det M = |r| + l (the same as det C B_i), so the law is defined for a line formation (l = 0).
    """
    th = pose_i[2]
    v_r, w_r = u_r
    c, s = math.cos(th), math.sin(th)
    ar = abs(r)
    e_x, e_y, e_th = tracking_error(pose_i, pose_r, r, l)
    s1 = e_x - e_th * ar * s
    s2 = e_y + e_th * ar * c
    det = ar + l
    if abs(det) < 1e-9:
        raise ControlError(f"VSS VR tracking needs |r| + l != 0, got r = {r}, l = {l}")
    # M = C B_i + G, with G = omega_i * dC/dtheta_i * e.
    m11 = c
    m12 = -r * c - l * s - ar * s - ar * e_th * c
    m21 = s
    m22 = -r * s + l * c + ar * c - ar * e_th * s
    # C B_r u_r: the reference's motion seen through the sliding function.
    vx_r, vy_r = _point_velocity(pose_r, v_r, velocity_r)
    ff1 = vx_r - ar * s * w_r
    ff2 = vy_r + ar * c * w_r
    rhs1 = ff1 - gains.K[0] * s1 - gains.Q[0] * sat(s1 / gains.epsilon)
    rhs2 = ff2 - gains.K[1] * s2 - gains.Q[1] * sat(s2 / gains.epsilon)
    return (m22 * rhs1 - m12 * rhs2) / det, (-m21 * rhs1 + m11 * rhs2) / det


def vss_point(pose_i: Pose, D: float, target: Vec2, target_velocity: Vec2, gains: VssGains) -> Vec2:
    """The VSS VR law with the VR at the castor (r = 0, l = D), tracking a point instead of a robot.

    S is the castor's position error, dS/dt = B u - (target velocity) with B = [[c, -D s], [s, D c]],
    det B = D: defined for every heading. With r = 0 the sliding function does not weight the heading, so
    the heading settles at v/D instead of v_r/(|r| + l): this is how a robot far from its slot approaches it.
    """
    x, y, th = pose_i
    c, s = math.cos(th), math.sin(th)
    s1 = x + D * c - target[0]
    s2 = y + D * s - target[1]
    rhs1 = target_velocity[0] - gains.K[0] * s1 - gains.Q[0] * sat(s1 / gains.epsilon)
    rhs2 = target_velocity[1] - gains.K[1] * s2 - gains.Q[1] * sat(s2 / gains.epsilon)
    # B^-1 = (1/D) [[D c, D s], [-s, c]]
    return c * rhs1 + s * rhs2, (-s * rhs1 + c * rhs2) / D


def fl_point(pose_i: Pose, D: float, target: Vec2, target_velocity: Vec2, gains: FlGains) -> Vec2:
    """The FL counterpart of `vss_point`: d(castor - target)/dt = -k (castor - target)."""
    x, y, th = pose_i
    c, s = math.cos(th), math.sin(th)
    w1 = target_velocity[0] - gains.k[0] * (x + D * c - target[0])
    w2 = target_velocity[1] - gains.k[1] * (y + D * s - target[1])
    return c * w1 + s * w2, (-s * w1 + c * w2) / D


def fl_vr(
    pose_i: Pose, pose_r: Pose, u_r: Vec2, r: float, l: float, gains: FlGains, velocity_r: Vec2 | None = None
) -> Vec2:
    """VR tracking by input-output feedback linearization ([12]): d(p_v - p_r)/dt = -k (p_v - p_r).

    velocity_r, if given, is the reference point's velocity (else v_r along its heading), as in `vss_vr`.

    The position part B_v of (5) has det B_v = l, so the law does not exist for a line (l = 0).
    """
    if l == 0.0:
        raise ControlError("feedback-linearization VR tracking needs l != 0 (det B_v = l); use 'vss'")
    th = pose_i[2]
    v_r = u_r[0]
    c, s = math.cos(th), math.sin(th)
    e_x, e_y, _ = tracking_error(pose_i, pose_r, r, l)
    vx_r, vy_r = _point_velocity(pose_r, v_r, velocity_r)
    w1 = vx_r - gains.k[0] * e_x
    w2 = vy_r - gains.k[1] * e_y
    # B_v^-1 = (1/l) [[-r s + l c, r c + l s], [-s, c]]
    return ((-r * s + l * c) * w1 + (r * c + l * s) * w2) / l, (-s * w1 + c * w2) / l


PARK_NEAR = 1e-3
"""Metres from the goal within which `park` stops using bearings (at 1e-13 m they are noise, and turned the robot)."""


def park(pose_i: Pose, goal: Pose, gains: ParkGains) -> Vec2:
    """Drive to a pose that stands still, heading included, by the Lyapunov law of Aicardi et al. (1995).

    With e the distance to the goal, alpha the goal's bearing from the robot's heading and theta its bearing from the
    goal's heading, e' = -v cos(alpha), alpha' = v sin(alpha) / e - omega, theta' = v sin(alpha) / e; the commands
    v = gamma e cos(alpha), omega = k alpha + gamma cos(alpha) sin(alpha) (alpha + h theta) / alpha make
    V = (e^2 + alpha^2 + h theta^2) / 2 decrease as -gamma e^2 cos(alpha)^2 - k alpha^2. VR tracking cannot do
    this: its heading error decays at v_r / (|r| + l), not at all when the reference stands still. Beyond
    `heading_within` h is 0 (the slot's heading swung the path into neighbours); e' = -gamma e cos(alpha)^2 <= 0 under
    either weight, so a robot crosses into the full law once (docs/derivations.md, "Parking").
    """
    dx, dy = goal[0] - pose_i[0], goal[1] - pose_i[1]
    e = math.hypot(dx, dy)
    if e < PARK_NEAR:
        # On the goal the bearings are rounding noise: hold the distance along the heading, turn to the goal's.
        c_i, s_i = math.cos(pose_i[2]), math.sin(pose_i[2])
        return gains.gamma * (dx * c_i + dy * s_i), gains.k * wrap_angle(goal[2] - pose_i[2])
    bearing = math.atan2(dy, dx)
    alpha = wrap_angle(bearing - pose_i[2])
    theta = wrap_angle(bearing - goal[2])
    c = math.cos(alpha)
    sinc = math.sin(alpha) / alpha if alpha != 0.0 else 1.0
    h = gains.heading_weight(e)
    return gains.gamma * e * c, gains.k * alpha + gains.gamma * c * sinc * (alpha + h * theta)


# ---------------------------------------------------------------------------------------------
# Orientation tracking


def vss_orientation(theta_i: float, theta_r: float, omega_r: float, integral: float, gains: OrientationGains) -> float:
    """(27): with S = e_theta + lam * integral(e_theta), dS/dt = -eta1 sat(S / eps) - eta2 S."""
    e_th = wrap_angle(theta_i - theta_r)
    surface = e_th + gains.lam * integral
    return omega_r - gains.lam * e_th - gains.eta1 * sat(surface / gains.epsilon) - gains.eta2 * surface


def fl_orientation(theta_i: float, theta_r: float, omega_r: float, gains: FlGains) -> float:
    """Baseline orientation tracking: d(e_theta)/dt = -k_theta e_theta."""
    return omega_r - gains.k_theta * wrap_angle(theta_i - theta_r)


# ---------------------------------------------------------------------------------------------
# l-l control


@dataclass(frozen=True, slots=True)
class LeaderPoint:
    """A point that an l-l follower keeps a distance from: a robot or a virtual robot."""

    name: str
    x: float
    y: float
    vx: float
    vy: float


@dataclass(frozen=True, slots=True)
class LLGeometry:
    """(28)/(30): xi = (l13, l23) measured from the follower's front castor, and dxi/dt = B u - b."""

    l13: float
    l23: float
    b11: float
    b12: float
    b21: float
    b22: float
    drift1: float
    drift2: float
    D: float

    @property
    def det(self) -> float:
        """det B = D sin(gamma2 - gamma1), zero when the castor is on the line through both leaders."""
        return self.b11 * self.b22 - self.b12 * self.b21

    @property
    def sin_gamma21(self) -> float:
        return self.det / self.D


def ll_geometry(pose: Pose, leader1: LeaderPoint, leader2: LeaderPoint, D: float) -> LLGeometry:
    """Distances from each leader to the castor (D ahead of the control point) and their rates.

    With u_k the unit vector from leader k to the castor and h the heading,
    dl_k3/dt = v cos(gamma_k) + D omega sin(gamma_k) - v_k . u_k, where cos(gamma_k) = h . u_k and
    sin(gamma_k) = h x u_k. For a robot leader v_k . u_k = v_k cos(psi_k3) as in (30); the dot-product
    form also covers virtual leaders that do not move like unicycles.
    """
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    cx, cy = x + D * c, y + D * s
    rows = []
    for leader in (leader1, leader2):
        dx, dy = cx - leader.x, cy - leader.y
        dist = math.hypot(dx, dy)
        # The bearing is undefined when the castor sits on the leader: any unit vector is a valid limit.
        ux, uy = (dx / dist, dy / dist) if dist > 1e-9 else (c, s)
        rows.append((dist, c * ux + s * uy, D * (c * uy - s * ux), leader.vx * ux + leader.vy * uy))
    (l13, b11, b12, f1), (l23, b21, b22, f2) = rows
    return LLGeometry(l13, l23, b11, b12, b21, b22, f1, f2, D)


def _solve_ll(geom: LLGeometry, rate1: float, rate2: float, gains: LLGains) -> Vec2:
    """u with B u = b + rate, guarded near det B = 0 by variable damped least squares.

    Away from the singularity (|sin(gamma2 - gamma1)| >= singular_sin) this is the exact inverse (34).
    Inside, u = B^T (B B^T + mu^2 I)^-1 (b + rate) with mu^2 = damping^2 (1 - (sin / singular_sin)^2):
    continuous at the threshold, finite at the singularity, and |u| <= |b + rate| / (2 mu) there.
    """
    w1 = geom.drift1 + rate1
    w2 = geom.drift2 + rate2
    det = geom.det
    sin21 = geom.sin_gamma21
    if abs(sin21) >= gains.singular_sin:
        return (geom.b22 * w1 - geom.b12 * w2) / det, (-geom.b21 * w1 + geom.b11 * w2) / det
    mu2 = gains.singular_damping**2 * (1.0 - (sin21 / gains.singular_sin) ** 2)
    # B B^T + mu^2 I, a symmetric 2x2.
    a11 = geom.b11 * geom.b11 + geom.b12 * geom.b12 + mu2
    a12 = geom.b11 * geom.b21 + geom.b12 * geom.b22
    a22 = geom.b21 * geom.b21 + geom.b22 * geom.b22 + mu2
    adet = a11 * a22 - a12 * a12
    z1 = (a22 * w1 - a12 * w2) / adet
    z2 = (-a12 * w1 + a11 * w2) / adet
    return geom.b11 * z1 + geom.b21 * z2, geom.b12 * z1 + geom.b22 * z2


def _bounded(rate: float, bound: float) -> float:
    return rate if -bound <= rate <= bound else math.copysign(bound, rate)


def vss_ll(geom: LLGeometry, desired: Vec2, gains: LLGains, rate_bound: float = math.inf) -> Vec2:
    """Sliding-mode l-l control (33): with S = xi - xi^d, dS/dt = -H sat(S / epsilon) - Lambda S.

    With bounded motors each distance's reaching rate is also bounded (`rate_bound`, m/s), channel by channel:
    scaling the whole command down instead would let a large error on one distance (far from the VRR) drown
    the small one that keeps the robot clear of its first leader.
    """
    s1 = geom.l13 - desired[0]
    s2 = geom.l23 - desired[1]
    rate1 = _bounded(-gains.H[0] * sat(s1 / gains.epsilon) - gains.Lambda[0] * s1, rate_bound)
    rate2 = _bounded(-gains.H[1] * sat(s2 / gains.epsilon) - gains.Lambda[1] * s2, rate_bound)
    return _solve_ll(geom, rate1, rate2, gains)


def fl_ll(geom: LLGeometry, desired: Vec2, fl: FlGains, guard: LLGains, rate_bound: float = math.inf) -> Vec2:
    """The l-l feedback-linearization baseline of [6]: dxi/dt = -k_ll (xi - xi^d), same guard and bound."""
    rate1 = _bounded(-fl.k_ll[0] * (geom.l13 - desired[0]), rate_bound)
    rate2 = _bounded(-fl.k_ll[1] * (geom.l23 - desired[1]), rate_bound)
    return _solve_ll(geom, rate1, rate2, guard)


fast_frozen_inits(__name__)
