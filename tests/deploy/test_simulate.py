"""The in-process simulator reproduces Section 5, deterministically, and its loop obeys the designed laws."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from agents.geometry import sat
from agents.laws import sliding_surface
from analysis.metrics import MODE_CODE
from deploy.simulate import SimResult, simulate
from tests.conftest import scenario


@pytest.fixture(scope="module")
def column() -> SimResult:
    return simulate(scenario("column"))


@pytest.fixture(scope="module")
def line() -> SimResult:
    return simulate(scenario("line"))


def test_column_is_contact_free_converged_and_f2_passes_f1_by_36(column: SimResult) -> None:
    doc = column.summary()
    assert doc["contacts"] == 0 and doc["converged"]
    assert "ll_follower" in doc["robots"]["F2"]["modes_used"]
    switch = next(e for e in column.events if e.robot == "F2" and "ll_follower" in e.detail)
    assert "F1" in switch.detail
    assert doc["steady"]["F2"]["dx"]["mean"] == pytest.approx(15.0, abs=0.01)
    assert doc["steady"]["F1"]["dx"]["mean"] == pytest.approx(30.0, abs=0.01)


def test_line_is_contact_free_converged_and_f2_takes_the_rear_route(line: SimResult) -> None:
    doc = line.summary()
    assert doc["contacts"] == 0 and doc["converged"]
    assert "ll_rear" in doc["robots"]["F2"]["modes_used"]
    assert doc["steady"]["F1"]["dy"]["mean"] == pytest.approx(10.0, abs=0.01)
    assert doc["steady"]["F2"]["dy"]["mean"] == pytest.approx(-10.0, abs=0.01)


def test_vr_reaching_law_holds_along_the_closed_loop(column: SimResult) -> None:
    """S from ground truth, dS/dt by differences, against -K S - Q sat(S / eps) over F1's VR ticks."""
    sc = column.scenario
    traj = column.trajectory
    f1, ref = traj.ids.index("F1"), traj.ids.index("R")
    r, l = sc.robot("F1").offset
    s = np.array([sliding_surface(tuple(p[f1]), tuple(p[ref]), r, l) for p in traj.poses])
    vr = traj.modes[:, f1] == MODE_CODE["vr"]
    ok = vr[:-1] & vr[1:]
    rate = (s[1:] - s[:-1]) / sc.run.dt
    law = -np.array(sc.vss.K) * s[:-1] - np.array(sc.vss.Q) * np.vectorize(sat)(s[:-1] / sc.vss.epsilon)
    residual = np.abs(rate - law)[ok]
    assert ok.sum() > 19000
    # Zero-order hold: the law holds at each sample and drifts by O(dt) within the step.
    assert residual.max() <= 0.02 * np.abs(law[ok]).max() + 1e-6
    # Reached: the discrete loop stays inside the boundary layer without chattering at the sample rate.
    tail = s[len(s) // 2 :]
    assert np.abs(tail).max() < sc.vss.epsilon
    flips = np.count_nonzero(np.diff(np.sign(tail[:, 0])) != 0)
    assert flips < 10


def test_step_keeps_every_boundary_layer_loop_monotone() -> None:
    sc = scenario("column")
    dt = sc.run.dt
    for gain in (
        sc.vss.K[0] + sc.vss.Q[0] / sc.vss.epsilon,
        sc.ll.Lambda[0] + sc.ll.H[0] / sc.ll.epsilon,
        sc.orientation.eta2 + sc.orientation.eta1 / sc.orientation.epsilon,
    ):
        assert 0.0 < 1.0 - gain * dt < 1.0


def test_same_seed_same_trajectory_and_noise_changes_it() -> None:
    noisy = ("channel.noise.own=[0.05, 0.05, 0.01]", "channel.noise.neighbour=[0.1, 0.1, 0.02]", "run.duration=20")
    a = simulate(scenario("column", *noisy))
    b = simulate(scenario("column", *noisy))
    c = simulate(scenario("column", *noisy, "run.seed=2"))
    assert np.array_equal(a.trajectory.poses, b.trajectory.poses)
    assert np.array_equal(a.commands, b.commands)
    assert not np.array_equal(a.trajectory.poses, c.trajectory.poses)


def test_robustness_vss_fluctuates_less_than_fl_at_matched_gain() -> None:
    window = (100.0, 200.0)
    vss = simulate(scenario("robustness", controller="vss")).summary(window)["steady"]["F1"]
    fl = simulate(scenario("robustness", controller="fl")).summary(window)["steady"]["F1"]
    for axis in ("dx", "dy", "dtheta"):
        assert vss[axis]["amplitude"] < fl[axis]["amplitude"], axis
    assert abs(vss["dy"]["mean"] - 10.0) < abs(fl["dy"]["mean"] - 10.0)


def test_thirty_robots_run() -> None:
    result = simulate(scenario("swarm30", "run.duration=3"))
    doc = result.summary()
    assert len(doc["robots"]) == 30 and doc["ticks"] == 300
    assert np.isfinite(result.commands).all()


def test_cli_json_document_has_the_documented_fields() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "simulate",
            str(scenario("line").source),
            "--json",
            "--window",
            "50",
            "100",
            "--set",
            "run.duration=100",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    doc = json.loads(proc.stdout)
    assert set(doc) == {
        "scenario",
        "duration",
        "dt",
        "controller",
        "ticks",
        "wall_time",
        "min_separation",
        "min_separation_pair",
        "min_separation_time",
        "contacts",
        "unsafe_time",
        "reference_changes",
        "converged",
        "robots",
        "steady",
    }
    assert doc["duration"] == 100.0 and doc["ticks"] == 10000 and doc["scenario"] == "line"
    assert set(doc["robots"]["F2"]) == {"final_error", "settling_time", "mode_switches", "modes_used", "status"}
    assert set(doc["steady"]["F1"]) == {"dx", "dy", "dtheta"}


@pytest.mark.parametrize(("name", "mode"), [("column", "ll_follower"), ("line", "ll_rear")])
def test_the_paper_rules_alone_also_reproduce_section_5_1(name: str, mode: str) -> None:
    doc = simulate(scenario(name, "supervisor.lookahead=0", "supervisor.min_dwell=0")).summary()
    assert doc["contacts"] == 0 and doc["converged"]
    assert mode in doc["robots"]["F2"]["modes_used"]
