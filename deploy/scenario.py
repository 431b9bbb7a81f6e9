"""Scenario files: TOML in, one validated frozen `Scenario` out, or one `ScenarioError` line.

The schema is documented in README.md ("Scenario files"). Unknown keys are errors, so a typo in a
gain never silently falls back to a default.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from agents.agent import CONTROLLERS, DEFAULT_MAX_AGE, AgentConfig
from agents.laws import FlGains, LLGains, OrientationGains, VssGains
from agents.supervisor import SupervisorParams
from analysis.metrics import MetricParams
from protocol.errors import ScenarioError
from world.faults import KIND_KEYS, KINDS, NEEDS_ROBOT, Fault
from world.model import ChannelParams, Perturbation, WorldParams

ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
SCENARIO_DIR = "scenarios"
# Defaults come from the dataclasses themselves, so each default lives in one place.
_SUPERVISOR, _VSS, _ORIENTATION, _LL, _FL = SupervisorParams(), VssGains(), OrientationGains(), LLGains(), FlGains()
_PERTURBATION, _CHANNEL = Perturbation(robot=""), ChannelParams()


def bundled(name: str) -> Path:
    """Path of a scenario shipped with the package, e.g. bundled('column')."""
    return Path(str(resources.files("deploy").joinpath(SCENARIO_DIR, f"{name}.toml")))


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
    v_max: float
    omega_max: float
    max_age: float
    channel: ChannelParams
    robots: tuple[RobotSpec, ...]
    document: dict[str, Any]
    faults: tuple[Fault, ...] = ()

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
            v_max=self.v_max,
            omega_max=self.omega_max,
            max_age=self.max_age,
        )

    @property
    def metric_params(self) -> MetricParams:
        return MetricParams(self.supervisor.D, self.supervisor.d, self.run.tolerance)

    def world_params(self) -> WorldParams:
        limits = self.metric_params
        return WorldParams(self.ids, self.run.dt, self.channel, limits.contact_distance, limits.unsafe_distance)


# ---------------------------------------------------------------------------------------------
# Reading and overriding


def parse_value(text: str) -> Any:
    """A --set value: any TOML value (number, bool, array, quoted string), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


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
) -> Scenario:
    """Parse, override and validate scenario TOML text (a file's, or the copy attached to a log)."""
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
    return scenario_from_document(doc, source, name)


# ---------------------------------------------------------------------------------------------
# Validation


class _Table:
    """Typed access to one TOML table that remembers which keys were read, to reject unknown ones."""

    def __init__(self, source: str, prefix: str, data: Any) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(source, prefix, f"must be a table, got {_kind(data)}")
        self.source, self.prefix, self.data = source, prefix, data
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, problem: str) -> ScenarioError:
        return ScenarioError(self.source, self.key(name), problem)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = None, required: bool = False) -> Any:
        self.used.add(name)
        if name not in self.data:
            if required:
                raise self.fail(name, "is required")
            return default
        return self.data[name]

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        low: float | None = None,
        high: float | None = None,
        strict_low: bool = False,
        finite: bool = True,
    ) -> float:
        value = self.raw(name, default, required=default is None)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"must be a number, got {_kind(value)}")
        return _check_number(self, name, float(value), low, high, strict_low, finite)

    def integer(self, name: str, default: int | None = None, *, low: int | None = None) -> int:
        value = self.raw(name, default, required=default is None)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"must be an integer, got {_kind(value)}")
        if low is not None and value < low:
            raise self.fail(name, f"must be >= {low}, got {value}")
        return value

    def string(self, name: str, default: str | None = None, choices: Iterable[str] | None = None) -> str:
        value = self.raw(name, default, required=default is None)
        if not isinstance(value, str):
            raise self.fail(name, f"must be a string, got {_kind(value)}")
        if choices is not None and value not in tuple(choices):
            raise self.fail(name, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
        return value

    def vector(
        self,
        name: str,
        size: int,
        default: Sequence[float] | None = None,
        *,
        low: float | None = None,
        finite: bool = True,
    ) -> tuple[float, ...]:
        value = self.raw(name, None if default is None else list(default), required=default is None)
        if not isinstance(value, list) or len(value) != size:
            raise self.fail(name, f"must be an array of {size} numbers, got {_kind(value)}")
        out = []
        for index, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise self.fail(name, f"element {index} must be a number, got {_kind(item)}")
            out.append(_check_number(self, name, float(item), low, None, False, finite))
        return tuple(out)

    def table(self, name: str) -> _Table:
        return _Table(self.source, self.key(name), self.raw(name, {}))

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


def _check_number(
    table: _Table, name: str, value: float, low: float | None, high: float | None, strict_low: bool, finite: bool
) -> float:
    if math.isnan(value) or (finite and math.isinf(value)):
        raise table.fail(name, f"must be finite, got {value}")
    if low is not None and (value <= low if strict_low else value < low):
        raise table.fail(name, f"must be {'>' if strict_low else '>='} {low:g}, got {value:g}")
    if high is not None and value > high:
        raise table.fail(name, f"must be <= {high:g}, got {value:g}")
    return value


def _kind(value: Any) -> str:
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, list):
        return f"array of {len(value)}"
    if isinstance(value, dict):
        return "table"
    return f"{type(value).__name__} {value!r}"


