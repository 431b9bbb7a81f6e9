"""Scenario files: the bundled ones load, bad ones give one line naming file, key and problem."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from formation.deploy.scenario import bundled, bundled_names, load_scenario, scenario_from_text
from formation.protocol.body import Body
from formation.protocol.errors import ScenarioError
from formation.world.faults import fault_table
from tests.conftest import Cli

COLUMN = bundled("column").read_text()


@pytest.mark.parametrize("name", bundled_names())
def test_bundled_scenarios_load(name: str) -> None:
    sc = load_scenario(bundled(name))
    assert sc.leader.priority == min(r.priority for r in sc.robots)


def test_paper_parameters() -> None:
    sc = load_scenario(bundled("column"))
    assert sc.body == Body(D=3.0, d=1.0, delta=0.3)
    assert sc.vss.K == (0.5, 0.5) and sc.vss.Q == (0.01, 0.01) and sc.vss.epsilon == 0.01
    assert (sc.orientation.lam, sc.orientation.eta1, sc.orientation.eta2) == (0.01, 0.005, 0.05)
    assert sc.ll.H == (0.1, 0.1) and sc.ll.Lambda == (0.6, 0.6)
    assert sc.robot("F2").offset == (0.0, 15.0) and sc.robot("F1").pose == (70.0, -10.0, 0.0)
    assert sc.run.ticks == 20000
    line = load_scenario(bundled("line"))
    assert line.robot("F1").offset == (10.0, 0.0) and line.robot("F2").offset == (-10.0, 0.0)


def test_overrides_address_robots_by_id() -> None:
    sc = load_scenario(
        bundled("column"), ["run.duration=300", "robots.F1.pose=[1, 2, 3]", "gains.vss.K=[1.0, 2.0]"], "fl"
    )
    assert sc.run.duration == 300.0
    assert sc.robot("F1").pose == (1.0, 2.0, 3.0)
    assert sc.vss.K == (1.0, 2.0)
    assert {r.controller for r in sc.followers} == {"fl"}


BAD = [
    ("[body]\nD = -3.0", None, "body.D", "must be > 0"),
    ('[body]\nD = "three"', None, "body.D", "must be a number"),
    ("[body]\nwidth = 2.0", None, "body.width", "unknown key"),
    ("[run]\ndt = 0.0", None, "run.dt", "must be > 0"),
    ("[run]\nseed = 1.5", None, "run.seed", "must be an integer"),
    ("[gains.vss]\nK = [0.5]", None, "gains.vss.K", "array of 2"),
    ("[gains.vss]\nepsilon = nan", None, "gains.vss.epsilon", "finite"),
    ("[gains.foo]\nx = 1", None, "gains.foo", "unknown key"),
    # The column's slots: F2 15 m behind R, F1 15 m behind F2.
    ("[channel]\nrange = 14.9", None, "channel.range", "leaves the slot of F2 with no chain of slots"),
]


def write_case(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def patched(section_text: str) -> str:
    """The column scenario with one section's keys replaced or extended."""
    header = section_text.split("\n", 1)[0]
    if header in COLUMN:
        before, after = COLUMN.split(header, 1)
        rest = after.split("\n[", 1)
        body = section_text.split("\n", 1)[1]
        key = body.split("=")[0].strip()
        kept = "\n".join(line for line in rest[0].splitlines() if line.split("=")[0].strip() != key)
        return before + header + "\n" + body + kept + "\n[" + rest[1]
    return section_text + "\n" + COLUMN


@pytest.mark.parametrize(("text", "_", "key", "problem"), BAD)
def test_bad_values_name_the_key(tmp_path: Path, text: str, _: None, key: str, problem: str) -> None:
    path = write_case(tmp_path, patched(text))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.key == key
    assert problem in info.value.problem
    assert str(path) in str(info.value)


