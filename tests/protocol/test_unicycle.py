"""The world integrates the unicycle exactly: closed form, a fine reference integrator, composition."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation.protocol.unicycle import arc_step, wrap_angle


def closed_form(x: float, y: float, th: float, v: float, w: float, t: float) -> tuple[float, float, float]:
    return (
        x + v / w * (math.sin(th + w * t) - math.sin(th)),
        y - v / w * (math.cos(th + w * t) - math.cos(th)),
        th + w * t,
    )


def rk4(x: float, y: float, th: float, v: float, w: float, t: float, steps: int) -> tuple[float, float, float]:
    h = t / steps
    state = np.array([x, y, th])

    def f(s: np.ndarray) -> np.ndarray:
        return np.array([v * math.cos(s[2]), v * math.sin(s[2]), w])

    for _ in range(steps):
        k1 = f(state)
        k2 = f(state + h / 2 * k1)
        k3 = f(state + h / 2 * k2)
        k4 = f(state + h * k3)
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return float(state[0]), float(state[1]), float(state[2])


@pytest.mark.parametrize(("v", "w", "dt"), [(2.5, 0.3, 0.01), (-1.0, 2.0, 0.5), (3.0, -7.0, 1.0), (0.5, 1e-3, 2.0)])
def test_arc_step_matches_the_closed_form(v: float, w: float, dt: float) -> None:
    got = arc_step(1.0, -2.0, 0.7, v, w, dt)
    want = closed_form(1.0, -2.0, 0.7, v, w, dt)
    assert got == pytest.approx(want, abs=1e-12)


def test_arc_step_matches_a_fine_reference_integrator() -> None:
    got = arc_step(3.0, 4.0, -2.0, 1.7, 0.9, 3.0)
    want = rk4(3.0, 4.0, -2.0, 1.7, 0.9, 3.0, 20000)
    assert got == pytest.approx(want, abs=1e-10)


def test_straight_line_limit_has_no_cancellation() -> None:
    x, y, th = arc_step(0.0, 0.0, 0.3, 2.0, 1e-14, 10.0)
    assert (x, y) == pytest.approx((20 * math.cos(0.3), 20 * math.sin(0.3)), abs=1e-12)
    assert th == pytest.approx(0.3 + 1e-13, abs=1e-15)
    assert arc_step(0.0, 0.0, 0.3, 2.0, 0.0, 10.0)[:2] == pytest.approx((20 * math.cos(0.3), 20 * math.sin(0.3)))


def test_series_branch_is_continuous_with_the_exact_branch() -> None:
    for w in (1.999e-4, 2.0e-4, 2.001e-4):
        assert arc_step(0.0, 0.0, 0.1, 1.0, w, 1.0) == pytest.approx(rk4(0.0, 0.0, 0.1, 1.0, w, 1.0, 200), abs=1e-13)


def test_steps_compose_exactly() -> None:
    one = arc_step(0.0, 0.0, 0.0, 1.3, 0.8, 2.0)
    half = arc_step(*arc_step(0.0, 0.0, 0.0, 1.3, 0.8, 1.0), 1.3, 0.8, 1.0)
    assert one == pytest.approx(half, abs=1e-12)


def test_wrap_angle() -> None:
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-math.pi) == pytest.approx(-math.pi)
    assert -math.pi <= wrap_angle(math.pi) < math.pi
