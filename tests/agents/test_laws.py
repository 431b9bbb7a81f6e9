"""Each control law against the reaching law it was designed for, its determinant and its guard."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation.agents.geometry import desired_slot, sat, slot_angle, tracking_error, turning_reference, vr_point
from formation.agents.laws import (
    FlGains,
    LeaderPoint,
    LLGains,
    OrientationGains,
    ParkGains,
    Pose,
    Vec2,
    VssGains,
    fl_ll,
    fl_vr,
    ll_geometry,
    park,
    sliding_surface,
    vss_ll,
    vss_orientation,
    vss_vr,
)
from formation.protocol.body import Limits
from formation.protocol.errors import ControlError
from formation.protocol.unicycle import arc_step, wrap_angle

VSS = VssGains()


def b_i(theta: float, r: float, l: float) -> np.ndarray:
    """B_i of (15) with the errata's second row."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -r * c - l * s], [s, -r * s + l * c], [0.0, 1.0]])


def c_matrix(theta: float, r: float) -> np.ndarray:
    return np.array([[1.0, 0.0, -abs(r) * math.sin(theta)], [0.0, 1.0, abs(r) * math.cos(theta)]])


@pytest.mark.parametrize("seed", range(5))
def test_det_c_b_is_abs_r_plus_l(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(50):
        theta, r, l = rng.uniform(-math.pi, math.pi), rng.uniform(-20, 20), rng.uniform(-5, 30)
        assert np.linalg.det(c_matrix(theta, r) @ b_i(theta, r, l)) == pytest.approx(abs(r) + l, abs=1e-9)


def test_vr_point_kinematics_follow_b_i() -> None:
    """Finite differences of (4) along the unicycle reproduce (5) with the errata's sign."""
    x, y, th, v, w, h = 1.0, 2.0, 0.4, 1.5, -0.7, 1e-6
    r, l = 10.0, 15.0
    after = arc_step(x, y, th, v, w, h)
    before = arc_step(x, y, th, v, w, -h)
    rate = (np.array(vr_point(*after, r, l)) - np.array(vr_point(*before, r, l))) / (2 * h)
    assert rate == pytest.approx(b_i(th, r, l)[:2] @ [v, w], abs=1e-6)


def test_desired_slot_puts_the_vr_on_the_reference() -> None:
    ref = (100.0, 5.0, 0.6)
    x, y = desired_slot(*ref, 10.0, 15.0)
    assert vr_point(x, y, ref[2], 10.0, 15.0) == pytest.approx(ref[:2], abs=1e-12)
    assert desired_slot(100.0, 0.0, 0.0, 10.0, 15.0) == pytest.approx((85.0, -10.0))


def surface_rate(pose_i, pose_r, u_i, u_r, r, l, h=1e-6):  # type: ignore[no-untyped-def]
    """dS/dt by central differences, both robots moving under their commands."""
    fwd = sliding_surface(arc_step(*pose_i, *u_i, h), arc_step(*pose_r, *u_r, h), r, l)
    back = sliding_surface(arc_step(*pose_i, *u_i, -h), arc_step(*pose_r, *u_r, -h), r, l)
    return (np.array(fwd) - np.array(back)) / (2 * h)


@pytest.mark.parametrize(("r", "l"), [(10.0, 15.0), (0.0, 30.0), (10.0, 0.0), (-10.0, 0.0), (-4.0, 2.0)])
def test_vss_vr_imposes_the_reaching_law_instantaneously(r: float, l: float) -> None:
    rng = np.random.default_rng(7)
    for _ in range(30):
        pose_r = (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-math.pi, math.pi))
        pose_i = (
            pose_r[0] + rng.uniform(-20, 20),
            pose_r[1] + rng.uniform(-20, 20),
            pose_r[2] + rng.uniform(-1.4, 1.4),
        )
        u_r = (rng.uniform(0, 3), rng.uniform(-0.3, 0.3))
        u = vss_vr(pose_i, pose_r, u_r, r, l, VSS)
        s = np.array(sliding_surface(pose_i, pose_r, r, l))
        law = -np.array(VSS.K) * s - np.array(VSS.Q) * np.array([sat(v / VSS.epsilon) for v in s])
        assert surface_rate(pose_i, pose_r, u, u_r, r, l) == pytest.approx(law, abs=1e-5)