ROBOT_CASES = [
    (('id = "F2"', 'id = "F1"'), "robots[F1].id", "duplicate id"),
    (("priority = 2", "priority = 1"), "robots[F2].priority", "duplicate priority"),
    (("offset = [0.0, 15.0]", "offset = [0.0, 0.0]"), "robots[F2].offset", "r = l = 0"),
    (
        ('offset = [0.0, 15.0]\ncontroller = "vss"', 'offset = [10.0, 0.0]\ncontroller = "fl"'),
        "robots[F2].offset",
        "l = 0 with controller 'fl'",
    ),
    (
        ('offset = [0.0, 15.0]\ncontroller = "vss"', 'offset = [10.0, -12.0]\ncontroller = "fl"'),
        "robots[F2].offset",
        "l = -12 with controller 'fl'",
    ),
    (
        ("offset = [0.0, 15.0]", "offset = [10.0, -9.99]"),  # 2.5 m/s x 0.01 s against |r| + l = 0.01 m
        "robots[F2].offset",
        "|r| + l = 0.01 m is too small for dt = 0.01 s",
    ),
    (('role = "leader"', 'role = "boss"'), "robots[R].role", "must be one of"),
    (("velocity = [2.5, 0.0]", "velocity = [2.5, 0.0]\noffset = [1.0, 1.0]"), "robots[R].offset", "only followers"),
    (("pose = [50.0, -15.0, 0.0]", "pose = [50.0, -15.0]"), "robots[F2].pose", "array of 3"),
    (("priority = 0", "priority = 5"), "robots[R].priority", "highest priority"),
    (
        ('controller = "vss"\n\n[[robots]]\nid = "F2"', 'controller = "pid"\n\n[[robots]]\nid = "F2"'),
        "robots[F1].controller",
        "must be one of",
    ),
]


@pytest.mark.parametrize(("edit", "key", "problem"), ROBOT_CASES)
def test_bad_robots_name_the_key(tmp_path: Path, edit: tuple[str, str], key: str, problem: str) -> None:
    old, new = edit
    assert old in COLUMN
    path = write_case(tmp_path, COLUMN.replace(old, new, 1) if old != 'id = "F2"' else _rename_last(old, new))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert (info.value.key, problem in info.value.problem) == (key, True), str(info.value)


def _rename_last(old: str, new: str) -> str:
    head, _, tail = COLUMN.rpartition(old)
    return head + new + tail


def test_bad_override_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"run\.duration: must be a number"):
        load_scenario(bundled("column"), ["run.duration=abc"])
    with pytest.raises(ScenarioError, match=r"robots\.F9: no entry with id"):
        load_scenario(bundled("column"), ["robots.F9.pose=[0,0,0]"])
    # An entry of an array the file lacks is not made up: said so, not "must be an array of tables, got table".
    with pytest.raises(ScenarioError, match=r"channel\.perturbation: no entry with id 'F1' \(the scenario has no "):
        load_scenario(bundled("column"), ["channel.perturbation.F1.amplitude=[0.5,0.5,0]"])
    with pytest.raises(ScenarioError, match="invalid TOML"):
        load_scenario(write_case(tmp_path, "[run\nduration = 1"))
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path / "missing.toml")


