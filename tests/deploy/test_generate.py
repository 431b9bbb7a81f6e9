"""`formation scenario`: every shape gives a complete, valid scenario with its slots and safe random starts."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest

from formation.deploy.generate import (
    GIVEN_SLOTS,
    SHAPES,
    FleetSpec,
    least_cost_assignment,
    out_of_reach,
    scenario_toml,
    slot_points,
    slots,
)
from formation.deploy.scenario import bundled, load_scenario, scenario_from_text
from formation.deploy.simulate import simulate
from formation.protocol.errors import ScenarioError
from tests.conftest import Cli


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("robots", [3, 9, 30])
def test_every_shape_writes_a_valid_scenario(shape: str, robots: int) -> None:
    spec = FleetSpec(shape, robots, 20.0, seed=robots, range=80.0)
    sc = scenario_from_text(scenario_toml(spec), "generated", f"{shape}{robots}")
    assert len(sc.robots) == robots and sc.leader.pose == (0.0, 0.0, 0.0)
    assert sc.limits.v_max == 2 * spec.lead_speed and sc.limits.omega_max == 1.0
    assert sc.channel.range == 80.0 and math.isfinite(sc.run.duration)
    gap = sc.body.unsafe_distance
    for a, b in itertools.combinations(sc.robots, 2):
        assert math.dist(a.pose[:2], b.pose[:2]) > gap  # and the margin: START_MARGIN
    offsets = [f.offset for f in sorted(sc.followers, key=lambda f: f.priority)]
    assert offsets == sorted(offsets, key=lambda o: math.hypot(*o))  # nearest slot, highest priority


@pytest.mark.parametrize("shape", SHAPES)
def test_slots_are_spacing_apart_and_never_ahead_of_the_reference(shape: str) -> None:
    offsets = slots(shape, 11, 15.0)
    points = [(0.0, 0.0), *slot_points(offsets)]
    nearest = [min(math.dist(p, q) for q in points if q is not p) for p in points]
    assert min(nearest) == pytest.approx(15.0, rel=1e-6)  # the spacing is the distance between neighbours
    assert all(abs(r) + l > 0.0 for r, l in offsets)  # VSS VR tracking exists for every slot


def test_starts_go_to_the_slots_by_least_total_squared_distance() -> None:
    spec = FleetSpec("wedge", 6, 20.0, seed=3)
    sc = scenario_from_text(scenario_toml(spec), "generated", "wedge6")
    starts = [f.pose[:2] for f in sc.followers]
    targets = slot_points([f.offset for f in sc.followers])
    cost = sum(math.dist(s, t) ** 2 for s, t in zip(starts, targets, strict=True))
    best = min(
        sum(math.dist(starts[i], targets[j]) ** 2 for i, j in enumerate(perm))
        for perm in itertools.permutations(range(len(starts)))
    )
    assert cost == pytest.approx(best)


def test_the_assignment_is_optimal_on_random_costs() -> None:
    import numpy as np

    rng = np.random.default_rng(4)
    for n in (1, 2, 4, 6):
        cost = rng.random((n, n)).tolist()
        got = least_cost_assignment(cost)
        best = min(itertools.permutations(range(n)), key=lambda p: sum(cost[i][p[i]] for i in range(n)))
        assert sum(cost[i][got[i]] for i in range(n)) == pytest.approx(sum(cost[i][best[i]] for i in range(n)))


@pytest.mark.process
def test_the_command_writes_a_file_that_simulate_runs(cli: Cli, tmp_path: Path) -> None:
    out = tmp_path / "grid9.toml"
    made = cli("scenario", "--shape", "grid", "--robots", "9", "--spacing", "20", "--seed", "5",
               "--limits", "5", "1", "--range", "80", "--duration", "30", "--out", str(out))  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert load_scenario(out).run.duration == 30.0
    ran = cli("simulate", str(out), "--json")
    assert ran.returncode == 0, ran.stderr
    bad = cli("scenario", "--shape", "grid", "--robots", "9", "--spacing", "20", "--scatter", "10", "10",
              "--out", str(tmp_path / "x.toml"))  # fmt: skip
    assert bad.returncode == 2 and "too small" in bad.stderr and bad.stderr.count("\n") == 1
    apart = cli("scenario", "--shape", "column", "--robots", "4", "--spacing", "20", "--range", "25",
                "--scatter", "300", "300", "--out", str(tmp_path / "apart.toml"))  # fmt: skip
    assert apart.returncode == 0 and "note: F1, F2, F3 start with no chain of neighbours within 25 m" in apart.stdout
    unheard = cli("scenario", "--shape", "column", "--robots", "4", "--spacing", "20", "--range", "19.5",
                  "--out", str(tmp_path / "unheard.toml"))  # fmt: skip
    assert unheard.returncode == 2 and unheard.stderr.count("\n") == 1, unheard.stderr
    assert "--range" in unheard.stderr and "the slot of F1 with no chain of slots" in unheard.stderr
    small = tmp_path / "small.toml"
    made = cli("scenario", "--shape", "column", "--robots", "3", "--spacing", "1", "--body", "0.15", "0.1", "0.05",
               "--tolerance", "0.05", "--limits", "0.5", "2", "--lead-speed", "0.2", "--out", str(small))  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert load_scenario(small).body.D == 0.15 and "--body 0.15 0.1 0.05" in small.read_text().splitlines()[1]
    flat = cli("scenario", "--shape", "column", "--robots", "3", "--spacing", "20", "--body", "0", "1", "0.3",
               "--out", str(tmp_path / "y.toml"))  # fmt: skip
    assert flat.returncode == 2 and "--body" in flat.stderr and flat.stderr.count("\n") == 1
    parked = cli("scenario", "--shape", "wedge", "--robots", "5", "--spacing", "15", "--lead-speed", "0",
                 "--out", str(tmp_path / "p.toml"))  # fmt: skip
    assert parked.returncode == 2 and parked.stderr.startswith("formation: error: --limits")
    turn = tmp_path / "turn.toml"
    made = cli("scenario", "--shape", "wedge", "--robots", "5", "--spacing", "15", "--lead-turn", "0.05",
               "--out", str(turn))  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert load_scenario(turn).robot("R").velocity == (2.5, 0.05) and "--lead-turn 0.05" in turn.read_text()
    for value, problem in (("0.1", "above v_max = 5 m/s"), ("1.5", "above omega_max = 1 rad/s"), ("nan", "finite")):
        bad = cli("scenario", "--shape", "wedge", "--robots", "7", "--spacing", "15", "--lead-turn", value,
                  "--out", str(tmp_path / "z.toml"))  # fmt: skip
        assert bad.returncode == 2 and bad.stderr.startswith("formation: error: --lead-turn") and problem in bad.stderr
        assert bad.stderr.count("\n") == 1


def test_a_spacing_that_makes_neighbours_unsafe_is_refused_naming_the_spacing() -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_toml(FleetSpec("wedge", 5, 7.9))
    message = str(info.value)
    assert message.startswith("--spacing") and "7.9 m apart" in message and "2(D + d) = 8 m" in message


@pytest.mark.parametrize("shape", SHAPES)
def test_the_default_start_box_of_a_tight_shape_grows_to_hold_its_starts(shape: str) -> None:
    # Eleven followers 8.5 m apart: the slots' extent plus two spacings is too small a box for starts 9 m apart.
    spec = FleetSpec(shape, 12, 8.5, seed=2)
    sc = scenario_from_text(scenario_toml(spec), "generated", shape)
    for a, b in itertools.combinations(sc.robots, 2):
        assert math.dist(a.pose[:2], b.pose[:2]) > sc.body.unsafe_distance
    with pytest.raises(ScenarioError) as info:  # a box the user gave is never changed
        scenario_toml(FleetSpec(shape, 12, 8.5, scatter=(30.0, 30.0)))
    assert str(info.value).startswith("--scatter") and "too small" in str(info.value)


def test_robots_with_no_chain_of_neighbours_in_range_to_the_leader_are_named() -> None:
    # The column: F1 31.6 m from R, F2 52.2 m from R and 20.6 m from F1.
    def unlinked(reach: float) -> list[str]:
        return out_of_reach(load_scenario(bundled("column"), [f"channel.range={reach}"]))

    assert unlinked(math.inf) == [] and unlinked(32.0) == []  # F2 hears R through F1
    assert unlinked(31.0) == ["F1", "F2"]
    assert unlinked(25.0) == ["F1", "F2"]  # F1-F2 in range, but neither reaches R


def test_a_fleet_of_small_robots_is_written_to_its_own_scale_and_forms() -> None:
    # Bodies of 0.15 m, slots 1.2 m apart, 0.2 m/s: the file keeps its body and tolerance.
    from formation.protocol.body import Body

    spec = FleetSpec("wedge", 5, 1.2, seed=1, v_max=0.5, omega_max=2.0, lead_speed=0.2, duration=200.0,
                     body=Body(0.15, 0.1, 0.05), tolerance=0.05)  # fmt: skip
    assert "--body 0.15 0.1 0.05 --tolerance 0.05" in spec.command
    sc = scenario_from_text(scenario_toml(spec), "generated", "small")
    assert (sc.body, sc.run.tolerance) == (Body(0.15, 0.1, 0.05), 0.05)
    doc = simulate(sc).summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]


SIXTEENTH = 1.0 / 16.0
"""Bodies of D + d = 0.25 m: a sixteenth of the paper's."""


