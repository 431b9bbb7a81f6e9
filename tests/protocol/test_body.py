"""The motors' limits: what the world enforces and what the robots plan with."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from formation.protocol.body import Body, Limits

LIMITS = Limits(v_max=5.0, omega_max=0.5, a_max=2.0, alpha_max=1.0)
speeds = st.floats(-50.0, 50.0, allow_nan=False)


@given(speeds, speeds)
def test_scaling_keeps_the_curvature_and_fits_both_bounds(v: float, omega: float) -> None:
    sv, somega = LIMITS.scale(v, omega)
    assert abs(sv) <= LIMITS.v_max + 1e-12 and abs(somega) <= LIMITS.omega_max + 1e-12
    assert sv * omega == pytest.approx(somega * v, abs=1e-9)  # the same path: omega / v unchanged
    if abs(v) <= LIMITS.v_max and abs(omega) <= LIMITS.omega_max:
        assert (sv, somega) == (v, omega)


@given(speeds, speeds)
def test_clipping_bounds_each_speed_alone_and_keeps_the_one_that_fits(v: float, omega: float) -> None:
    cv, comega = LIMITS.clip(v, omega)
    assert cv == max(-LIMITS.v_max, min(LIMITS.v_max, v)) and comega == max(
        -LIMITS.omega_max, min(LIMITS.omega_max, omega)
    )
    assert LIMITS.clip(2.0, 40.0) == (2.0, 0.5)  # the turn saturates, the speed is kept (scaling: 0.025 m/s)


@given(speeds, speeds, speeds, speeds)
def test_enforcing_clamps_each_speed_and_its_change_per_tick(v: float, omega: float, pv: float, pw: float) -> None:
    dt = 0.05
    previous = LIMITS.enforce(pv, pw, (0.0, 0.0), 10.0)  # some speed the motors could have run at
    av, aw = LIMITS.enforce(v, omega, previous, dt)
    assert abs(av) <= LIMITS.v_max and abs(aw) <= LIMITS.omega_max
    assert abs(av - previous[0]) <= LIMITS.a_max * dt + 1e-12
    assert abs(aw - previous[1]) <= LIMITS.alpha_max * dt + 1e-12
    # What the motors can follow passes unchanged: a robot planning within the limits is never clamped.
    assert LIMITS.enforce(av, aw, previous, dt) == (av, aw)


def test_unbounded_motors_change_nothing_and_stop_at_once() -> None:
    free = Limits()
    assert not free.bounded and free.enforce(300.0, -7.0, (0.0, 0.0), 0.01) == (300.0, -7.0)
    assert free.stopping_distance(5.0, 0.05) == 0.0
    # Braking at a_max from the next tick: one tick at speed, then v^2 / (2 a).
    assert LIMITS.stopping_distance(4.0, 0.05) == pytest.approx(4.0 * 0.05 + 16.0 / 4.0)


def test_the_distances_of_section_2_3() -> None:
    body = Body(D=3.0, d=1.0, delta=0.3)
    assert (body.contact_distance, body.unsafe_distance) == (6.0, 8.0)
    assert body.scale == 1.0 and Body(0.15, 0.1, 0.05).scale == 0.0625  # D + d against the paper's 4 m
    assert body.clearance == pytest.approx(11.3)
    assert body.unsafe(8.0) and not body.unsafe(math.nextafter(8.0, 9.0))
    assert body.contact(math.nextafter(6.0, 0.0)) and not body.contact(6.0)
