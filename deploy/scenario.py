"""Scenario files: TOML in, one validated frozen `Scenario` out, or one `ScenarioError` line.

The schema is documented in README.md ("Scenario files"). Unknown keys are errors, so a typo in a
gain never silently falls back to a default.
"""

from __future__ import annotations

import copy
import itertools
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from formation.agents.agent import CONTROLLERS, DEFAULT_MAX_AGE, AgentConfig, heading_settling_rate
from formation.agents.geometry import fastest_slot, slot_point
from formation.agents.laws import FlGains, LLGains, OrientationGains, ParkGains, VssGains
from formation.agents.progress import ProgressParams
from formation.agents.safety import SafetyParams
from formation.agents.supervisor import SupervisorParams
from formation.protocol.body import Body, Limits
from formation.protocol.errors import ScenarioError
from formation.protocol.keys import ID_PATTERN, ID_RULE
from formation.protocol.spatial import pairs_within, unlinked
from formation.protocol.tables import Table, describe_value, parse_value
from formation.protocol.wire import MAX_COORD
from formation.world.faults import Fault, fault_table, parse_plan
from formation.world.model import ChannelParams, Perturbation, WorldConfig, WorldParams

SCENARIO_DIR = "scenarios"
RULES = ("extended", "paper")
"""`supervisor.rules`: "paper" turns every extension of the supervisor off (docs/reactive.md)."""
# Defaults come from the dataclasses themselves, so each default lives in one place.
_SUPERVISOR, _VSS, _ORIENTATION, _LL, _FL = SupervisorParams(), VssGains(), OrientationGains(), LLGains(), FlGains()
_PARK = ParkGains()
_PERTURBATION, _CHANNEL, _SAFETY, _PROGRESS = Perturbation(robot=""), ChannelParams(), SafetyParams(), ProgressParams()


def bundled(name: str) -> Path:
    """Path of a scenario shipped with the package, e.g. bundled('column')."""
    return Path(str(resources.files("formation.deploy").joinpath(SCENARIO_DIR, f"{name}.toml")))


def bundled_names() -> list[str]:
    """The scenarios shipped with the package, by name."""
    folder = resources.files("formation.deploy").joinpath(SCENARIO_DIR)
    return sorted(entry.name.removesuffix(".toml") for entry in folder.iterdir() if entry.name.endswith(".toml"))


@dataclass(frozen=True, slots=True)
class RunParams:
    duration: float
    dt: float
    seed: int
    tolerance: float = 0.5

    @property
    def ticks(self) -> int:
        return round(self.duration / self.dt)