@pytest.mark.parametrize(("r", "l"), [(10.0, 15.0), (0.0, 30.0), (10.0, 0.0), (-4.0, 2.0)])
def test_both_vr_laws_keep_their_design_against_a_turning_reference(r: float, l: float) -> None:
    """Given the virtual reference of a lead turn (its point velocity and heading rate), the VSS law still imposes
    the reaching law and the FL law still linearizes the error, both measured along the moving virtual pose."""
    rng = np.random.default_rng(11)
    fl = FlGains(k=(0.5, 0.8))
    for _ in range(20):
        lead = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), float(rng.uniform(-math.pi, math.pi)))
        u_r = (float(rng.uniform(0.5, 3.0)), float(rng.choice([-1, 1]) * rng.uniform(0.01, 0.2)))
        phi = slot_angle(*u_r, r, l)
        pose_q, velocity = turning_reference(*lead, *u_r, r, l, phi)
        pose_i = (pose_q[0] + rng.uniform(-20, 20), pose_q[1] + rng.uniform(-20, 20), pose_q[2] + rng.uniform(-1, 1))
        h = 1e-6

        def virtual(t: float, lead: Pose = lead, u_r: Vec2 = u_r, phi: float = phi) -> Pose:
            return turning_reference(*arc_step(*lead, *u_r, t), *u_r, r, l, phi)[0]

        u = vss_vr(pose_i, pose_q, u_r, r, l, VSS, velocity)
        s = np.array(sliding_surface(pose_i, pose_q, r, l))
        law = -np.array(VSS.K) * s - np.array(VSS.Q) * np.array([sat(v / VSS.epsilon) for v in s])
        fwd = sliding_surface(arc_step(*pose_i, *u, h), virtual(h), r, l)
        back = sliding_surface(arc_step(*pose_i, *u, -h), virtual(-h), r, l)
        assert (np.array(fwd) - back) / (2 * h) == pytest.approx(law, abs=1e-5)
        if l == 0.0:
            continue
        u = fl_vr(pose_i, pose_q, u_r, r, l, fl, velocity)
        e = np.array(tracking_error(pose_i, pose_q, r, l)[:2])
        fwd_e = tracking_error(arc_step(*pose_i, *u, h), virtual(h), r, l)[:2]
        back_e = tracking_error(arc_step(*pose_i, *u, -h), virtual(-h), r, l)[:2]
        assert (np.array(fwd_e) - back_e) / (2 * h) == pytest.approx(-np.array(fl.k) * e, abs=1e-5)


def test_vss_vr_refuses_a_degenerate_offset() -> None:
    with pytest.raises(ControlError):
        vss_vr((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (1.0, 0.0), 0.0, 0.0, VSS)


def test_fl_vr_refuses_a_line_formation() -> None:
    with pytest.raises(ControlError, match="l != 0"):
        fl_vr((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (1.0, 0.0), 10.0, 0.0, FlGains())


@pytest.mark.parametrize("seed", range(5))
def test_the_exact_equivalent_control_is_20_plus_the_missing_r_omega_term(seed: int) -> None:
    """With K = Q = 0 the law is the equivalent control of (19). The printed (20) lacks r * omega_eq in v
    (docs/derivations.md): for omega_r = 0 that is the term -v_r r sin(e_theta) / (|r| + l)."""
    rng = np.random.default_rng(seed)
    r, l = float(rng.uniform(-20, 20)), float(rng.uniform(0.5, 30))
    pose_r = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), float(rng.uniform(-math.pi, math.pi)))
    pose_i = (*rng.uniform(-50, 50, 2).tolist(), pose_r[2] + float(rng.uniform(-1.0, 1.0)))
    v_r, w_r = float(rng.uniform(0.5, 3.0)), float(rng.uniform(-0.2, 0.2))
    v, w = vss_vr(pose_i, pose_r, (v_r, w_r), r, l, VssGains(K=(0.0, 0.0), Q=(0.0, 0.0)))
    e, ar = pose_i[2] - pose_r[2], abs(r)
    v20 = v_r * (math.cos(e) - ar * e / (ar + l) * math.sin(e)) + w_r * r * r * e / (ar + l)
    w20 = -v_r / (ar + l) * math.sin(e) + ar / (ar + l) * w_r
    assert w == pytest.approx(w20, rel=1e-9, abs=1e-12)
    assert v == pytest.approx(v20 + r * w20, rel=1e-9, abs=1e-12)


