"""The in-process simulator reproduces Section 5, deterministically, and its loop obeys the designed laws."""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from formation.agents.geometry import sat
from formation.agents.laws import sliding_surface
from formation.analysis.log import read_run
from formation.analysis.metrics import MODE_CODE, slot_errors
from formation.deploy.cli import _simulate_to_log, build_parser, format_summary
from formation.deploy.generate import FleetSpec, scenario_toml
from formation.deploy.scenario import Scenario, bundled, scenario_from_text
from formation.deploy.simulate import SimResult, simulate
from formation.protocol.errors import Interrupted
from formation.protocol.stop import STOP
from tests.conftest import Cli, Fleet, scenario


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


def test_robustness_vss_fluctuates_less_than_fl_at_k_1_5_but_not_at_k_0_5() -> None:
    """Section 5.2 and docs/results.md: against FL at the VSS boundary-layer slope (k = 1.5, the default) VSS
    fluctuates less on every axis; against FL at the slope VSS really has under (40) (k = K = 0.5) it does not."""
    window = (100.0, 200.0)
    vss = simulate(scenario("robustness", controller="vss")).summary(window)["steady"]["F1"]
    fl = simulate(scenario("robustness", controller="fl")).summary(window)["steady"]["F1"]
    slow = simulate(scenario("robustness", "gains.fl.k=[0.5, 0.5]", controller="fl")).summary(window)["steady"]["F1"]
    for axis in ("dx", "dy", "dtheta"):
        assert vss[axis]["amplitude"] < fl[axis]["amplitude"], axis
        assert slow[axis]["amplitude"] < vss[axis]["amplitude"], axis
    assert abs(vss["dy"]["mean"] - 10.0) < abs(fl["dy"]["mean"] - 10.0)


def test_every_follower_of_thirty_hears_the_reference_one_tick_per_hop() -> None:
    """The range is shorter than the fleet: the reference reaches a follower through relays, one hop per tick,
    and every follower leaves `hold` at the tick its hop count from the reference says."""
    from formation.protocol.spatial import within

    sc = scenario("wedge30", "run.duration=1")
    assert math.isfinite(sc.channel.range)
    reach = within([r.pose for r in sc.robots], sc.channel.range)
    hops, frontier = {0: 0}, [0]  # breadth first from R over the links of the start poses
    while frontier:
        nxt = []
        for i in frontier:
            for j in reach[i]:
                if j not in hops:
                    hops[j] = hops[i] + 1
                    nxt.append(j)
        frontier = nxt
    assert max(hops.values()) >= 2 and len(hops) == 30  # connected, and some followers only through relays
    traj = simulate(sc).trajectory
    hold = MODE_CODE["hold"]
    for k, rid in enumerate(traj.ids):
        if rid in traj.offsets:
            first = int(np.flatnonzero(traj.modes[:, k] != hold)[0])
            assert first == hops[k], rid


@pytest.mark.process
def test_cli_json_document_has_the_documented_fields(cli: Cli) -> None:
    proc = cli("simulate", "line", "--json", "--window", "50", "100", "--set", "run.duration=100", timeout=120)
    assert proc.returncode == 0, proc.stderr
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
        "saturated_ticks",
        "robots",
        "steady",
    }
    assert doc["duration"] == 100.0 and doc["ticks"] == round(100.0 / doc["dt"]) and doc["scenario"] == "line"
    assert set(doc["robots"]["F2"]) == {
        "final_error", "settling_time", "mode_switches", "modes_used", "status", "saturated_ticks",
    }  # fmt: skip
    assert set(doc["steady"]["F1"]) == {"dx", "dy", "dtheta"}


@pytest.mark.process
def test_a_window_that_holds_no_tick_is_one_line_and_exit_2_before_the_run(cli: Cli, tmp_path: Path) -> None:
    log = tmp_path / "never.mcap"
    for command in ("simulate", "run"):
        proc = cli(command, "line", "--window", "300", "400", "--out", str(log), timeout=60)
        assert proc.returncode == 2 and proc.stdout == "", proc.stderr
        refused = "formation: error: --window 300 400: holds no tick of the run (its ticks: from 0 to 199.99 s)\n"
        assert proc.stderr == refused
    assert not log.exists()  # refused before any simulation or process started


