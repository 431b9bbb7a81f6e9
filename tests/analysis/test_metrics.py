"""The metrics on hand-built trajectories whose answers are known."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from formation.analysis.metrics import MODE_CODE, MetricParams, Trajectory, summarize
from formation.protocol.body import Body
from formation.protocol.errors import InputError

PARAMS = MetricParams(Body(D=3.0, d=1.0), tolerance=0.5)


def straight(ticks: int, gaps: np.ndarray) -> Trajectory:
    """R at x = t, F 15 m behind plus gaps[t] (its slot error)."""
    t = np.arange(ticks) * 1.0
    poses = np.zeros((ticks, 2, 3))
    poses[:, 0, 0] = t
    poses[:, 1, 0] = t - 15.0 - gaps
    modes = np.full((ticks, 2), MODE_CODE["vr"])
    modes[:, 0] = MODE_CODE["lead"]
    modes[3:5, 1] = MODE_CODE["ll_follower"]
    return Trajectory(
        ("R", "F"), 1.0, np.arange(ticks), poses, modes, np.zeros(ticks, dtype=np.int64), {"F": (0.0, 15.0)}
    )


def test_contacts_count_entries_below_2d_and_unsafe_time_counts_ticks() -> None:
    gaps = np.zeros(10)
    gaps[2] = -10.0  # 5 m apart: contact (< 6) and unsafe (<= 8)
    gaps[3] = -8.0  # 7 m: unsafe only
    gaps[6] = -10.0  # a second contact
    doc = summarize(straight(10, gaps), PARAMS)
    assert doc["contacts"] == 2
    assert doc["unsafe_time"] == pytest.approx(3.0)
    assert doc["min_separation"] == pytest.approx(5.0)
    assert doc["min_separation_pair"] == ["F", "R"]
    assert doc["min_separation_time"] == pytest.approx(2.0)


def test_settling_time_final_error_and_modes() -> None:
    gaps = np.array([5.0, 3.0, 1.0, 0.6, 0.2, 0.9, 0.4, 0.3, 0.1, 0.0])
    doc = summarize(straight(10, gaps), PARAMS)
    f = doc["robots"]["F"]
    assert f["final_error"] == pytest.approx(0.0)
    assert f["settling_time"] == pytest.approx(6.0)
    assert f["mode_switches"] == 2
    assert f["modes_used"] == ["vr", "ll_follower"]
    assert doc["converged"] is True
    unconverged = summarize(straight(10, gaps + 1.0), PARAMS)
    assert unconverged["converged"] is False and unconverged["robots"]["F"]["settling_time"] is None


def test_steady_statistics_over_a_window() -> None:
    gaps = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0, 1.0, -1.0, 1.0])
    doc = summarize(straight(10, gaps), PARAMS, window=(5.0, 9.0))
    dx = doc["steady"]["F"]["dx"]
    assert dx["mean"] == pytest.approx(15.2)
    assert dx["amplitude"] == pytest.approx(2.0)
    assert doc["steady"]["F"]["dy"] == {"mean": 0.0, "amplitude": 0.0}


@pytest.mark.parametrize("window", [(9.5, 20.0), (-3.0, -0.5), (4.2, 4.8)])
def test_a_window_that_holds_no_tick_is_refused_not_summarized_as_nan(window: tuple[float, float]) -> None:
    with pytest.raises(InputError, match=r"holds no tick of the run \(its ticks: from 0 to 9 s\)"):
        summarize(straight(10, np.zeros(10)), PARAMS, window)
    assert summarize(straight(10, np.zeros(10)), PARAMS, (8.5, 9.5))["steady"]["F"]["dx"]["amplitude"] == 0.0


def test_compare_and_summarize_give_the_same_steady_state_over_the_same_rows() -> None:
    """Both skip the ticks at which a follower was itself the reference (here F, once R has failed)."""
    from formation.analysis.report import steady_state

    gaps = np.linspace(1.0, -1.0, 10)
    base = straight(10, gaps)
    reference = base.reference.copy()
    reference[7:] = 1  # R failed at t = 7: F became the reference
    traj = Trajectory(base.ids, base.dt, base.ticks, base.poses, base.modes, reference, base.offsets)
    window = (2.0, 9.0)
    summary = summarize(traj, PARAMS, window)["steady"]["F"]
    compared = steady_state(traj, window)["F"]
    for axis in ("dx", "dy", "dtheta"):
        assert {k: compared[axis][k] for k in ("mean", "amplitude")} == summary[axis]
    assert summary["dx"]["mean"] == pytest.approx(15.0 + float(np.mean(gaps[2:7])))


def test_a_follower_that_was_the_reference_all_through_the_window_is_nan_without_a_warning() -> None:
    from formation.analysis.report import steady_state

    base = straight(10, np.zeros(10))
    reference = base.reference.copy()
    reference[4:] = 1  # R failed at t = 4: F was the reference through the window (5, 9)
    traj = Trajectory(base.ids, base.dt, base.ticks, base.poses, base.modes, reference, base.offsets)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "Mean of empty slice" once reached compare's output
        compared = steady_state(traj, (5.0, 9.0))["F"]
    assert all(math.isnan(compared[axis][k]) for axis in ("dx", "dy") for k in ("mean", "amplitude", "ideal"))
    assert compared["dtheta"]["ideal"] == 0.0