def test_fl_vr_linearizes_the_vr_error() -> None:
    """d(p_v - p_r)/dt = -k (p_v - p_r): the VR error decays exactly as exp(-k t) in continuous time."""
    gains = FlGains(k=(0.5, 0.8))
    pose_i, pose_r, u_r, r, l = (80.0, -20.0, 0.3), (100.0, 0.0, 0.0), (2.5, 0.0), 10.0, 15.0
    u = fl_vr(pose_i, pose_r, u_r, r, l, gains)
    h = 1e-6
    e = np.array(tracking_error(pose_i, pose_r, r, l)[:2])
    fwd = np.array(tracking_error(arc_step(*pose_i, *u, h), arc_step(*pose_r, *u_r, h), r, l)[:2])
    back = np.array(tracking_error(arc_step(*pose_i, *u, -h), arc_step(*pose_r, *u_r, -h), r, l)[:2])
    assert (fwd - back) / (2 * h) == pytest.approx(-np.array(gains.k) * e, abs=1e-5)


@pytest.mark.parametrize("l", [15.0, -15.0])
def test_fl_vr_heading_zero_dynamics_turn_the_robot_round_for_a_slot_ahead(l: float) -> None:
    """With the VR on the reference, FL leaves the heading to de/dt = -v_r sin(e) / l (docs/derivations.md): it decays
    behind the reference (l > 0) and grows ahead of it (l < 0), which is why the loader refuses 'fl' with l < 0."""
    gains, r, u_r, dt = FlGains(), 8.0, (2.0, 0.0), 0.01
    lead = (0.0, 0.0, 0.0)
    theta = 0.05
    x_s, y_s = desired_slot(*lead, r, l)
    # The follower whose VR is exactly on the reference, heading off by 0.05 rad.
    x = x_s + l * (1.0 - math.cos(theta)) + r * math.sin(theta)
    y = y_s - l * math.sin(theta) + r * (1.0 - math.cos(theta))
    pose = (x, y, theta)
    assert tracking_error(pose, lead, r, l)[:2] == pytest.approx((0.0, 0.0), abs=1e-12)
    assert fl_vr(pose, lead, u_r, r, l, gains)[1] == pytest.approx(-u_r[0] * math.sin(theta) / l, rel=1e-12)
    for _ in range(3000):
        u = fl_vr(pose, lead, u_r, r, l, gains)
        pose, lead = arc_step(*pose, *u, dt), arc_step(*lead, *u_r, dt)
    heading_error = abs(wrap_angle(pose[2] - lead[2]))
    if l > 0.0:
        assert heading_error < 0.05 * math.exp(-u_r[0] / l * 30.0) * 1.5
    else:
        assert heading_error > math.pi / 2


@pytest.mark.parametrize("law", ["vss", "fl"])
@pytest.mark.parametrize(("factor", "settles"), [(0.5, True), (1.0, True), (2.5, False)])
def test_a_slot_near_the_singular_line_needs_a_short_tick(law: str, factor: float, settles: bool) -> None:
    """The heading's zero dynamics de/dt = -(v_r / det) sin(e), det = |r| + l (VSS) or l (FL), sampled every dt: with
    v_r dt / det = 2.5 the closed loop diverges, at 1 and below it settles (the loader refuses factors >= 1)."""
    r, l = (10.0, -9.9) if law == "vss" else (0.0, 0.1)
    det, v_r = (abs(r) + l if law == "vss" else l), 2.0
    dt = factor * det / v_r
    lead = (0.0, 0.0, 0.0)
    pose = (*desired_slot(*lead, r, l), 0.05)
    for _ in range(3000):
        u = (
            vss_vr(pose, lead, (v_r, 0.0), r, l, VSS)
            if law == "vss"
            else fl_vr(pose, lead, (v_r, 0.0), r, l, FlGains())
        )
        pose, lead = arc_step(*pose, *u, dt), arc_step(*lead, v_r, 0.0, dt)
    off = math.dist(pose[:2], desired_slot(*lead, r, l))
    assert (off < 1e-6 and abs(wrap_angle(pose[2] - lead[2])) < 1e-6) == settles, off