@pytest.mark.parametrize(("name", "mode"), [("column", "ll_follower"), ("line", "ll_rear")])
def test_the_paper_rules_alone_also_reproduce_section_5_1(name: str, mode: str) -> None:
    sc = scenario(name, "supervisor.rules=paper")
    sup = sc.supervisor
    assert (sup.lookahead, sup.min_dwell, sup.release_margin) == (0.0, 0.0, 0.0)
    assert sup.orientation_exit == sup.orientation_enter
    doc = simulate(sc).summary()
    assert doc["contacts"] == 0 and doc["converged"]
    assert mode in doc["robots"]["F2"]["modes_used"]


@pytest.mark.parametrize(("gap", "unsafe"), [(8.0, True), (8.0 + 1e-9, False)])
def test_at_exactly_2_d_plus_d_the_switch_the_unsafe_time_and_the_events_agree(gap: float, unsafe: bool) -> None:
    """(9) is one rule, rho <= 2(D + d), for the supervisor, the world's events, the metrics and analyze."""
    from formation.analysis.metrics import MetricParams
    from formation.analysis.report import proximity_entries

    # R stands still and F1 holds at tick 0, so at tick 1 F1 sees R exactly `gap` away.
    sc = scenario(
        "column", "supervisor.rules=paper", "run.duration=0.05", "robots.R.velocity=[0.0, 0.0]",
        f"robots.F1.pose=[{100.0 - gap!r}, 0.0, 0.0]",
    )  # fmt: skip
    assert sc.body.unsafe_distance == 8.0
    result = simulate(sc)
    f1 = result.trajectory.ids.index("F1")
    switched = result.trajectory.modes[1, f1] == MODE_CODE["ll_reference"]
    world_events = [e for e in result.events if e.kind == "unsafe" and e.t == 0.0 and "R-F1" in e.detail]
    summary = result.summary()
    analysed = [e for e in proximity_entries(result.trajectory, MetricParams.of(sc)) if e["kind"] == "unsafe"]
    assert switched == bool(world_events) == (summary["unsafe_time"] > 0) == bool(analysed) == unsafe


@pytest.mark.process
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_cuts_a_simulation_short_with_130_and_a_finished_log(fleet: Fleet, tmp_path: Path, sig: int) -> None:
    log = tmp_path / "cut.mcap"
    proc = fleet.cli("simulate", "wedge30", "--out", str(log))
    deadline = time.monotonic() + 60
    while not (log.exists() and log.stat().st_size > 0) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert read_run(log).complete


def test_the_summary_of_a_cut_run_says_how_much_of_it_was_simulated(column: SimResult) -> None:
    doc = column.summary()
    assert "controller vss  200 s simulated in 20000 ticks of 0.01 s" in format_summary(doc).splitlines()[0]
    whole = {**doc, "duration": 200.004}  # not a whole number of ticks: 20 000 of them, none missing
    assert "controller vss  200.004 s simulated in 20000 ticks" in format_summary(whole).splitlines()[0]
    cut = {**doc, "ticks": 3089}  # what analyze reads from the log of a run interrupted at 30.89 s
    assert "controller vss  30.89 of 200 s simulated in 3089 ticks of 0.01 s" in format_summary(cut).splitlines()[0]


