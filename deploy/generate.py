"""`formation scenario`: a complete, valid scenario for a formation shape, from its size and spacing.

The slots come from the shape and the spacing (the distance between neighbouring slots); the leader R
starts at the origin heading along +x at the lead speed, and the followers start at random points of a
scatter box with random headings, no two closer than 2(D + d) plus a margin. Priorities follow the slots'
distance from the leader: the nearest slot is filled by the robot of highest priority. Which start goes
to which slot is the assignment of least total squared distance (so that no two straight paths cross), or
random with `assign = "random"`.

Slots are VR offsets (r, l): r to the right of the reference, l behind it (docs/derivations.md). A shape's
slots are never ahead of the reference; slots given one by one (`--slot R L`, shape "slots") may be, within
what the laws allow (|r| + l > 0 for sliding-mode VR tracking, l > 0 for feedback linearization).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from formation.agents.geometry import fastest_slot, slot_point
from formation.agents.laws import FlGains, LLGains, OrientationGains, ParkGains, VssGains
from formation.agents.progress import ProgressParams
from formation.agents.safety import SafetyParams
from formation.agents.supervisor import SupervisorParams
from formation.protocol.body import Body
from formation.protocol.errors import ScenarioError
from formation.protocol.spatial import unlinked

if TYPE_CHECKING:
    from formation.deploy.scenario import Scenario

SHAPES = ("column", "line", "wedge", "grid", "circle")
GIVEN_SLOTS = "slots"
"""The shape of a spec whose slots are given one by one (`FleetSpec.offsets`, `--slot R L`)."""
START_MARGIN = 1.0
"""Metres beyond 2(D + d) between any two start positions, for the paper's robots (times `Body.scale`)."""
BOX_ROOM = 2.0
"""Squares of side 2(D + d) + START_MARGIN (times `Body.scale`) per follower that a start box must hold at least."""
START_PAD = 20.0
"""Metres added on every side of a scenario's start and slot positions to make the box of random starts, for the
paper's robots (times `Body.scale`)."""
APPROACH = 10.0
"""A generated fleet's `supervisor.approach` for the paper's robots (times `Body.scale`; the loader's is inf)."""