def test_orientation_reaching_law_along_a_closed_loop_trajectory() -> None:
    """S = e + lam int(e) obeys dS/dt = -eta1 sat(S/eps) - eta2 S on the discrete closed loop."""
    gains = OrientationGains()
    dt = 0.01
    theta, theta_r, omega_r, integral = 2.8, 0.0, 0.05, 0.0
    residuals, rates = [], []
    for _ in range(5000):
        e = theta - theta_r
        s = e + gains.lam * integral
        omega = vss_orientation(theta, theta_r, omega_r, integral, gains)
        integral += e * dt
        theta += omega * dt
        theta_r += omega_r * dt
        s_next = (theta - theta_r) + gains.lam * integral
        law = -gains.eta1 * sat(s / gains.epsilon) - gains.eta2 * s
        residuals.append((s_next - s) / dt - law)
        rates.append(abs(law))
    # The only mismatch is the one-step lag of the integral term, lam * (e_{k+1} - e_k) = O(lam dt).
    assert max(abs(x) for x in residuals) <= 2e-4 * max(rates) + 1e-9


def ll_rates(pose, u, leaders, h=1e-6):  # type: ignore[no-untyped-def]
    def xi(p, t):  # type: ignore[no-untyped-def]
        moved = [LeaderPoint(q.name, q.x + q.vx * t, q.y + q.vy * t, q.vx, q.vy) for q in leaders]
        g = ll_geometry(p, moved[0], moved[1], 3.0)
        return np.array([g.l13, g.l23])

    return (xi(arc_step(*pose, *u, h), h) - xi(arc_step(*pose, *u, -h), -h)) / (2 * h)


def test_vss_ll_imposes_its_reaching_law_away_from_the_singularity() -> None:
    gains = LLGains()
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        leaders = [LeaderPoint(n, *rng.uniform(-20, 20, 2), *rng.uniform(-2, 2, 2)) for n in ("L1", "L2")]
        pose = (*rng.uniform(-20, 20, 2), rng.uniform(-math.pi, math.pi))
        geom = ll_geometry(pose, leaders[0], leaders[1], 3.0)
        if abs(geom.sin_gamma21) < gains.singular_sin or min(geom.l13, geom.l23) < 1.0:
            continue
        desired = (11.3, 5.0)
        u = vss_ll(geom, desired, gains)
        s = np.array([geom.l13 - desired[0], geom.l23 - desired[1]])
        law = -np.array(gains.H) * [sat(v / gains.epsilon) for v in s] - np.array(gains.Lambda) * s
        assert ll_rates(pose, u, leaders) == pytest.approx(law, abs=1e-5)
        checked += 1
    assert checked > 100


def test_fl_ll_is_the_proportional_law_of_6() -> None:
    fl, guard = FlGains(k_ll=(0.6, 0.9)), LLGains()
    leaders = [LeaderPoint("L1", 0.0, 0.0, 2.0, 0.0), LeaderPoint("L2", 10.0, 0.0, 2.0, 0.0)]
    pose = (4.0, -8.0, 0.3)
    geom = ll_geometry(pose, *leaders, 3.0)
    u = fl_ll(geom, (11.3, 6.0), fl, guard)
    want = -np.array(fl.k_ll) * (np.array([geom.l13, geom.l23]) - [11.3, 6.0])
    assert ll_rates(pose, u, leaders) == pytest.approx(want, abs=1e-5)