def _pair(values: tuple[float, ...]) -> tuple[float, float]:
    return values[0], values[1]


def _triple(values: tuple[float, ...]) -> tuple[float, float, float]:
    return values[0], values[1], values[2]


def _with_finish(table: _Table, build: Callable[[_Table], Any]) -> Any:
    result = build(table)
    table.finish()
    return result


def scenario_from_document(doc: dict[str, Any], source: str, name: str) -> Scenario:
    top = _Table(source, "", doc)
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

    body = top.table("body")
    D = body.number("D", low=0.0, strict_low=True)
    d = body.number("d", low=0.0)
    delta = body.number("delta", low=0.0)
    body.finish()

    sup_t = top.table("supervisor")
    enter = sup_t.number(
        "orientation_enter_deg", math.degrees(_SUPERVISOR.orientation_enter), low=0.0, high=180.0, strict_low=True
    )
    exit_ = sup_t.number("orientation_exit_deg", math.degrees(_SUPERVISOR.orientation_exit), low=0.0, high=180.0)
    if exit_ > enter:
        raise sup_t.fail("orientation_exit_deg", f"must be <= orientation_enter_deg ({enter:g}), got {exit_:g}")
    supervisor = SupervisorParams(
        D=D,
        d=d,
        delta=delta,
        orientation_enter=math.radians(enter),
        orientation_exit=math.radians(exit_),
        release_margin=sup_t.number("release_margin", _SUPERVISOR.release_margin, low=0.0),
        lookahead=sup_t.number("lookahead", _SUPERVISOR.lookahead, low=0.0),
        min_dwell=sup_t.number("min_dwell", _SUPERVISOR.min_dwell, low=0.0),
    )
    sup_t.finish()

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
    gains.finish()

    limits = top.table("limits")
    v_max = limits.number("v_max", math.inf, low=0.0, strict_low=True, finite=False)
    omega_max = limits.number("omega_max", math.inf, low=0.0, strict_low=True, finite=False)
    limits.finish()

    robots = _robots(top, source)
    ids = {r.id for r in robots}

    chan = top.table("channel")
    comm_range = chan.number("range", math.inf, low=0.0, strict_low=True, finite=False)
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
        raise chan.fail("perturbation", f"must be an array of tables, got {_kind(raw_perturbations)}")
    for index, entry in enumerate(raw_perturbations):
        t = _Table(source, f"channel.perturbation[{index}]", entry)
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

    faults = _faults(top, source, ids)
    top.finish()
    channel_faults = tuple(f for f in faults if f.is_channel)
    channel = ChannelParams(comm_range, own_sigma, neighbour_sigma, tuple(perturbations), delay, loss, channel_faults)
    return Scenario(
        name=name,
        source=source,
        run=run,
        supervisor=supervisor,
        vss=vss,
        orientation=orientation,
        ll=ll,
        fl=fl,
        v_max=v_max,
        omega_max=omega_max,
        max_age=max_age,
        channel=channel,
        robots=robots,
        document=copy.deepcopy(doc),
        faults=faults,
    )