@pytest.mark.process
def test_cli_prints_one_line_and_exits_2(tmp_path: Path, cli: Cli) -> None:
    path = write_case(tmp_path, patched("[body]\nD = -3.0"))
    proc = cli("simulate", str(path), timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and "body.D" in lines[0] and "must be > 0" in lines[0]
    assert "Traceback" not in proc.stderr


def test_omitted_sections_take_the_dataclass_defaults(tmp_path: Path) -> None:
    from formation.agents.laws import FlGains, LLGains, OrientationGains, VssGains
    from formation.agents.supervisor import SupervisorParams

    text = COLUMN.split("[gains.vss]")[0] + "[[robots]]" + COLUMN.split("[[robots]]", 1)[1]
    sc = load_scenario(write_case(tmp_path, text))
    assert (sc.vss, sc.orientation, sc.ll, sc.fl) == (VssGains(), OrientationGains(), LLGains(), FlGains())
    assert sc.supervisor == SupervisorParams(body=Body(D=3.0, d=1.0, delta=0.3))


def test_the_default_margins_follow_the_body_and_given_ones_stay(tmp_path: Path) -> None:
    import math

    from formation.agents.laws import ParkGains
    from formation.agents.progress import ProgressParams
    from formation.agents.safety import SafetyParams
    from formation.agents.supervisor import SupervisorParams

    path = write_case(tmp_path, COLUMN)
    big = load_scenario(path)
    assert big.safety == SafetyParams() and big.progress == ProgressParams() and big.park == ParkGains()
    small = load_scenario(path, ["body.D=0.15", "body.d=0.1", "body.delta=0.05"])  # D + d: a sixteenth
    paper = SupervisorParams()
    assert small.supervisor.release_margin == paper.release_margin / 16 and math.isinf(small.supervisor.approach)
    assert small.safety.margin == SafetyParams().margin / 16
    assert (small.progress.step, small.progress.release) == (1.0 / 16, 10.0 / 16)
    assert small.park.heading_within == ParkGains().heading_within / 16
    assert small.run.tolerance == big.run.tolerance  # the user's criterion, not a margin: never scaled
    given = load_scenario(
        path, ["body.D=0.15", "body.d=0.1", "safety.margin=0.3", "progress.step=2", "supervisor.approach=5"]
    )
    assert (given.safety.margin, given.progress.step, given.supervisor.approach) == (0.3, 2.0, 5.0)
    assert given.supervisor.release_margin == paper.release_margin / 16


def test_fault_tables_and_the_fault_flag_give_the_same_plan(tmp_path: Path) -> None:
    path = tmp_path / "faults.toml"
    path.write_text(
        COLUMN
        + """
[[faults]]
kind = "latency"
delay = 0.1
jitter = 0.01
at = 5.0
until = 9.0

[[faults]]
kind = "partition"
groups = [["R", "F1"], ["F2"]]

[[faults]]
kind = "crash"
robot = "F1"
at = 50.0
"""
    )
    from_file = load_scenario(path).faults
    from_flags = load_scenario(
        bundled("column"),
        faults=["latency delay=0.1 jitter=0.01 at=5 until=9", "partition groups=R,F1|F2", "crash robot=F1 at=50"],
    ).faults
    assert from_file == from_flags
    sc = load_scenario(path)
    assert [f.kind for f in sc.channel.faults] == ["latency", "partition"]
    assert [f.kind for f in sc.process_faults] == ["crash"]
    assert load_scenario(bundled("column"), faults=["loss p=0.2 link=F1-F2"]).faults[0].link == ("F1", "F2")


@pytest.mark.parametrize(
    ("spec", "key", "problem"),
    [
        ("teleport", "teleport.kind", "must be one of"),
        ("loss p=1.5", "loss.p", "must be <= 1"),
        ("loss", "loss.p", "is required"),
        ("latency delay=0.1 p=0.2", "latency.p", "is not a key of a latency fault"),
        ("crash at=3", "crash.robot", "needs the robot"),
        ("crash robot=F9", "crash.robot", "no robot with id 'F9'"),
        ("loss p=0.1 link=F1+F2", "loss.link", "must be 'A-B'"),
        ("loss p=0.1 at=5 until=4", "loss.until", "must be later than at"),
        ("freeze robot=F1", "freeze.for", "is required"),
        ("loss p", "loss.p", "expected key=value"),
    ],
)
def test_bad_faults_name_the_key(tmp_path: Path, spec: str, key: str, problem: str) -> None:
    """Given by flag, a fault is named by the flag; written in the file, by its place there."""
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), faults=["loss p=0.1", spec])
    assert (info.value.source, info.value.key) == ("--fault", key) and problem in info.value.problem
    if spec == "loss p":
        return  # not a table: only the flag's syntax has this problem
    written = tmp_path / "faulty.toml"
    table = "\n".join(f"{k} = {json.dumps(v)}" for k, v in fault_table(spec).items())
    written.write_text(bundled("column").read_text() + f'\n[[faults]]\nkind = "loss"\np = 0.1\n\n[[faults]]\n{table}\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(written, faults=["loss p=0.2"])
    assert (info.value.source, info.value.key) == (str(written), "faults[1]." + key.split(".", 1)[1])
    assert problem in info.value.problem


def test_robots_that_start_overlapping_are_rejected_with_the_pair_and_distance() -> None:
    # F1 5.9 m from R, under 2D = 6 m.
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["robots.F1.pose=[94.1, 0.0, 0.0]"])
    assert info.value.key == "robots[F1].pose"
    assert "5.900 m from R" in info.value.problem and "2D = 6 m" in info.value.problem
    # At exactly 2D the bodies touch but do not overlap: accepted.
    load_scenario(bundled("column"), ["robots.F1.pose=[94.0, 0.0, 0.0]"])