def slots(shape: str, followers: int, spacing: float) -> list[tuple[float, float]]:
    """The (r, l) offsets of `followers` slots of a shape, nearest to the leader first."""
    if shape not in SHAPES:
        raise ScenarioError("--shape", "shape", f"must be one of {', '.join(SHAPES)}, got {shape!r}")
    if followers < 1:
        raise ScenarioError("--robots", "robots", "needs at least 2 robots (a leader and a follower)")
    out: list[tuple[float, float]] = []
    if shape == "column":
        out = [(0.0, k * spacing) for k in range(1, followers + 1)]
    elif shape == "line":
        out = [((1 if k % 2 else -1) * ((k + 1) // 2) * spacing, 0.0) for k in range(1, followers + 1)]
    elif shape == "wedge":
        # Two arms at 45 degrees behind the leader, neighbouring slots `spacing` apart along each arm.
        step = spacing / math.sqrt(2.0)
        out = [((1 if k % 2 else -1) * ((k + 1) // 2) * step, ((k + 1) // 2) * step) for k in range(1, followers + 1)]
    elif shape == "grid":
        # A square lattice behind the leader, which stands in its front row (in the middle, or left of the
        # middle for an even width); rows fill front to back.
        side = math.ceil(math.sqrt(followers + 1))
        columns = range(-((side - 1) // 2), side // 2 + 1)
        cells = [(c * spacing, row * spacing) for row in range(side + 1) for c in columns if (c, row) != (0, 0)]
        out = sorted(cells, key=lambda c: (c[1], abs(c[0]), c[0]))[:followers]
        out.sort(key=lambda c: (math.hypot(*c), c[1], c[0]))
    elif shape == "circle":
        # A ring through the leader, which is its front point; neighbouring slots `spacing` apart.
        count = followers + 1
        radius = spacing / (2.0 * math.sin(math.pi / count))
        out = [
            (radius * math.sin(2 * math.pi * k / count), radius * (1.0 - math.cos(2 * math.pi * k / count)))
            for k in range(1, count)
        ]
        out.sort(key=lambda c: (math.hypot(*c), c[0]))
    return [(round(r, 6), round(l, 6)) for r, l in out]


def given_slots_valid(offsets: Sequence[tuple[float, float]], robots: int) -> None:
    """Slots given one by one, checked as the options that gave them (the laws' own rules are the loader's)."""
    if not offsets:
        raise ScenarioError("--slot", "R L", "give at least one slot, or a --shape")
    if robots != len(offsets) + 1:
        raise ScenarioError("--robots", "N", f"is {robots}, but {len(offsets)} slots make {len(offsets) + 1} robots")
    for k, (r, l) in enumerate(offsets):
        if not (math.isfinite(r) and math.isfinite(l)):
            raise ScenarioError("--slot", "R L", f"must be finite, got {r:g} {l:g}")
        if r == 0.0 and l == 0.0:
            raise ScenarioError("--slot", "R L", "0 0 puts the follower on the leader: not a formation")
        if (r, l) in offsets[:k]:
            raise ScenarioError("--slot", "R L", f"{r:g} {l:g} is given twice")


def slot_points(offsets: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Where the slots are at t = 0, with the leader at the origin heading +x: (x, y) = (-l, -r)."""
    return [(-l, -r) for r, l in offsets]


def _exact(value: float) -> str:
    """A number as the shortest text that reads back as the same value, so that a printed command reproduces a run."""
    return str(value) if isinstance(value, int) else repr(float(value)).removesuffix(".0")


@dataclass(frozen=True, slots=True)
class FleetSpec:
    shape: str
    robots: int
    spacing: float
    scatter: tuple[float, float] | None = None
    """Width and height (m) of the start box, centred on the slots; None: the slots' extent plus 2 spacings (grown
    in proportion when that is too small to hold the starts)."""
    seed: int = 0
    v_max: float | None = None
    """None: twice the lead speed."""
    omega_max: float = 1.0
    lead_speed: float = 2.5
    range: float = math.inf
    duration: float = 600.0
    dt: float = 0.05
    body: Body = field(default_factory=Body)
    name: str = ""
    assign: str = "nearest"
    """"nearest": starts matched to slots by least total squared distance; "random": as drawn."""
    approach: float | None = None
    """Metres from its slot beyond which a follower approaches it castor first (docs/reactive.md); None: the
    default for the body (APPROACH, 10 m for the paper's robots, in proportion to D + d)."""
    tolerance: float = 0.5
    """Metres from its slot within which a follower counts as converged."""
    lead_turn: float = 0.0
    """The leader's turn rate (rad/s): it drives a circle of radius lead_speed / lead_turn, the formation with it."""
    offsets: tuple[tuple[float, float], ...] = ()
    """With shape GIVEN_SLOTS, the followers' slots (r, l) in priority order; `spacing` only sizes the start box."""

    @property
    def slot_offsets(self) -> list[tuple[float, float]]:
        """The followers' slots, in priority order: the given ones, or the shape's, nearest to the leader first."""
        if self.shape == GIVEN_SLOTS:
            return list(self.offsets)
        return slots(self.shape, self.robots - 1, self.spacing)

    @property
    def description(self) -> str:
        if self.shape == GIVEN_SLOTS:
            return "on slots given one by one"
        return f"in a {self.shape}, {self.spacing:g} m apart"

    @property
    def command(self) -> str:
        """The `formation scenario` options that write this spec (the defaults left out), every number exact."""
        default = FleetSpec(self.shape, self.robots, self.spacing)
        if self.shape == GIVEN_SLOTS:
            words = [f"--slot {_exact(r)} {_exact(l)}" for r, l in self.offsets] + [f"--spacing {_exact(self.spacing)}"]
        else:
            words = [f"--shape {self.shape}", f"--robots {self.robots}", f"--spacing {_exact(self.spacing)}"]
        if self.scatter is not None:
            words.append(f"--scatter {_exact(self.scatter[0])} {_exact(self.scatter[1])}")
        if self.v_max is not None or self.omega_max != default.omega_max:
            v_max = 2.0 * self.lead_speed if self.v_max is None else self.v_max
            words.append(f"--limits {_exact(v_max)} {_exact(self.omega_max)}")
        for flag, value, base in (
            ("--seed", self.seed, default.seed),
            ("--lead-speed", self.lead_speed, default.lead_speed),
            ("--range", self.range, default.range),
            ("--duration", self.duration, default.duration),
            ("--dt", self.dt, default.dt),
        ):
            if value != base:
                words.append(f"{flag} {_exact(value)}")
        if self.assign != default.assign:
            words.append(f"--assign {self.assign}")
        if self.body != default.body:
            words.append(f"--body {_exact(self.body.D)} {_exact(self.body.d)} {_exact(self.body.delta)}")
        if self.tolerance != default.tolerance:
            words.append(f"--tolerance {_exact(self.tolerance)}")
        if self.lead_turn != default.lead_turn:
            words.append(f"--lead-turn {_exact(self.lead_turn)}")
        return " ".join(words)


def start_poses(spec: FleetSpec, offsets: Sequence[tuple[float, float]]) -> list[tuple[float, float, float]]:
    """The followers' start poses: uniform in the scatter box, random headings, apart by 2(D + d) + margin."""
    points = slot_points(offsets)
    xs, ys = [p[0] for p in points] + [0.0], [p[1] for p in points] + [0.0]
    cx, cy = (max(xs) + min(xs)) / 2.0, (max(ys) + min(ys)) / 2.0
    gap = start_gap(spec.body)
    room = BOX_ROOM * len(offsets) * gap * gap
    if spec.scatter is None:
        width, height = max(xs) - min(xs) + 2 * spec.spacing, max(ys) - min(ys) + 2 * spec.spacing
        if width * height < room:
            # A tight shape's own box cannot hold its starts apart: grown, in proportion, to twice the room.
            grow = math.sqrt(2.0 * room / (width * height))
            width, height = width * grow, height * grow
    else:
        width, height = spec.scatter
    if width * height < room:
        raise ScenarioError(
            "--scatter", "W H", f"a {width:g} x {height:g} m box is too small for {len(offsets)} robots {gap:g} m apart"
        )
    import numpy as np  # here: the command line lists the shapes without loading numpy

    rng = np.random.default_rng(np.random.SeedSequence(spec.seed))
    box = (cx - width / 2, cx + width / 2, cy - height / 2, cy + height / 2)
    poses = draw_points(rng, len(offsets), box, [(0.0, 0.0)], gap)
    return [(round(x, 4), round(y, 4), round(th, 4)) for x, y, th in poses]


def draw_points(
    rng: Any, count: int, box: tuple[float, float, float, float], fixed: Sequence[tuple[float, float]], gap: float
) -> list[tuple[float, float, float]]:
    """`count` poses uniform in box = (x0, x1, y0, y1) with uniform headings, each more than `gap` from
    the fixed points and from each other (a point too close is redrawn)."""
    x0, x1, y0, y1 = box
    taken = list(fixed)
    poses = []
    for _ in range(count):
        for _attempt in range(10000):
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            if all(math.dist((x, y), p) > gap for p in taken):
                break
        else:
            raise ScenarioError("--scatter", "W H", f"could not place {count} robots {gap:g} m apart in the box")
        taken.append((x, y))
        poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
    return poses


def start_gap(body: Body) -> float:
    """The least distance between two start positions: 2(D + d) and START_MARGIN in proportion to the body."""
    return body.unsafe_distance + START_MARGIN * body.scale


def start_box(scenario: Scenario, pad: float | None = None) -> tuple[float, float, float, float]:
    """The box of random starts for a scenario: its robots' start positions and its followers' slots at
    t = 0 (offsets from the leader's start pose), with `pad` metres on every side (START_PAD for its body)."""
    pad = START_PAD * scenario.body.scale if pad is None else pad
    x, y, theta = scenario.leader.pose
    c, s = math.cos(theta), math.sin(theta)
    points = [(r.pose[0], r.pose[1]) for r in scenario.robots]
    points += [slot_point(x, y, c, s, *f.offset) for f in scenario.followers]
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    return min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad


def out_of_reach(scenario: Scenario) -> list[str]:
    """The robots that no chain of neighbours within the communication range links to the leader at the start:
    nothing tells them where the reference is, so they hold where they stand until a linked robot comes within
    range. A chain counts however long it is, though a relayed state ages one tick per hop and is used only
    while younger than max_age."""
    robots = scenario.robots
    leader = next(i for i, r in enumerate(robots) if r.role == "leader")
    return [robots[i].id for i in unlinked([r.pose for r in robots], scenario.channel.range, leader)]


def random_starts(
    scenario: Scenario, seed: int, trial: int, box: tuple[float, float, float, float] | None = None
) -> dict[str, tuple[float, float, float]]:
    """Trial `trial`'s random start poses of the followers (the leader keeps its own): uniform in `box`
    (default `start_box`), random headings, no two within 2(D + d) + START_MARGIN (for its body). The same (seed, trial)
    always gives the same poses, on any machine and whichever process draws them."""
    import numpy as np

    rng = np.random.default_rng(np.random.SeedSequence([seed, trial]))
    fixed = [(r.pose[0], r.pose[1]) for r in scenario.robots if r.role == "leader"]
    gap = start_gap(scenario.body)
    poses = draw_points(rng, len(scenario.followers), box or start_box(scenario), fixed, gap)
    return {f.id: pose for f, pose in zip(scenario.followers, poses, strict=True)}


def least_cost_assignment(cost: Sequence[Sequence[float]]) -> list[int]:
    """The column assigned to each row of a square cost matrix, at least total cost (Hungarian method,
    the O(n^3) shortest augmenting path form)."""
    n = len(cost)
    inf = math.inf
    u, v = [0.0] * (n + 1), [0.0] * (n + 1)
    match = [0] * (n + 1)  # match[column] = row, 1-based; 0 = free
    way = [0] * (n + 1)
    for row in range(1, n + 1):
        match[0] = row
        column = 0
        least = [inf] * (n + 1)
        used = [False] * (n + 1)
        while True:
            used[column] = True
            r = match[column]
            delta, nxt = inf, 0
            for j in range(1, n + 1):
                if not used[j]:
                    reduced = cost[r - 1][j - 1] - u[r] - v[j]
                    if reduced < least[j]:
                        least[j], way[j] = reduced, column
                    if least[j] < delta:
                        delta, nxt = least[j], j
            for j in range(n + 1):
                if used[j]:
                    u[match[j]] += delta
                    v[j] -= delta
                else:
                    least[j] -= delta
            column = nxt
            if match[column] == 0:
                break
        while column:
            previous = way[column]
            match[column] = match[previous]
            column = previous
    assigned = [0] * n
    for j in range(1, n + 1):
        assigned[match[j] - 1] = j - 1
    return assigned


def _vector(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v!r}" for v in values) + "]"


def _turn_within_limits(spec: FleetSpec, offsets: Sequence[tuple[float, float]], v_max: float) -> None:
    """The loader's rules, named by the option: the lead turn within omega_max, every slot within v_max."""
    if abs(spec.lead_turn) > spec.omega_max:
        raise ScenarioError(
            "--lead-turn", "W", f"{abs(spec.lead_turn):g} rad/s is above omega_max = {spec.omega_max:g} rad/s"
        )
    _, fastest = fastest_slot(offsets, (spec.lead_speed, spec.lead_turn))
    if fastest > v_max:
        raise ScenarioError(
            "--lead-turn", "W", f"{spec.lead_turn:g} rad/s moves the outermost slot at {fastest:.3g} m/s, above "
            f"v_max = {v_max:g} m/s: raise --limits or lower the turn",
        )  # fmt: skip


def scenario_toml(spec: FleetSpec) -> str:
    """The scenario file's text: every section written out, so that the file says what the run does."""
    from formation.deploy.scenario import (  # here: the command line stays light
        closest_unsafe_slots,
        unheard_problem,
        unheard_slot,
    )

    offsets = spec.slot_offsets
    if spec.shape == GIVEN_SLOTS:
        given_slots_valid(offsets, spec.robots)
    if (pair := closest_unsafe_slots([(0.0, 0.0), *offsets], spec.body)) is not None:
        flag, what = ("--slot", "R L") if spec.shape == GIVEN_SLOTS else ("--spacing", "S")
        raise ScenarioError(
            flag, what, f"slots {pair[2]:.4g} m apart are within 2(D + d) = {spec.body.unsafe_distance:g} m: "
            "a formation whose pairs are unsafe can never settle",
        )  # fmt: skip
    if (unheard := unheard_slot([(0.0, 0.0), *offsets], spec.range, 0)) is not None:
        raise ScenarioError("--range", "R", unheard_problem(spec.range, f"F{unheard[0]}", unheard[1]))
    poses = start_poses(spec, offsets)
    if spec.assign == "nearest":
        points = slot_points(offsets)
        cost = [[(p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 for q in points] for p in poses]
        to_slot = least_cost_assignment(cost)
        poses = [poses[to_slot.index(k)] for k in range(len(offsets))]
    elif spec.assign != "random":
        raise ScenarioError("--assign", "assign", f"must be 'nearest' or 'random', got {spec.assign!r}")
    v_max = 2.0 * spec.lead_speed if spec.v_max is None else spec.v_max
    _turn_within_limits(spec, offsets, v_max)
    body, scale = spec.body, spec.body.scale  # the defaults' distances in proportion to the body, as the loader's
    vss, orientation, ll, fl, park = VssGains(), OrientationGains(), LLGains(), FlGains(), ParkGains().scaled(scale)
    sup, safety = SupervisorParams().scaled(scale), SafetyParams().scaled(scale)
    progress = ProgressParams().scaled(scale)
    approach = APPROACH * scale if spec.approach is None else spec.approach
    name = spec.name or f"{spec.shape}{spec.robots}"
    lines = [
        f"# {spec.robots} robots {spec.description}, from random starts (seed {spec.seed}).",
        f"# Written by `formation scenario {spec.command}`.",
        "[run]",
        f'name = "{name}"',
        f"duration = {spec.duration!r}",
        f"dt = {spec.dt!r}",
        f"seed = {spec.seed}",
        f"tolerance = {spec.tolerance!r}",
        "",
        "[body]",
        f"D = {body.D!r}",
        f"d = {body.d!r}",
        f"delta = {body.delta!r}",
        "",
        "[supervisor]",
        'rules = "extended"',
        f"orientation_enter_deg = {math.degrees(sup.orientation_enter):g}",
        f"orientation_exit_deg = {math.degrees(sup.orientation_exit):g}",
        f"release_margin = {sup.release_margin!r}",
        f"lookahead = {sup.lookahead!r}",
        f"min_dwell = {sup.min_dwell!r}",
        f"approach = {approach!r}",
        f"slot_tracking = {str(sup.slot_tracking).lower()}",
        "",
        "[safety]",
        f"enabled = {str(safety.enabled).lower()}",
        f"margin = {safety.margin!r}",
        "",
        "[progress]",
        f"stuck_time = {progress.stuck_time!r}",
        f"step = {progress.step!r}",
        f"release = {progress.release!r}",
        "",
        "[limits]",
        f"v_max = {v_max!r}",
        f"omega_max = {spec.omega_max!r}",
        "",
        "[channel]",
        f"range = {spec.range!r}" if math.isfinite(spec.range) else "range = inf",
        "",
        "[gains.vss]",
        f"K = {_vector(vss.K)}",
        f"Q = {_vector(vss.Q)}",
        f"epsilon = {vss.epsilon!r}",
        "",
        "[gains.orientation]",
        f"lambda = {orientation.lam!r}",
        f"eta1 = {orientation.eta1!r}",
        f"eta2 = {orientation.eta2!r}",
        f"epsilon = {orientation.epsilon!r}",
        "",
        "[gains.ll]",
        f"H = {_vector(ll.H)}",
        f"Lambda = {_vector(ll.Lambda)}",
        f"epsilon = {ll.epsilon!r}",
        "",
        "[gains.fl]",
        f"k = {_vector(fl.k)}",
        f"k_theta = {fl.k_theta!r}",
        f"k_ll = {_vector(fl.k_ll)}",
        "",
        "[gains.park]",
        f"gamma = {park.gamma!r}",
        f"k = {park.k!r}",
        f"h = {park.h!r}",
        f"heading_within = {park.heading_within!r}",
        "",
        "[[robots]]",
        'id = "R"',
        'role = "leader"',
        "priority = 0",
        "pose = [0.0, 0.0, 0.0]",
        f"velocity = [{spec.lead_speed!r}, {spec.lead_turn!r}]",
    ]
    for k, ((r, l), pose) in enumerate(zip(offsets, poses, strict=True), start=1):
        lines += [
            "",
            "[[robots]]",
            f'id = "F{k}"',
            'role = "follower"',
            f"priority = {k}",
            f"pose = {_vector(pose)}",
            f"offset = {_vector((r, l))}",
        ]
    return "\n".join(lines) + "\n"