def test_neighbours_beyond_the_relevance_radius_change_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Skipping far neighbours is a saving, not an approximation: the run is the same to the bit."""
    import dataclasses

    sc = scenario_from_text(scenario_toml(FleetSpec("grid", 9, 12.0, seed=2, duration=40.0)), "grid9", "grid9")
    assert sc.agent_config("F1").relevance < 40.0
    filtered = simulate(sc)
    original = Scenario.agent_config
    monkeypatch.setattr(
        Scenario, "agent_config", lambda self, rid: dataclasses.replace(original(self, rid), neighbour_radius=1e9)
    )
    everyone = simulate(sc)
    assert np.array_equal(filtered.trajectory.poses, everyone.trajectory.poses)
    assert np.array_equal(filtered.commands, everyone.commands)


@pytest.mark.parametrize("name", ["column", "line"])
def test_section_5_1_stays_contact_free_and_converged_with_real_motor_limits(name: str) -> None:
    sc = scenario(name, "limits.v_max=5", "limits.omega_max=0.5")
    result = simulate(sc)
    doc = result.summary()
    assert doc["contacts"] == 0 and doc["converged"], doc
    # The robots planned within the limits: the world never had to clamp a command.
    assert doc["saturated_ticks"] == 0
    assert np.abs(result.commands[:, :, 0]).max() <= 5.0 and np.abs(result.commands[:, :, 1]).max() <= 0.5


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_seeded_random_starts_of_nine_robots_are_contact_free(seed: int) -> None:

    spec = FleetSpec("grid" if seed % 2 else "wedge", 9, 20.0, seed=seed, range=80.0, duration=150.0)
    sc = scenario_from_text(scenario_toml(spec), f"nine#{seed}", "nine")
    doc = simulate(sc).summary()
    assert doc["contacts"] == 0 and doc["min_separation"] >= sc.body.contact_distance + sc.safety.margin - 1e-6
    assert doc["saturated_ticks"] == 0


def test_a_follower_whose_slot_is_just_safe_of_the_reference_settles_into_it() -> None:
    # One follower 8.7 m behind the leader (2(D + d) = 8 m), feedback linearization, motors 7.3 m/s: the
    # lookahead used to hold it in ll_reference 6 m short of its slot for the whole run.

    spec = FleetSpec("column", 2, 8.7, seed=104, v_max=7.3, omega_max=1.23, lead_speed=2.79, duration=60.0)
    result = simulate(scenario_from_text(scenario_toml(spec), "generated", "column2", controller="fl"))
    doc = result.summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]


def turning(
    shape: str, robots: int, spacing: float, turn: float, *overrides: str, controller: str = "vss"
) -> SimResult:

    spec = FleetSpec(shape, robots, spacing, seed=3, lead_turn=turn, duration=300.0)
    return simulate(scenario_from_text(scenario_toml(spec), "generated", shape, overrides, controller))


@pytest.mark.parametrize(
    ("shape", "turn", "controller"),
    [("column", 0.03, "vss"), ("column", -0.03, "fl"), ("line", 0.05, "vss"), ("wedge", -0.04, "vss")],
)
def test_a_formation_on_a_lead_turn_settles_exactly_into_its_slots(shape: str, turn: float, controller: str) -> None:
    # Tracking the reference itself would leave the followers metres off their slots on a turn (next test).
    result = turning(shape, 4, 15.0, turn, controller=controller)
    doc = result.summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]
    for rid in result.trajectory.ids[1:]:
        delta, error = slot_errors(result.trajectory, rid)
        assert error[-1] < 1e-3, rid
        # On the slot the heading is the slot's own, phi off the reference's (phi from the lead's turn).
        phi = result.scenario.agent_config(rid).slot_angle
        assert abs(phi) > 0.01 or shape == "line"
        assert abs(delta[-1, 2] + phi) < 1e-3, rid


def test_the_papers_vr_tracking_settles_off_the_slot_on_a_turn_by_the_chord() -> None:
    """With the paper's VR tracking the follower's VR sits on the reference: on a circle of radius R its heading is
    asin(l / R) off the reference's, so it lies 2 l sin(asin(l / R) / 2) from its slot l behind."""
    radius, l = 2.5 / 0.02, 30.0
    paper = turning("column", 2, l, 0.02, "supervisor.slot_tracking=false")
    expected = 2.0 * l * math.sin(0.5 * math.asin(l / radius))
    assert slot_errors(paper.trajectory, "F1")[1][-1] == pytest.approx(expected, abs=0.01)
    assert expected > 7.0
    assert slot_errors(turning("column", 2, l, 0.02).trajectory, "F1")[1][-1] < 1e-3


@pytest.mark.parametrize("shape", ["wedge", "grid", "line"])
def test_a_formation_around_a_parked_leader_parks_in_its_slots(shape: str) -> None:
    # VR tracking's heading error would not decay at all with the reference standing still (docs/fleets.md).

    spec = FleetSpec(shape, 5, 15.0, seed=2, v_max=5.0, lead_speed=0.0, duration=120.0)
    result = simulate(scenario_from_text(scenario_toml(spec), "generated", shape))
    doc = result.summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]
    for rid in result.trajectory.ids[1:]:
        assert "park" in doc["robots"][rid]["modes_used"]
        assert slot_errors(result.trajectory, rid)[1][-1] < 1e-3, rid
        heading = slot_errors(result.trajectory, rid)[0][-1, 2]
        assert abs(heading) < 1e-3, rid


@pytest.mark.parametrize(("heading_within", "converges"), [("0.5", True), ("inf", False)])
def test_a_slot_just_beyond_the_safety_distance_of_a_parked_leader_is_parked_in(
    heading_within: str, converges: bool
) -> None:
    # bench/generated.py --parked seed 87: F1's slot is 0.7 m beyond 2(D + d) of the leader. With the slot's heading
    # weighed from the start (inf, the published law) the path swung within 2(D + d) and F1 cycled with ll_reference.
    spec = FleetSpec(
        "line", 6, 8.675183183500552, seed=87, v_max=11.106007809520996, omega_max=1.3391944291763629,
        lead_speed=0.0, range=28.450849550761944, assign="random", duration=60.0,
    )  # fmt: skip
    overrides = [f"gains.park.heading_within={heading_within}"]
    doc = simulate(scenario_from_text(scenario_toml(spec), "generated", "line", overrides)).summary()
    assert doc["contacts"] == 0
    assert doc["converged"] is converges, {k: r["final_error"] for k, r in doc["robots"].items()}