def test_paper_rules_turn_every_extension_off_and_refuse_to_mix() -> None:
    sup = load_scenario(bundled("column"), ["supervisor.rules=paper"]).supervisor
    assert (sup.lookahead, sup.min_dwell, sup.release_margin) == (0.0, 0.0, 0.0)
    assert sup.orientation_exit == sup.orientation_enter
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["supervisor.rules=paper", "supervisor.lookahead=1.0"])
    assert info.value.key == "supervisor.lookahead" and "rules = 'paper'" in info.value.problem


def test_motors_slower_than_the_lead_speed_are_rejected() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["limits.v_max=2.0"])
    assert info.value.key == "limits.v_max" and "below the lead speed 2.5" in info.value.problem
    assert load_scenario(bundled("column"), ["limits.v_max=2.5"]).limits.v_max == 2.5


def test_a_slot_that_moves_faster_than_the_motors_on_the_lead_turn_is_rejected() -> None:
    # F1's slot is 30 m behind R: on a turn at omega it moves at hypot(2.5, 30 omega), 3.08 m/s at 0.06 rad/s.
    turn = ["limits.v_max=3.0", "limits.omega_max=1.0"]
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), [*turn, "robots.R.velocity=[2.5, 0.06]"])
    assert info.value.key == "robots[F1].offset" and "3.08 m/s on the lead turn" in info.value.problem
    assert load_scenario(bundled("column"), [*turn, "robots.R.velocity=[2.5, -0.05]"]).limits.v_max == 3.0
    # A log's own copy of its scenario is read without the formation rules, as before them.
    text = bundled("column").read_text().replace("velocity = [2.5, 0.0]", "velocity = [2.5, 0.06]")
    text += "\n[limits]\nv_max = 3.0\nomega_max = 1.0\n"
    assert scenario_from_text(text, "log", "column", check_formation=False).limits.v_max == 3.0


def test_the_heading_and_range_rules_are_formation_rules_that_a_log_is_read_without() -> None:
    column = bundled("column").read_text()
    ahead_fl = column.replace('offset = [0.0, 15.0]\ncontroller = "vss"', 'offset = [10.0, -12.0]\ncontroller = "fl"')
    near_singular = column.replace("offset = [0.0, 15.0]", "offset = [10.0, -9.99]")
    short_range = column + "\n[channel]\nrange = 14.9\n"
    for text, key in (
        (ahead_fl, "robots[F2].offset"),
        (near_singular, "robots[F2].offset"),
        (short_range, "channel.range"),
    ):
        with pytest.raises(ScenarioError) as info:
            scenario_from_text(text, "file", "column")
        assert info.value.key == key
        assert len(scenario_from_text(text, "log", "column", check_formation=False).robots) == 3


def test_the_tick_rule_takes_the_rate_on_a_lead_turn_from_the_law() -> None:
    # Inside the turn F2's slot moves at 0.08 m/s, which over l = 0.04 m would pass at dt = 0.05 s (factor 0.1);
    # the law's own rate there is 50 /s (factor 2.5). At dt = 0.01 s (factor 0.5) it is accepted.
    turning = ["robots.F2.offset=[-12.0, 0.04]", "robots.F2.controller=fl", "robots.R.velocity=[2.0, 0.16]"]
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), [*turning, "run.dt=0.05"])
    assert info.value.key == "robots[F2].offset" and "at 50 /s" in info.value.problem, info.value.problem
    assert load_scenario(bundled("column"), turning).followers[1].offset == (-12.0, 0.04)


def test_slot_tracking_is_on_by_default_and_off_with_the_paper_rules() -> None:
    assert load_scenario(bundled("column")).supervisor.slot_tracking
    assert not load_scenario(bundled("column"), ["supervisor.slot_tracking=false"]).supervisor.slot_tracking
    assert not load_scenario(bundled("column"), ["supervisor.rules=paper"]).supervisor.slot_tracking
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["supervisor.rules=paper", "supervisor.slot_tracking=true"])
    assert info.value.key == "supervisor.slot_tracking"


def test_park_gains_are_read_and_their_sampled_loop_checked() -> None:
    assert load_scenario(bundled("column"), ["gains.park.k=3.0"]).park.k == 3.0
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["gains.park.k=150"])
    assert info.value.key == "run.dt" and "gains.park" in info.value.problem
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["gains.park.gamma=0"])
    assert info.value.key == "gains.park.gamma"