def test_det_b_is_d_sin_gamma21() -> None:
    leaders = (LeaderPoint("L1", 0.0, 0.0, 0.0, 0.0), LeaderPoint("L2", 10.0, 0.0, 0.0, 0.0))
    pose = (2.0, -7.0, 1.1)
    geom = ll_geometry(pose, *leaders, 3.0)
    cx, cy = 2.0 + 3.0 * math.cos(1.1), -7.0 + 3.0 * math.sin(1.1)
    gamma1, gamma2 = math.atan2(cy, cx) - 1.1, math.atan2(cy, cx - 10.0) - 1.1
    assert geom.det == pytest.approx(3.0 * math.sin(gamma2 - gamma1), abs=1e-12)
    assert geom.l13 == pytest.approx(math.hypot(cx, cy))


def test_singularity_guard_keeps_commands_finite_and_bounded() -> None:
    """Castor crossing the line through both leaders: exact inverse outside, damped inside, never inf."""
    gains = LLGains()
    leaders = (LeaderPoint("L1", 0.0, 0.0, 2.5, 0.0), LeaderPoint("L2", 20.0, 0.0, 2.5, 0.0))
    desired = (11.3, 11.3)
    worst = 0.0
    for y in np.linspace(-2.0, 2.0, 4001):
        # Castor at (8, y): exactly on the leaders' line at y = 0, where det B = 0.
        pose = (8.0 - 3.0, float(y), 0.0)
        geom = ll_geometry(pose, *leaders, 3.0)
        v, w = vss_ll(geom, desired, gains)
        assert math.isfinite(v) and math.isfinite(w)
        worst = max(worst, math.hypot(v, w))
    rhs_bound = 2.5 + 0.1 + 0.6 * 12.0  # |b| + H + Lambda |S| over this sweep
    d = 3.0
    exact_bound = math.sqrt(2 * (1 + d * d)) / (d * gains.singular_sin) * math.sqrt(2) * rhs_bound
    assert worst <= exact_bound
    exactly_singular = ll_geometry((5.0, 0.0, 0.0), *leaders, 3.0)
    assert exactly_singular.det == pytest.approx(0.0, abs=1e-12)
    assert all(math.isfinite(c) for c in vss_ll(exactly_singular, desired, gains))


def test_singularity_guard_is_continuous_at_its_threshold() -> None:
    gains = LLGains()
    leaders = (LeaderPoint("L1", 0.0, 0.0, 2.5, 0.0), LeaderPoint("L2", 20.0, 0.0, 2.5, 0.0))
    commands, sines = [], []
    for y in np.linspace(0.0, 6.0, 60001):
        geom = ll_geometry((5.0, float(y), 0.0), *leaders, 3.0)
        commands.append(vss_ll(geom, (11.3, 11.3), gains))
        sines.append(abs(geom.sin_gamma21))
    k = int(np.argmax(np.array(sines) >= gains.singular_sin))
    assert k > 0
    jump = math.dist(commands[k - 1], commands[k])
    step = math.dist(commands[k], commands[k + 1])
    assert jump <= 5 * step + 1e-9


def test_castor_on_a_leader_gives_a_finite_command() -> None:
    leader = LeaderPoint("L1", 3.0, 0.0, 1.0, 0.0)
    geom = ll_geometry((0.0, 0.0, 0.0), leader, LeaderPoint("L2", 3.0, 5.0, 0.0, 0.0), 3.0)
    assert all(math.isfinite(c) for c in vss_ll(geom, (11.3, 2.0), LLGains()))


def park_lyapunov(pose: Pose, goal: Pose, gains: ParkGains) -> float:
    e = math.hypot(goal[0] - pose[0], goal[1] - pose[1])
    bearing = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    alpha, theta = wrap_angle(bearing - pose[2]), wrap_angle(bearing - goal[2])
    return 0.5 * (e * e + alpha * alpha + gains.heading_weight(e) * theta * theta)