def fault_table(spec: str, source: str = "--fault") -> dict[str, Any]:
    """`KIND key=value ...` (the --fault syntax) as the [[faults]] table it stands for."""
    words = spec.split()
    if not words:
        raise ScenarioError(source, "kind", "empty fault; expected 'KIND key=value ...'")
    table: dict[str, Any] = {"kind": words[0]}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or not key:
            raise ScenarioError(source, f"{words[0]}.{word}", "expected key=value")
        table[key] = parse_value(value)
    return table


def _faults(top: _Table, source: str, ids: set[str]) -> tuple[Fault, ...]:
    raw = top.raw("faults", [])
    if not isinstance(raw, list):
        raise top.fail("faults", f"must be an array of tables, got {_kind(raw)}")
    faults = []
    for index, entry in enumerate(raw):
        t = _Table(source, f"faults[{index}]", entry)
        kind = t.string("kind", choices=KINDS)
        at = t.number("at", 0.0, low=0.0)
        until = t.number("until", math.inf, low=0.0, finite=False)
        if until <= at:
            raise t.fail("until", f"must be later than at ({at:g}), got {until:g}")
        robot = t.string("robot", "")
        if robot and robot not in ids:
            raise t.fail("robot", f"no robot with id {robot!r}")
        if kind in NEEDS_ROBOT and not robot:
            raise t.fail("robot", f"a {kind} fault needs the robot it acts on")
        link = None
        if t.has("link"):
            text = t.string("link")
            ends = tuple(e for e in ids if text.startswith(e + "-") and text[len(e) + 1 :] in ids)
            if len(ends) != 1:
                raise t.fail("link", f"must be 'A-B' with two robot ids, got {text!r}")
            link = (ends[0], text[len(ends[0]) + 1 :])
        values: dict[str, Any] = {}
        allowed = KIND_KEYS[kind]
        for key in t.data:
            if key not in ("kind", "at", "until", "robot", "link") and key not in allowed:
                raise t.fail(key, f"is not a key of a {kind} fault (its keys: {', '.join(allowed) or 'none'})")
        if "p" in allowed:
            values["p"] = t.number("p", low=0.0, high=1.0)
        if kind == "latency":
            values["delay"] = t.number("delay", 0.0, low=0.0)
            values["jitter"] = t.number("jitter", 0.0, low=0.0)
        if kind == "range":
            values["range"] = t.number("range", low=0.0)
        if kind == "noise":
            sigma = t.raw("sigma", required=True)
            if isinstance(sigma, str):
                t.data["sigma"] = sigma = [parse_value(v) for v in sigma.split(",")]
            if isinstance(sigma, int | float) and not isinstance(sigma, bool):
                t.data["sigma"] = [sigma, sigma, 0.0]
            values["sigma"] = _triple(t.vector("sigma", 3, low=0.0))
        if kind == "partition":
            groups = t.raw("groups", required=True)
            if isinstance(groups, str):
                groups = [g.split(",") for g in groups.split("|")]
            if not isinstance(groups, list) or not all(isinstance(g, list) for g in groups):
                raise t.fail("groups", "must be an array of arrays of robot ids (or 'A,B|C' on the command line)")
            for group in groups:
                for rid in group:
                    if rid not in ids:
                        raise t.fail("groups", f"no robot with id {rid!r}")
            values["groups"] = tuple(tuple(g) for g in groups)
        if kind == "freeze":
            values["hold"] = t.number("for", low=0.0, strict_low=True)
        if kind == "world-loss":
            values["hold"] = t.number("for", 0.0, low=0.0)
        t.finish()
        faults.append(Fault(kind, at, until, robot, link, **values))
    return tuple(faults)


def _robots(top: _Table, source: str) -> tuple[RobotSpec, ...]:
    raw = top.raw("robots", required=True)
    if not isinstance(raw, list) or not raw:
        raise top.fail("robots", f"must be a non-empty array of tables, got {_kind(raw)}")
    robots: list[RobotSpec] = []
    seen_ids: dict[str, int] = {}
    seen_priorities: dict[int, str] = {}
    for index, entry in enumerate(raw):
        label = entry.get("id") if isinstance(entry, dict) and isinstance(entry.get("id"), str) else index
        t = _Table(source, f"robots[{label}]", entry)
        rid = t.string("id")
        if not ID_PATTERN.match(rid):
            raise t.fail("id", f"must be 1-32 characters of A-Z, a-z, 0-9, _ or -, got {rid!r}")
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