@pytest.mark.parametrize("name", ["column", "line"])
def test_without_a_turn_slot_tracking_changes_nothing_to_the_bit(name: str) -> None:
    ours = simulate(scenario(name, "run.duration=60"))
    paper = simulate(scenario(name, "run.duration=60", "supervisor.slot_tracking=false"))
    assert np.array_equal(ours.trajectory.poses, paper.trajectory.poses)
    assert np.array_equal(ours.commands, paper.commands)


def test_a_reversing_lead_is_followed_forwards_into_the_slots() -> None:
    # Facing the way their slots move, the followers drive forwards; reversing with the lead as the paper's
    # heading convention would have it, VR tracking's heading dynamics are unstable (both ended 470-490 m off).
    moved = ("robots.R.velocity=[-2.5, 0.0]", "robots.F1.pose=[130, 10, 0]", "robots.F2.pose=[150, 15, 0]")
    doc = simulate(scenario("column", *moved)).summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]


def test_a_leader_alone_runs_and_its_summary_says_there_is_no_pair() -> None:
    text = bundled("column").read_text()
    alone = text[: text.index('id = "F1"')].rsplit("[[robots]]", 1)[0]  # the file up to its first follower
    doc = simulate(scenario_from_text(alone, "alone.toml", "alone", ("run.duration=5",))).summary()
    assert list(doc["robots"]) == ["R"] and doc["converged"] and doc["contacts"] == 0
    assert doc["controller"] == "none" and doc["min_separation_pair"] == []
    assert "min separation -  contacts 0" in format_summary(doc)


def test_slow_turning_followers_far_from_their_slots_do_not_crawl_behind_the_formation() -> None:
    # A generated grid (bench/generated.py seed 5127) with omega_max 0.51 rad/s and a 3.75 m/s lead: F5 in approach,
    # F6 yielding to it, each with its speed scaled down with its saturated turn, ended 123 and 132 m off at 100 s.

    spec = FleetSpec(
        "grid", 10, 12.443164090852079, seed=5127, v_max=9.867894276901373, omega_max=0.5067348519473802,
        lead_speed=3.746449890018777, duration=100.0,
    )  # fmt: skip
    doc = simulate(scenario_from_text(scenario_toml(spec), "generated", "grid10")).summary()
    assert doc["contacts"] == 0 and doc["converged"], {k: r["final_error"] for k, r in doc["robots"].items()}
    assert "approach" in doc["robots"]["F5"]["modes_used"]


def test_a_follower_near_a_tight_turns_centre_leaves_it_for_its_slot() -> None:
    # bench/generated.py --turning seed 5074: the leader drives a 7.9 m circle and the slot lies on it. Released from
    # ll_reference near the centre with its heading 60-86 degrees off, VR tracking reversed at full speed, and F1
    # cycled through four modes round the centre for 600 s, 7.7 m off.

    spec = FleetSpec(
        "wedge", 2, 11.05822604895357, seed=5074, v_max=7.148778227488713, omega_max=1.1563794073895088,
        lead_speed=2.476131581044293, range=87.04598460621776, assign="random", lead_turn=-0.3135, duration=60.0,
    )  # fmt: skip
    doc = simulate(scenario_from_text(scenario_toml(spec), "generated", "wedge2")).summary()
    assert doc["contacts"] == 0 and doc["converged"], {k: r["final_error"] for k, r in doc["robots"].items()}


def test_a_stop_flag_set_without_its_interrupted_still_ends_a_logged_simulation(tmp_path: Path) -> None:

    out = tmp_path / "cut.mcap"
    args = build_parser().parse_args(["simulate", "column", "--out", str(out)])
    STOP.reason = "SIGINT"  # as if the handler's Interrupted had been raised somewhere that dropped it
    try:
        with pytest.raises(Interrupted):
            _simulate_to_log(scenario("column"), str(bundled("column")), args)
    finally:
        STOP.reason = ""
    run = read_run(out)
    assert run.complete and run.truths == []  # cut at the first record, and the file finished