def test_a_step_too_long_for_a_boundary_layer_loop_is_rejected() -> None:
    # l-l: Lambda + H / epsilon = 0.6 + 0.1 / 0.01 = 10.6 /s, so dt must stay below 1 / 10.6 s.
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["run.dt=0.1"])
    assert info.value.key == "run.dt" and "gains.ll" in info.value.problem
    load_scenario(bundled("column"), ["run.dt=0.09"])


def test_slots_unsafe_in_formation_are_rejected_with_the_pair_and_distance() -> None:
    # The column's slots: F1's (0, 30) is 30 m behind R, F2's (0, 15) 15 m behind R; 22.5 puts F2 7.5 m from F1.
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["robots.F2.offset=[0.0, 22.5]"])
    assert info.value.key == "robots[F2].offset"
    assert "7.500 m from F1's" in info.value.problem and "2(D + d) = 8 m" in info.value.problem
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), ["robots.F2.offset=[4.0, 6.0]"])  # 7.211 m from the leader
    assert info.value.key == "robots[F2].offset" and "7.211 m from R," in info.value.problem
    # Exactly 2(D + d) is unsafe by (9); just beyond it is safe by (8).
    with pytest.raises(ScenarioError):
        load_scenario(bundled("column"), ["robots.F2.offset=[0.0, 8.0]"])
    load_scenario(bundled("column"), ["robots.F2.offset=[0.0, 8.001]"])


@pytest.mark.parametrize(
    ("overrides", "reach"),
    [
        (["robots.F1.offset=[0.0, 2e9]"], "2e+09 m from the origin (farthest start 100 m, slot 2e+09 m"),
        (["robots.R.pose=[999999999.0, 0.0, 0.0]"], "1e+09 m from the origin (farthest start 1e+09 m, slot 30 m"),
        (["robots.R.velocity=[1e7, 0.0]"], "the leader's path 2e+09 m"),
        (["robots.R.velocity=[2.5, 0.5]", "run.duration=1e9"], None),  # it circles, 10 m across: never far
    ],
)
def test_a_run_that_would_leave_what_a_message_can_carry_is_refused(overrides: list[str], reach: str | None) -> None:
    """Past protocol.wire.MAX_COORD every robot would drop every observation as invalid, and the run record nothing."""
    if reach is None:
        assert load_scenario(bundled("column"), overrides).run.duration == 1e9
        return
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), overrides)
    assert info.value.key == "robots" and reach in info.value.problem and "beyond the 1e+09 m" in info.value.problem


@pytest.mark.parametrize(
    ("spec", "refused"), [("crash robot=F1 at=5", True), ("loss p=0.5 at=4.995", True), ("loss p=0.5 at=4.99", False)]
)
def test_a_fault_that_would_act_after_the_run_s_last_tick_is_refused(tmp_path: Path, spec: str, refused: bool) -> None:
    """An option that would do nothing is refused; the last tick of 5 s at dt = 0.01 is at 4.99 s."""
    short = ["run.duration=5"]
    if not refused:
        assert load_scenario(bundled("column"), short, faults=[spec]).faults[0].at == 4.99
        return
    with pytest.raises(ScenarioError) as info:
        load_scenario(bundled("column"), short, faults=[spec])
    assert (info.value.source, info.value.key) == ("--fault", f"{spec.split()[0]}.at")
    assert info.value.problem.endswith("s is after the run's last tick (4.99 s): the fault would never act")
    written = tmp_path / "late.toml"
    table = "\n".join(f"{k} = {json.dumps(v)}" for k, v in fault_table(spec).items())
    written.write_text(bundled("column").read_text() + f"\n[[faults]]\n{table}\n")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.at: .* the fault would never act"):
        load_scenario(written, short)
    text = written.read_text().replace("duration = 200.0", "duration = 5.0")
    assert scenario_from_text(text, "log", "late", check_formation=False).faults  # a log's copy stays readable


def test_the_scenario_knows_which_faults_its_flags_gave(tmp_path: Path) -> None:
    written = tmp_path / "lossy.toml"
    written.write_text(bundled("column").read_text() + '\n[[faults]]\nkind = "loss"\np = 0.1\n')
    sc = load_scenario(written, faults=["latency delay=0.2", "crash robot=F1 at=3"])
    assert [f.kind for f in sc.faults] == ["loss", "latency", "crash"]
    assert [f.kind for f in sc.flag_faults] == ["latency", "crash"] and load_scenario(written).flag_faults == ()