def _scaled(spec: FleetSpec, f: float) -> FleetSpec:
    """The same fleet f times the size: every length and speed times f, the rates unchanged."""
    import dataclasses

    from formation.protocol.body import Body

    body = Body(spec.body.D * f, spec.body.d * f, spec.body.delta * f)
    return dataclasses.replace(
        spec, spacing=spec.spacing * f, lead_speed=spec.lead_speed * f, v_max=(spec.v_max or 5.0) * f,
        range=spec.range * f, body=body, tolerance=spec.tolerance * f,
    )  # fmt: skip


def test_the_generator_writes_the_margins_in_proportion_to_the_body_and_the_same_starts_scaled() -> None:
    spec = FleetSpec("grid", 9, 12.0, seed=4, v_max=5.0, range=60.0)
    big = scenario_from_text(scenario_toml(spec), "generated", "big")
    small = scenario_from_text(scenario_toml(_scaled(spec, SIXTEENTH)), "generated", "small")
    assert small.body.scale == SIXTEENTH
    pairs = [
        (big.supervisor.release_margin, small.supervisor.release_margin),
        (big.supervisor.approach, small.supervisor.approach),
        (big.safety.margin, small.safety.margin),
        (big.progress.step, small.progress.step),
        (big.progress.release, small.progress.release),
        (big.park.heading_within, small.park.heading_within),
    ]
    assert pairs[1][0] == 10.0 and pairs[2][0] == 0.3  # the paper's robots keep the figures they had
    for large, little in pairs:
        assert little == pytest.approx(large * SIXTEENTH, rel=1e-12)
    # The start margin scales too, so the draws are the same: every start is the big fleet's, scaled.
    for a, b in zip(big.robots, small.robots, strict=True):
        assert b.pose[:2] == pytest.approx((a.pose[0] * SIXTEENTH, a.pose[1] * SIXTEENTH), abs=1e-4)  # 4 decimals
        assert b.pose[2] == a.pose[2] and b.offset == pytest.approx((a.offset[0] * SIXTEENTH, a.offset[1] * SIXTEENTH))