@dataclass(frozen=True, slots=True)
class RobotSpec:
    id: str
    role: str
    priority: int
    pose: tuple[float, float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    offset: tuple[float, float] = (0.0, 0.0)
    controller: str = "vss"


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    source: str
    run: RunParams
    supervisor: SupervisorParams
    vss: VssGains
    orientation: OrientationGains
    ll: LLGains
    fl: FlGains
    park: ParkGains
    limits: Limits
    safety: SafetyParams
    progress: ProgressParams
    max_age: float
    channel: ChannelParams
    robots: tuple[RobotSpec, ...]
    document: dict[str, Any]
    faults: tuple[Fault, ...] = ()
    flagged: int = 0
    """How many of the faults, the last ones, came from --fault flags rather than the file."""

    @property
    def flag_faults(self) -> tuple[Fault, ...]:
        """The faults given by --fault: the last `flagged` ones of the plan."""
        return self.faults[len(self.faults) - self.flagged :]

    @property
    def process_faults(self) -> tuple[Fault, ...]:
        """The faults the launcher carries out on the processes (crash, freeze, restart, ...)."""
        return tuple(f for f in self.faults if not f.is_channel)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    @property
    def leader(self) -> RobotSpec:
        return next(r for r in self.robots if r.role == "leader")

    @property
    def offsets(self) -> dict[str, tuple[float, float]]:
        return {r.id: r.offset for r in self.followers}

    @property
    def priorities(self) -> dict[str, int]:
        return {r.id: r.priority for r in self.robots}

    @property
    def followers(self) -> tuple[RobotSpec, ...]:
        return tuple(r for r in self.robots if r.role == "follower")

    def robot(self, rid: str) -> RobotSpec:
        for r in self.robots:
            if r.id == rid:
                return r
        raise ScenarioError(self.source, "robots", f"no robot with id {rid!r}")

    def agent_config(self, rid: str) -> AgentConfig:
        spec = self.robot(rid)
        return AgentConfig(
            id=spec.id,
            priority=spec.priority,
            role=spec.role,
            offset=spec.offset,
            controller=spec.controller,
            dt=self.run.dt,
            lead_velocity=self.leader.velocity,
            vss=self.vss,
            orientation=self.orientation,
            ll=self.ll,
            fl=self.fl,
            supervisor=self.supervisor,
            limits=self.limits,
            safety=self.safety,
            progress=self.progress,
            park=self.park,
            tolerance=self.run.tolerance,
            max_age=self.max_age,
        )

    @property
    def body(self) -> Body:
        return self.supervisor.body

    def world_params(self) -> WorldParams:
        return WorldParams(self.ids, self.run.dt, self.channel, self.body, tuple(r.priority for r in self.robots))

    def world_config(self) -> WorldConfig:
        """Everything the world needs: its parameters, the start poses, the length of the run and its seed."""
        return WorldConfig(self.world_params(), tuple(r.pose for r in self.robots), self.run.ticks, self.run.seed)


# ---------------------------------------------------------------------------------------------
# Reading and overriding


ARRAYS_OF_TABLES = ("robots", "faults", "channel.perturbation")
"""The keys whose entries an override addresses by id or robot: it can edit an entry, not make one."""


def apply_override(doc: dict[str, Any], source: str, assignment: str) -> None:
    """Apply KEY=VALUE to the raw document; list tables are addressed by id or robot (robots.F1.offset)."""
    if "=" not in assignment:
        raise ScenarioError(source, assignment, "--set needs KEY=VALUE")
    dotted, text = assignment.split("=", 1)
    parts = dotted.strip().split(".")
    if not all(parts):
        raise ScenarioError(source, dotted, "empty part in dotted key")
    node: Any = doc
    for depth, part in enumerate(parts[:-1]):
        key = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            match = [item for item in node if isinstance(item, dict) and part in (item.get("id"), item.get("robot"))]
            if not match:
                raise ScenarioError(source, key, f"no entry with id {part!r}")
            node = match[0]
        elif isinstance(node, dict):
            if part not in node and key in ARRAYS_OF_TABLES and depth + 2 < len(parts):
                missing = f"no entry with id {parts[depth + 1]!r} (the scenario has no [[{key}]])"
                raise ScenarioError(source, key, missing)
            node = node.setdefault(part, {})
        else:
            raise ScenarioError(source, key, "is not a table")
    if not isinstance(node, dict):
        raise ScenarioError(source, dotted, "cannot set a key inside a list")
    node[parts[-1]] = parse_value(text.strip())


def load_scenario(
    path: str | Path, overrides: Sequence[str] = (), controller: str | None = None, faults: Sequence[str] = ()
) -> Scenario:
    """Read, override and validate a scenario file. Raises ScenarioError with file, key and problem."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(source, "<file>", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "<file>", f"cannot read: {exc}") from None
    return scenario_from_text(text, source, Path(path).stem, overrides, controller, faults)


def scenario_from_text(
    text: str,
    source: str,
    name: str,
    overrides: Sequence[str] = (),
    controller: str | None = None,
    faults: Sequence[str] = (),
    check_formation: bool = True,
) -> Scenario:
    """Parse, override and validate scenario TOML text (a file's, or the copy attached to a log). A log's copy
    is read with `check_formation=False`: a run recorded before that rule existed stays readable."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "<toml>", f"invalid TOML: {exc}") from None
    for assignment in overrides:
        apply_override(doc, source, assignment)
    if faults:
        if not isinstance(doc.setdefault("faults", []), list):
            raise ScenarioError(source, "faults", "must be an array of tables")
        doc["faults"].extend(fault_table(spec) for spec in faults)
    if controller is not None:
        if controller not in CONTROLLERS:
            raise ScenarioError(source, "--controller", f"must be one of {', '.join(CONTROLLERS)}")
        for robot in doc.get("robots", []):
            if isinstance(robot, dict) and robot.get("role") == "follower":
                robot["controller"] = controller
    return scenario_from_document(doc, source, name, check_formation, tuple(faults))


# ---------------------------------------------------------------------------------------------
# Validation


def _pair(values: tuple[float, ...]) -> tuple[float, float]:
    return values[0], values[1]


def _triple(values: tuple[float, ...]) -> tuple[float, float, float]:
    return values[0], values[1], values[2]


def _with_finish(table: Table, build: Callable[[Table], Any]) -> Any:
    result = build(table)
    table.finish()
    return result


LIMIT_KEYS = ("v_max", "omega_max", "a_max", "alpha_max")
"""[limits]: the motors' bounds (m/s, rad/s, m/s^2, rad/s^2), each inf (unbounded) by default."""
PAPER_RULES = {"lookahead": 0.0, "min_dwell": 0.0, "release_margin": 0.0}
"""With `rules = "paper"`: no lookahead entry, no minimum dwell, no release margin, and the orientation
exit at the entry angle ("until aligned"): the supervisor of Section 4.2 alone."""


def _supervisor(t: Table, body: Body) -> SupervisorParams:
    own = _SUPERVISOR.scaled(body.scale)  # the defaults' distances are the paper's robots', in proportion
    rules = t.string("rules", RULES[0], choices=RULES)
    if rules == "paper":
        for name in (*PAPER_RULES, "orientation_exit_deg", "approach", "slot_tracking"):
            if t.has(name):
                raise t.fail(name, "cannot be set with rules = 'paper' (which turns every extension off)")
    enter = t.number(
        "orientation_enter_deg", math.degrees(_SUPERVISOR.orientation_enter), low=0.0, high=180.0, strict_low=True
    )
    exit_default = enter if rules == "paper" else math.degrees(_SUPERVISOR.orientation_exit)
    exit_ = t.number("orientation_exit_deg", exit_default, low=0.0, high=180.0)
    if exit_ > enter:
        raise t.fail("orientation_exit_deg", f"must be <= orientation_enter_deg ({enter:g}), got {exit_:g}")
    extended = {
        "lookahead": own.lookahead,
        "min_dwell": own.min_dwell,
        "release_margin": own.release_margin,
    }
    defaults = PAPER_RULES if rules == "paper" else extended
    params = SupervisorParams(
        body=body,
        orientation_enter=math.radians(enter),
        orientation_exit=math.radians(exit_),
        release_margin=t.number("release_margin", defaults["release_margin"], low=0.0),
        lookahead=t.number("lookahead", defaults["lookahead"], low=0.0),
        min_dwell=t.number("min_dwell", defaults["min_dwell"], low=0.0),
        approach=t.number("approach", own.approach, low=0.0, strict_low=True, finite=False),
        slot_tracking=t.boolean("slot_tracking", rules != "paper"),
    )
    t.finish()
    return params


def scenario_from_document(
    doc: dict[str, Any], source: str, name: str, check_formation: bool = True, flagged: Sequence[str] = ()
) -> Scenario:
    """The validated scenario of a parsed document; `flagged`: the --fault specs its last faults came from."""
    top = Table(source, "", doc)
    run_t = top.table("run")
    run = RunParams(
        duration=run_t.number("duration", low=0.0, strict_low=True),
        dt=run_t.number("dt", low=0.0, strict_low=True),
        seed=run_t.integer("seed", 0, low=0),
        tolerance=run_t.number("tolerance", 0.5, low=0.0, strict_low=True),
    )
    name = run_t.string("name", name)
    if run.dt > run.duration:
        raise run_t.fail("dt", f"must not exceed run.duration ({run.duration:g}), got {run.dt:g}")
    run_t.finish()

    body_t = top.table("body")
    body = Body(
        D=body_t.number("D", low=0.0, strict_low=True),
        d=body_t.number("d", low=0.0),
        delta=body_t.number("delta", low=0.0),
    )
    body_t.finish()
    sup_t = top.table("supervisor")
    supervisor = _supervisor(sup_t, body)
    safety_t = top.table("safety")
    paper = sup_t.data.get("rules") == "paper"
    if paper and safety_t.has("enabled"):
        raise safety_t.fail("enabled", "cannot be set with supervisor.rules = 'paper' (which turns it off)")
    safety = SafetyParams(
        enabled=safety_t.boolean("enabled", not paper),
        margin=safety_t.number("margin", _SAFETY.scaled(body.scale).margin, low=0.0),
    )
    safety_t.finish()
    progress_t = top.table("progress")
    if paper and progress_t.has("stuck_time"):
        raise progress_t.fail("stuck_time", "cannot be set with supervisor.rules = 'paper' (which turns it off)")
    own_progress = _PROGRESS.scaled(body.scale)
    progress = ProgressParams(
        stuck_time=progress_t.number(
            "stuck_time", math.inf if paper else own_progress.stuck_time, low=0.0, strict_low=True, finite=False
        ),
        step=progress_t.number("step", own_progress.step, low=0.0, strict_low=True),
        release=progress_t.number("release", own_progress.release, low=0.0),
    )
    progress_t.finish()

    gains = top.table("gains")
    vss = _with_finish(
        gains.table("vss"),
        lambda t: VssGains(
            K=_pair(t.vector("K", 2, _VSS.K, low=0.0)),
            Q=_pair(t.vector("Q", 2, _VSS.Q, low=0.0)),
            epsilon=t.number("epsilon", _VSS.epsilon, low=0.0, strict_low=True),
        ),
    )
    orientation = _with_finish(
        gains.table("orientation"),
        lambda t: OrientationGains(
            lam=t.number("lambda", _ORIENTATION.lam, low=0.0),
            eta1=t.number("eta1", _ORIENTATION.eta1, low=0.0),
            eta2=t.number("eta2", _ORIENTATION.eta2, low=0.0),
            epsilon=t.number("epsilon", _ORIENTATION.epsilon, low=0.0, strict_low=True),
        ),
    )
    ll = _with_finish(
        gains.table("ll"),
        lambda t: LLGains(
            H=_pair(t.vector("H", 2, _LL.H, low=0.0)),
            Lambda=_pair(t.vector("Lambda", 2, _LL.Lambda, low=0.0)),
            epsilon=t.number("epsilon", _LL.epsilon, low=0.0, strict_low=True),
            singular_sin=t.number("singular_sin", _LL.singular_sin, low=0.0, high=1.0, strict_low=True),
            singular_damping=t.number("singular_damping", _LL.singular_damping, low=0.0, strict_low=True),
        ),
    )
    fl = _with_finish(
        gains.table("fl"),
        lambda t: FlGains(
            k=_pair(t.vector("k", 2, _FL.k, low=0.0)),
            k_theta=t.number("k_theta", _FL.k_theta, low=0.0),
            k_ll=_pair(t.vector("k_ll", 2, _FL.k_ll, low=0.0)),
        ),
    )
    park = _with_finish(
        gains.table("park"),
        lambda t: ParkGains(
            gamma=t.number("gamma", _PARK.gamma, low=0.0, strict_low=True),
            k=t.number("k", _PARK.k, low=0.0, strict_low=True),
            h=t.number("h", _PARK.h, low=0.0, strict_low=True),
            heading_within=t.number("heading_within", _PARK.scaled(body.scale).heading_within, low=0.0, finite=False),
        ),
    )
    gains.finish()

    limits_t = top.table("limits")
    limits = Limits(*(limits_t.number(name, math.inf, low=0.0, strict_low=True, finite=False) for name in LIMIT_KEYS))
    limits_t.finish()

    robots = _robots(top, source)
    _within_wire(robots, run.duration, source)
    _no_overlap(robots, body, source)
    if check_formation:
        _formation_is_safe(robots, body, source)
    _within_limits(robots, limits, source)
    if check_formation:  # after the lead speed's own check: without a turn every slot moves at the lead speed
        _slots_within_limits(robots, limits, source)
    _sampled_loops_converge(run.dt, vss, orientation, ll, fl, park, source)
    ids = {r.id for r in robots}

    chan = top.table("channel")
    comm_range = chan.number("range", math.inf, low=0.0, strict_low=True, finite=False)
    if check_formation:
        _formation_in_range(robots, comm_range, source)
    max_age = chan.number("max_age", DEFAULT_MAX_AGE, low=0.0, strict_low=True, finite=False)
    delay = chan.number("delay", _CHANNEL.delay, low=0.0)
    loss = chan.number("loss", _CHANNEL.loss, low=0.0, high=1.0)
    noise = chan.table("noise")
    own_sigma = _triple(noise.vector("own", 3, (0.0, 0.0, 0.0), low=0.0))
    neighbour_sigma = _triple(noise.vector("neighbour", 3, (0.0, 0.0, 0.0), low=0.0))
    noise.finish()
    perturbations = []
    raw_perturbations = chan.raw("perturbation", [])
    if not isinstance(raw_perturbations, list):
        raise chan.fail("perturbation", f"must be an array of tables, got {describe_value(raw_perturbations)}")
    for index, entry in enumerate(raw_perturbations):
        t = Table(source, f"channel.perturbation[{index}]", entry)
        robot = t.string("robot")
        if robot not in ids:
            raise t.fail("robot", f"no robot with id {robot!r}")
        perturbations.append(
            Perturbation(
                robot=robot,
                amplitude=_triple(t.vector("amplitude", 3, _PERTURBATION.amplitude)),
                omega=t.number("omega", _PERTURBATION.omega),
                phase=t.number("phase", _PERTURBATION.phase),
            )
        )
        t.finish()
    chan.finish()

    # A log's copy is read without the run-end rule too: a run recorded before it stays readable.
    ending = (run.dt, run.ticks) if check_formation else None
    faults = parse_plan(top.raw("faults", []), source, ids, flagged=flagged, run=ending)
    top.finish()
    channel_faults = tuple(f for f in faults if f.is_channel)
    channel = ChannelParams(comm_range, own_sigma, neighbour_sigma, tuple(perturbations), delay, loss, channel_faults)
    scenario = Scenario(
        name=name,
        source=source,
        run=run,
        supervisor=supervisor,
        vss=vss,
        orientation=orientation,
        ll=ll,
        fl=fl,
        park=park,
        limits=limits,
        safety=safety,
        progress=progress,
        max_age=max_age,
        channel=channel,
        robots=robots,
        document=copy.deepcopy(doc),
        faults=faults,
        flagged=len(flagged),
    )
    if check_formation:
        _sampled_headings_settle(scenario, source)
    return scenario


def _robots(top: Table, source: str) -> tuple[RobotSpec, ...]:
    raw = top.raw("robots", required=True)
    if not isinstance(raw, list) or not raw:
        raise top.fail("robots", f"must be a non-empty array of tables, got {describe_value(raw)}")
    robots: list[RobotSpec] = []
    seen_ids: dict[str, int] = {}
    seen_priorities: dict[int, str] = {}
    for index, entry in enumerate(raw):
        label = entry.get("id") if isinstance(entry, dict) and isinstance(entry.get("id"), str) else index
        t = Table(source, f"robots[{label}]", entry)
        rid = t.string("id")
        if not ID_PATTERN.fullmatch(rid):
            raise t.fail("id", f"must be {ID_RULE}, got {rid!r}")
        if rid in seen_ids:
            raise t.fail("id", f"duplicate id {rid!r} (also robots[{seen_ids[rid]}])")
        seen_ids[rid] = index
        role = t.string("role", choices=("leader", "follower"))
        priority = t.integer("priority", low=0)
        if priority in seen_priorities:
            raise t.fail("priority", f"duplicate priority {priority} (also robot {seen_priorities[priority]!r})")
        seen_priorities[priority] = rid
        pose = _triple(t.vector("pose", 3))
        if role == "leader":
            if t.has("offset"):
                raise t.fail("offset", "only followers have an offset")
            if t.has("controller"):
                raise t.fail("controller", "only followers have a controller")
            robots.append(RobotSpec(rid, role, priority, pose, velocity=_pair(t.vector("velocity", 2))))
        else:
            if t.has("velocity"):
                raise t.fail("velocity", "only the leader has a velocity")
            r, l = _pair(t.vector("offset", 2))
            controller = t.string("controller", "vss", choices=CONTROLLERS)
            if r == 0.0 and l == 0.0:
                raise t.fail("offset", "r = l = 0 puts the follower on the reference: not a formation")
            if controller == "fl" and l == 0.0:
                raise t.fail("offset", "l = 0 with controller 'fl': feedback-linearization VR tracking needs l != 0")
            if controller == "vss" and abs(r) + l <= 0.0:
                raise t.fail("offset", f"|r| + l = {abs(r) + l:g}: sliding-mode VR tracking needs |r| + l > 0")
            robots.append(RobotSpec(rid, role, priority, pose, offset=(r, l), controller=controller))
        t.finish()
    leaders = [r for r in robots if r.role == "leader"]
    if len(leaders) != 1:
        raise top.fail("robots", f"needs exactly one robot with role = 'leader', found {len(leaders)}")
    lowest = min(robots, key=lambda r: r.priority)
    if lowest.role != "leader":
        raise ScenarioError(
            source,
            f"robots[{leaders[0].id}].priority",
            f"the leader must have the highest priority (lowest number); {lowest.id!r} has {lowest.priority}",
        )
    return tuple(robots)


def _within_wire(robots: Sequence[RobotSpec], duration: float, source: str) -> None:
    """Every position the run can reach must fit the wire format (protocol.wire.MAX_COORD), or the robots drop
    every observation as invalid: the farthest start, plus the farthest slot, plus how far the leader gets (its
    line, or its circle's diameter on a turn)."""
    leader = next(r for r in robots if r.role == "leader")
    start = max(abs(c) for r in robots for c in r.pose[:2])
    slot = max((math.hypot(*r.offset) for r in robots if r.role == "follower"), default=0.0)
    v, omega = leader.velocity
    path = abs(v) * duration if omega == 0.0 else min(abs(v) * duration, 2.0 * abs(v) / abs(omega))  # on a circle
    reach = start + slot + path
    if reach > MAX_COORD:
        raise ScenarioError(
            source, "robots",
            f"the run reaches {reach:.3g} m from the origin (farthest start {start:.3g} m, slot {slot:.3g} m, the "
            f"leader's path {reach - start - slot:.3g} m), beyond the {MAX_COORD:g} m every message can carry",
        )  # fmt: skip


def _no_overlap(robots: Sequence[RobotSpec], body: Body, source: str) -> None:
    """Bodies that start inside each other are not a situation any law can resolve."""
    for a, b in itertools.combinations(robots, 2):
        rho = math.dist(a.pose[:2], b.pose[:2])
        if body.contact(rho):
            raise ScenarioError(
                source,
                f"robots[{b.id}].pose",
                f"starts {rho:.3f} m from {a.id}: the bodies overlap (closer than 2D = {body.contact_distance:g} m)",
            )


def closest_unsafe_slots(offsets: Sequence[tuple[float, float]], body: Body) -> tuple[int, int, float] | None:
    """The closest pair (i, j, distance) of slots within 2(D + d), indices into `offsets` (the leader's is (0, 0)):
    a pair unsafe by (9) in formation, which the reactive modes would hold apart for ever. None if there is none."""
    points = [slot_point(0.0, 0.0, 1.0, 0.0, r, l) for r, l in offsets]
    unsafe = [(math.dist(points[i], points[j]), i, j) for i, j in pairs_within(points, body.unsafe_distance)]
    if not unsafe:
        return None
    rho, i, j = min(unsafe)
    return i, j, rho


def unheard_slot(offsets: Sequence[tuple[float, float]], comm_range: float, leader: int) -> tuple[int, float] | None:
    """Of the slots that no chain of slots within the range joins to the leader's, the one nearest a joined slot
    (index into `offsets`, in which the leader's is (0, 0) at `leader`) and that distance; None if every slot is
    joined. A robot on that slot would hear nobody, and a robot that hears nobody holds: the formation could
    never be held."""
    if not math.isfinite(comm_range):
        return None
    points = [slot_point(0.0, 0.0, 1.0, 0.0, r, l) for r, l in offsets]
    lost = unlinked(points, comm_range, leader)
    if not lost:
        return None
    unjoined = set(lost)
    joined = [p for i, p in enumerate(points) if i not in unjoined]
    return min(((i, min(math.dist(points[i], p) for p in joined)) for i in lost), key=lambda item: (item[1], item[0]))


def _formation_in_range(robots: Sequence[RobotSpec], comm_range: float, source: str) -> None:
    leader = next(i for i, r in enumerate(robots) if r.role == "leader")
    found = unheard_slot([r.offset for r in robots], comm_range, leader)
    if found is not None:
        raise ScenarioError(source, "channel.range", unheard_problem(comm_range, robots[found[0]].id, found[1]))


def unheard_problem(comm_range: float, robot: str, gap: float) -> str:
    """What a range that leaves `robot`'s slot unjoined (`unheard_slot`) is told, by the loader and the generator."""
    return (
        f"{comm_range:g} m leaves the slot of {robot} with no chain of slots within range to the leader's (the nearest "
        f"joined slot is {gap:.4g} m away): a formation in which a robot hears nobody can never be held"
    )


def _formation_is_safe(robots: Sequence[RobotSpec], body: Body, source: str) -> None:
    """A formation with a pair of slots unsafe by (9) could never settle."""
    pair = closest_unsafe_slots([r.offset for r in robots], body)  # the leader's offset is (0, 0)
    if pair is not None:
        a, b, rho = robots[pair[0]], robots[pair[1]], pair[2]
        moved, other = (b, a) if b.role == "follower" else (a, b)
        where = other.id if other.role == "leader" else f"{other.id}'s"
        raise ScenarioError(
            source, f"robots[{moved.id}].offset", f"puts its slot {rho:.3f} m from {where}, within "
            f"2(D + d) = {body.unsafe_distance:g} m: a pair unsafe in formation can never settle",
        )  # fmt: skip


def _within_limits(robots: Sequence[RobotSpec], limits: Limits, source: str) -> None:
    """The reference keeps the lead velocity, so the motors must allow it; a follower must be able to match it."""
    leader = next(r for r in robots if r.role == "leader")
    v, omega = leader.velocity
    if abs(v) > limits.v_max:
        raise ScenarioError(
            source, "limits.v_max", f"{limits.v_max:g} m/s is below the lead speed {abs(v):g} m/s of {leader.id}: "
            "the reference keeps its velocity, and no follower could keep up",
        )  # fmt: skip
    if abs(omega) > limits.omega_max:
        raise ScenarioError(
            source, "limits.omega_max", f"{limits.omega_max:g} rad/s is below the lead turn rate {abs(omega):g} rad/s"
        )


def _slots_within_limits(robots: Sequence[RobotSpec], limits: Limits, source: str) -> None:
    """A follower must be able to keep up with its slot (`fastest_slot`)."""
    leader = next(r for r in robots if r.role == "leader")
    followers = [r for r in robots if r.role == "follower"]
    if not followers:  # a leader alone has no slot to keep up with
        return
    k, speed = fastest_slot([r.offset for r in followers], leader.velocity)
    if speed > limits.v_max:
        turn = leader.velocity[1]
        raise ScenarioError(
            source, f"robots[{followers[k].id}].offset", f"puts its slot where it moves at {speed:.3g} m/s on the lead "
            f"turn ({turn:g} rad/s), above limits.v_max = {limits.v_max:g} m/s: it could never keep its slot",
        )  # fmt: skip


def _sampled_headings_settle(scenario: Scenario, source: str) -> None:
    """VR tracking leaves the heading error to its zero dynamics, which settle at `heading_settling_rate` (u / det on
    a straight lead at u, det = |r| + l for VSS, l for FL): an FL slot ahead (l < 0) turns the robot round, and like
    every other loop the sampled factor 1 - rate dt must stay below 1 (docs/derivations.md, "Time step"). A slot
    near the line det = 0 needs a short dt. A slot that stands still is parked, not VR-tracked."""
    dt = scenario.run.dt
    for robot in scenario.followers:
        r, l = robot.offset
        if robot.controller == "fl" and l < 0.0:
            # FL's zero dynamics de/dt = -v_r sin(e) / l grow for a slot ahead: the robot turns round (either way).
            raise ScenarioError(
                source, f"robots[{robot.id}].offset", f"l = {l:g} with controller 'fl': feedback-linearization VR "
                "tracking of a slot ahead of the reference turns the robot round (its heading error grows as "
                "-v_r sin(e) / l); use 'vss'",
            )  # fmt: skip
        cfg = scenario.agent_config(robot.id)
        if cfg.parked:
            continue
        rate = heading_settling_rate(cfg)
        if rate * dt >= 1.0:
            name = "l" if robot.controller == "fl" else "|r| + l"
            det = l if robot.controller == "fl" else abs(r) + l
            raise ScenarioError(
                source, f"robots[{robot.id}].offset", f"{name} = {det:.4g} m is too small for dt = {dt:g} s: VR "
                f"tracking turns the heading to the slot's at {rate:.3g} /s, which the sampled loop overshoots every "
                f"tick; use dt < {1.0 / rate:.3g} s",
            )  # fmt: skip


def _sampled_loops_converge(
    dt: float, vss: VssGains, orientation: OrientationGains, ll: LLGains, fl: FlGains, park: ParkGains, source: str
) -> None:
    """Each law is first order inside its boundary layer, with slope k: the sampled loop's factor 1 - k dt must
    stay in (0, 1), or the discrete loop overshoots its surface every tick (docs/derivations.md, "Time step")."""
    slopes = {
        "gains.vss": max(vss.K[i] + vss.Q[i] / vss.epsilon for i in range(2)),
        "gains.orientation": orientation.eta2 + orientation.eta1 / orientation.epsilon,
        "gains.ll": max(ll.Lambda[i] + ll.H[i] / ll.epsilon for i in range(2)),
        "gains.fl": max(*fl.k, fl.k_theta, *fl.k_ll),
        "gains.park": max(park.gamma, park.k, park.gamma * math.sqrt(park.h)),
    }
    for key, slope in slopes.items():
        if slope * dt >= 1.0:
            raise ScenarioError(
                source, "run.dt", f"{dt:g} s is too long for {key} (slope {slope:.3g} /s): the sampled loop overshoots "
                f"its sliding surface every tick; use dt < {1.0 / slope:.3g} s",
            )  # fmt: skip