def test_park_makes_its_lyapunov_function_decrease_as_derived() -> None:
    """dV/dt by central differences along the commanded arc equals -gamma e^2 cos(alpha)^2 - k alpha^2, with the
    slot's heading weighed (e <= heading_within) and not (beyond)."""
    gains, rng, h = ParkGains(), np.random.default_rng(3), 1e-6
    weighed = 0
    for _ in range(400):
        goal = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), float(rng.uniform(-math.pi, math.pi)))
        e, direction = 10.0 ** float(rng.uniform(-2, 2)), float(rng.uniform(-math.pi, math.pi))
        pose = (goal[0] - e * math.cos(direction), goal[1] - e * math.sin(direction), float(rng.uniform(-3.14, 3.14)))
        alpha = wrap_angle(direction - pose[2])
        if abs(abs(alpha) - math.pi) < 1e-3 or abs(e - gains.heading_within) < 1e-3:
            continue  # the bearing's wrap and the weight's step: V is discontinuous there
        weighed += e <= gains.heading_within
        u = park(pose, goal, gains)
        rate = (
            park_lyapunov(arc_step(*pose, *u, h), goal, gains) - park_lyapunov(arc_step(*pose, *u, -h), goal, gains)
        ) / (2 * h)
        expected = -gains.gamma * e * e * math.cos(alpha) ** 2 - gains.k * alpha * alpha
        assert rate == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert 100 < weighed < 300


def test_park_never_takes_a_robot_back_out_of_the_distance_its_goals_heading_counts_within() -> None:
    """e' = -gamma e cos(alpha)^2 under either weight: along bounded, sampled 0.05 s arcs the distance grows by at
    most the arc's second-order term (2e-6 of it measured), and a robot that has come within heading_within stays."""
    gains, rng, motors = ParkGains(), np.random.default_rng(11), Limits(v_max=5.0, omega_max=1.0)
    entered = 0
    for _ in range(40):
        goal = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), float(rng.uniform(-math.pi, math.pi)))
        pose = (float(rng.uniform(-80, 80)), float(rng.uniform(-80, 80)), float(rng.uniform(-math.pi, math.pi)))
        distance, inside = math.hypot(pose[0] - goal[0], pose[1] - goal[1]), False
        for _ in range(int(120 / 0.05)):
            pose = arc_step(*pose, *motors.scale(*park(pose, goal, gains)), 0.05)
            now = math.hypot(pose[0] - goal[0], pose[1] - goal[1])
            assert now <= distance * (1.0 + 1e-5)
            assert not (inside and now > gains.heading_within)
            inside, distance = inside or now <= gains.heading_within, now
        entered += inside
    assert entered == 40


def test_park_with_an_unbounded_heading_distance_is_the_published_law() -> None:
    goal, pose = (3.0, -2.0, 1.0), (-20.0, 15.0, -2.5)
    e = math.hypot(goal[0] - pose[0], goal[1] - pose[1])
    bearing = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    alpha, theta = wrap_angle(bearing - pose[2]), wrap_angle(bearing - goal[2])
    gains = ParkGains(heading_within=math.inf)
    expected_omega = gains.k * alpha + gains.gamma * math.cos(alpha) * math.sin(alpha) / alpha * (alpha + 4.0 * theta)
    assert park(pose, goal, gains) == pytest.approx((gains.gamma * e * math.cos(alpha), expected_omega), rel=1e-12)
    assert park(pose, goal, ParkGains())[1] != pytest.approx(expected_omega, rel=1e-3)


@pytest.mark.parametrize("seed", range(3))
def test_park_brings_a_sampled_robot_within_bounded_motors_to_the_pose_and_keeps_it_there(seed: int) -> None:
    # Scaled into 5 m/s and 1 rad/s as a bounded robot's command is, at dt = 0.05 s, from anywhere 115 m around.
    gains, rng, motors = ParkGains(), np.random.default_rng(seed), Limits(v_max=5.0, omega_max=1.0)
    for _ in range(10):
        goal = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), float(rng.uniform(-math.pi, math.pi)))
        pose = (float(rng.uniform(-80, 80)), float(rng.uniform(-80, 80)), float(rng.uniform(-math.pi, math.pi)))
        worst_late = 0.0
        for step in range(int(200 / 0.05)):
            pose = arc_step(*pose, *motors.scale(*park(pose, goal, gains)), 0.05)
            if step * 0.05 >= 120.0:
                miss = math.hypot(pose[0] - goal[0], pose[1] - goal[1]) + abs(wrap_angle(pose[2] - goal[2]))
                worst_late = max(worst_late, miss)
        assert worst_late < 1e-6