def test_a_small_fleet_forms_untouched_with_margins_in_proportion_and_held_apart_with_the_paper_robots_ones() -> None:
    # `bench/generated.py --turning --scale 0.0625` seed 10: two 0.19 m robots 0.75 m apart, the lead at 0.05 m/s
    # turning at -0.067 rad/s. In proportion to its body it forms with no safety intervention. With the big robots'
    # margins (1 m of progress, a 0.3 m safety margin...) the safety layer holds the pair apart again and again and
    # F1 gets stuck (before 2026-12-23, when the guard still steered the reference, F1 ended 1.0 m off its slot).
    from formation.protocol.body import Body

    spec = FleetSpec("circle", 2, 0.7451358270953822, seed=10, v_max=0.09913039733756368, omega_max=1.96965540121851,
                     lead_speed=0.050267280510750655, assign="random", body=Body(0.1875, 0.0625, 0.01875),
                     tolerance=0.03125, lead_turn=-0.0668)  # fmt: skip
    text = scenario_toml(spec)
    scaled = simulate(scenario_from_text(text, "generated", "small"))
    doc = scaled.summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]
    assert not [e for e in scaled.events if e.kind in ("safety", "stuck")]
    paper = ["supervisor.release_margin=0.5", "safety.margin=0.3", "progress.step=1", "progress.release=10",
             "gains.park.heading_within=0.5", "supervisor.approach=10"]  # fmt: skip
    unscaled = simulate(scenario_from_text(text, "generated", "small", paper))
    assert unscaled.summary()["contacts"] == 0
    kinds = [e.kind for e in unscaled.events]
    assert kinds.count("safety") > 10 and "stuck" in kinds, kinds


def test_the_printed_command_writes_the_same_scenario_to_the_last_digit(tmp_path: Path) -> None:
    import dataclasses
    import shlex

    from formation.deploy.cli import main

    # Drawn values, as the benches draw them: six significant digits would write a different fleet.
    spec = FleetSpec(
        "grid", 10, 12.443213456789, None, 5127, v_max=9.867891234567, omega_max=0.50673512345, lead_speed=3.7464512345,
        range=61.23456789012, duration=600.0, assign="random", lead_turn=0.012345678912,
    )  # fmt: skip
    out = tmp_path / "again.toml"
    assert main(["scenario", *shlex.split(spec.command), "--out", str(out)]) == 0
    assert out.read_text() == scenario_toml(dataclasses.replace(spec, name="again"))


def test_given_slots_print_a_command_that_writes_the_same_scenario(tmp_path: Path) -> None:
    import dataclasses
    import shlex

    from formation.deploy.cli import main

    spec = FleetSpec(
        GIVEN_SLOTS, 4, 13.123456789, None, 7, offsets=((10.123456789, 15.0), (-10.0, 15.5), (14.25, -8.0)),
        lead_turn=0.0123456789,
    )  # fmt: skip
    assert spec.slot_offsets == [(10.123456789, 15.0), (-10.0, 15.5), (14.25, -8.0)]  # in the order given
    out = tmp_path / "again.toml"
    assert main(["scenario", *shlex.split(spec.command), "--out", str(out)]) == 0
    assert out.read_text() == scenario_toml(dataclasses.replace(spec, name="again"))


def test_a_formation_with_a_slot_ahead_of_the_leader_forms() -> None:
    # A kite: two slots behind, one ahead and to the right, which no shape has (VSS: |r| + l = 6 > 0).
    spec = FleetSpec(GIVEN_SLOTS, 4, 12.0, None, 3, offsets=((10.0, 15.0), (-10.0, 15.0), (14.0, -8.0)), duration=150.0)
    sc = scenario_from_text(scenario_toml(spec), "generated", "kite")
    assert [f.offset for f in sc.followers] == [(10.0, 15.0), (-10.0, 15.0), (14.0, -8.0)]
    doc = simulate(sc).summary()
    assert doc["contacts"] == 0 and doc["converged"], doc["robots"]


@pytest.mark.parametrize(
    ("words", "flag", "problem"),
    [
        (["--shape", "wedge", "--slot", "1", "20", "--robots", "2", "--spacing", "9"], "--shape", "not both"),
        (["--robots", "3", "--spacing", "9"], "--shape", "give a --shape or the slots one by one (--slot R L)\n"),
        (["--shape", "wedge", "--spacing", "9"], "--robots", "is needed"),
        (["--slot", "10", "15", "--robots", "3"], "--robots", "1 slots make 2 robots"),
        (["--slot", "10", "15", "--slot", "12", "16"], "--slot", "within 2(D + d)"),
        (["--slot", "10", "15", "--slot", "-10", "15", "--range", "15"], "--range", "no chain of slots"),
        (["--slot", "nan", "15"], "--slot", "must be finite"),
        (["--slot", "0", "0"], "--slot", "on the leader"),
        (["--slot", "10", "15", "--slot", "10", "15"], "--slot", "given twice"),
        (["--slot", "10", "15", "--range", "nan"], "--range", "must be > 0"),
        (["--shape", "wedge", "--spacing", "9", "--robots", "3", "--seed", "-1"], "--seed", "must be >= 0, got -1"),
        (["--shape", "wedge", "--spacing", "inf", "--robots", "3"], "--spacing", "must be finite and > 0, got inf"),
        (["--shape", "wedge", "--spacing", "9", "--robots", "3", "--limits", "0", "1"], "--limits", "V > 0 and W > 0"),
        (["--shape", "wedge", "--spacing", "9", "--robots", "3", "--dt", "0"], "--dt", "must be finite and > 0"),
        (["--shape", "wedge", "--spacing", "9", "--robots", "3", "--duration", "inf"], "--duration", "finite and > 0"),
    ],
)
def test_bad_slot_options_say_one_line_naming_the_option(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], words: list[str], flag: str, problem: str
) -> None:
    from formation.deploy.cli import main

    assert main(["scenario", *words, "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"formation: error: {flag}") and problem in err, err
    assert not (tmp_path / "x.toml").exists()
