"""The reactive scheme of Section 4.2 as a pure supervisor that each follower runs for itself.

It sees only what the robot observed (its own pose and its neighbours' broadcasts, predicted to
now) and picks the mode, the two l-l leaders and their desired distances. The rules, and where they
go beyond the paper, are documented in docs/reactive.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from formation.agents.geometry import desired_slot, slot_velocity
from formation.agents.laws import LeaderPoint, Pose, Vec2
from formation.protocol.body import Body
from formation.protocol.frozen import fast_frozen_inits


@dataclass(frozen=True, slots=True)
class SupervisorParams:
    """The bodies of 2.3 and the switching thresholds, with hysteresis on every way back."""

    body: Body = field(default_factory=Body)
    orientation_enter: float = math.pi / 2
    orientation_exit: float = math.radians(60.0)
    release_margin: float = 0.5
    lookahead: float = 1.0
    min_dwell: float = 1.0
    approach: float = math.inf
    """Beyond this distance from its slot a robot approaches it by tracking the slot with its castor (mode
    `approach`), and VR tracking takes over within half of it. inf: never (the paper)."""
    slot_tracking: bool = True
    """On a lead turn, steer to the slot's own heading and track the VR pose that keeps the robot on its slot
    (`geometry.turning_reference`), and park at a slot that stands still (`laws.park`); False: the paper's VR
    tracking of the reference, which settles off the slot on a turn and short of it by a still reference."""

    def scaled(self, factor: float) -> SupervisorParams:
        """The same with its distances times `factor` (`Body.scale`: the thresholds for robots of another size)."""
        return replace(self, release_margin=self.release_margin * factor, approach=self.approach * factor)


_VR_TRACKING = ("vr", "orientation")
"""The tracking modes VR tracking works in: from these a robot goes back to `approach` only beyond `approach` m."""
APPROACH_ALIGNED = math.radians(20.0)
"""Heading error below which an approaching robot near its slot hands over to VR tracking."""
BAND = 1_000_000
"""Ranks come in bands, each above the next whatever the priorities within: failed robots (obstacles every
robot yields to), the reference, stuck robots (which take precedence over the followers that block them:
docs/reactive.md), then the other followers. Within a band the scenario's priority decides."""


def rank(priority: int, *, failed: bool = False, lead: bool = False, stuck: bool = False) -> float:
    """The order in which robots yield: a robot yields to every neighbour of lower rank."""
    band = 0 if failed else 1 if lead else 2 if stuck else 3
    return band * BAND + priority


def is_obstacle(peer_rank: float) -> bool:
    return peer_rank < BAND


@dataclass(frozen=True, slots=True)
class Peer:
    """A neighbour as this robot believes it is now (built per neighbour per tick)."""

    id: str
    x: float
    y: float
    theta: float
    v: float
    omega: float
    rank: float
    """The neighbour's place in the yielding order (`rank`): lower ranks do not yield to higher ones."""
    age: float = 0.0
    """Seconds since the broadcast this belief comes from (it has been predicted forward over them)."""

    @property
    def vx(self) -> float:
        return self.v * math.cos(self.theta)

    @property
    def vy(self) -> float:
        return self.v * math.sin(self.theta)

    def as_leader(self) -> LeaderPoint:
        return LeaderPoint(self.id, self.x, self.y, self.vx, self.vy)


@dataclass(frozen=True, slots=True)
class SupervisorState:
    mode: str = "vr"
    conflicts: tuple[str, ...] = ()
    rear_id: str = ""
    since: float = 0.0


@dataclass(frozen=True, slots=True)
class Decision:
    mode: str
    reason: str
    leaders: tuple[LeaderPoint, LeaderPoint] | None = None
    desired: Vec2 | None = None

    @property
    def leader_ids(self) -> tuple[str, ...]:
        return () if self.leaders is None else (self.leaders[0].name, self.leaders[1].name)


_VR_DECISION = Decision("vr", "no conflict")
_PARK_DECISION = Decision("park", "the slot stands still")


def tracking_mode(
    params: SupervisorParams, previous: str, e_theta: float, slot_distance: float, parked: bool = False
) -> str:
    """The mode with no conflict: `park` at a slot that stands still; `approach` far from the slot (with hysteresis),
    else orientation tracking while |e_theta| is large (with hysteresis), else VR tracking."""
    if parked:
        return "park"
    far = params.approach
    abs_e = abs(e_theta)
    # The approach ends near the slot with the heading aligned: VR tracking then starts where it converges fast.
    # A robot released from a conflict or a hold hands over the same way: VR tracking from 5-7 m with its heading
    # 60-86 deg off reversed at full speed round a tight turn's centre (docs/reactive.md, "Approaching the slot").
    approaching = previous == "approach" or (far < math.inf and previous not in _VR_TRACKING)
    if slot_distance > far or (approaching and (slot_distance > 0.5 * far or abs_e > APPROACH_ALIGNED)):
        return "approach"
    if abs_e >= params.orientation_enter or (previous == "orientation" and abs_e > params.orientation_exit):
        return "orientation"
    return "vr"


def _tracking(
    params: SupervisorParams, state: SupervisorState, mode: str, e_theta: float, slot_distance: float, t: float
) -> tuple[SupervisorState, Decision]:
    """No conflict: the tracking mode decided for this tick."""
    if mode == "approach":
        decision = Decision("approach", f"{slot_distance:.1f} m from the slot")
    elif mode == "park":
        decision = _PARK_DECISION
    elif mode == "orientation":
        decision = Decision("orientation", f"heading error {math.degrees(e_theta):.0f} deg")
    else:
        decision = _VR_DECISION
    if state.mode == mode and not state.conflicts and not state.rear_id:
        return state, decision
    return SupervisorState(mode, since=t), decision


def orientation_speed(reference: Peer, theta: float) -> float:
    """v during orientation tracking: the reference's velocity along this robot's heading."""
    return reference.v * math.cos(theta - reference.theta)


def _side(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> float:
    """Sign of p relative to the directed line a -> b (positive on the left)."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def _closing_rate(pose: Pose, vel: Vec2, peer: Peer) -> float:
    """d(rho)/dt between this robot driven at (v, omega) and the peer."""
    dx, dy = pose[0] - peer.x, pose[1] - peer.y
    rho = math.hypot(dx, dy)
    if rho < 1e-9:
        return 0.0
    vx = vel[0] * math.cos(pose[2]) - peer.vx
    vy = vel[0] * math.sin(pose[2]) - peer.vy
    return (dx * vx + dy * vy) / rho


def _segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance from p to the segment a-b."""
    ex, ey = bx - ax, by - ay
    length2 = ex * ex + ey * ey
    s = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((px - ax) * ex + (py - ay) * ey) / length2))
    return math.hypot(ax + s * ex - px, ay + s * ey - py)


def decide(
    params: SupervisorParams,
    state: SupervisorState,
    pose: Pose,
    own_rank: float,
    offset: Vec2,
    reference: Peer,
    peers: Sequence[Peer],
    e_theta: float,
    tracking_command: Vec2,
    t: float = 0.0,
    track: str | None = None,
) -> tuple[SupervisorState, Decision]:
    """One supervisor step for a follower at time t. `peers` excludes the reference. `track` is the tracking mode
    the caller has already decided by `tracking_mode` from this state (None: it is decided here).

    `tracking_command` is what the law of the tracking mode (`tracking_mode`, from this state) would command
    now, within the motors' bounds; it predicts the robot's motion and decides whether a conflict is over (the
    robot may go back to tracking only if that does not close in again). Against the reference the predicted
    distance is never below that of the straight way to the slot (docs/reactive.md, rule 1).
    """
    r, l = offset
    body = params.body
    unsafe = body.unsafe_distance
    core = unsafe + body.D
    x, y = pose[0], pose[1]

    # An avoidance mode is kept for at least min_dwell: a heading-dependent VR prediction must not chatter.
    dwelling = state.mode.startswith("ll_") and t - state.since < params.min_dwell
    slot_x, slot_y = desired_slot(reference.x, reference.y, reference.theta, r, l)
    # Conflicts: higher-ranked robots within the unsafe distance; lower-ranked ones yield to us.
    conflicts: list[tuple[float, Peer]] = []
    for peer in (reference, *peers):
        if peer.rank >= own_rank:
            continue
        rho = math.hypot(x - peer.x, y - peer.y)
        if body.unsafe(rho):
            conflicts.append((rho, peer))
            continue
        held = peer.id in state.conflicts
        if held and dwelling:
            conflicts.append((rho, peer))
            continue
        if not held and params.lookahead == 0.0:
            continue
        # Predict with the motion the robot will really make: its tracking mode's command.
        closing = _closing_rate(pose, tracking_command, peer)
        ahead = rho + min(0.0, closing) * params.lookahead
        if peer is reference and closing < 0.0:
            # Tracking takes the robot along the way to its slot, which moves with the reference: no nearer than that.
            ahead = max(ahead, _segment_distance(peer.x, peer.y, x, y, slot_x, slot_y))
        # Release needs VR tracking to stay clear by release_margin over the lookahead: hysteresis.
        keep = held and closing < 0.0 and ahead <= unsafe + params.release_margin
        if body.unsafe(ahead) or keep:
            conflicts.append((rho, peer))
    conflicts.sort(key=lambda item: (item[0], item[1].id))
    # Only robots that are really within 2(D + d) make a second conflict: predicted or held ones alone
    # would park the robot in ll_safe between two robots it merely expects to meet.
    actual = [item for item in conflicts if body.unsafe(item[0])]
    conflict_ids = tuple(peer.id for _, peer in conflicts)

    slot_distance = math.hypot(slot_x - x, slot_y - y)
    mode = track if track is not None else tracking_mode(params, state.mode, e_theta, slot_distance)
    if not conflicts and state.mode != "ll_rear":
        return _tracking(params, state, mode, e_theta, slot_distance, t)

    slot_vx, slot_vy = slot_velocity(reference.x, reference.y, reference.theta, reference.v, reference.omega, r, l)
    vrr = LeaderPoint("VRR", slot_x, slot_y, slot_vx, slot_vy)

    def rear_decision(peer: Peer) -> Decision:
        # P_x: clearance from the peer, perpendicular to the peer->me line, on the side away from the reference.
        ux, uy = x - peer.x, y - peer.y
        norm = math.hypot(ux, uy) or 1.0
        nx, ny = -uy / norm, ux / norm
        if nx * (reference.x - peer.x) + ny * (reference.y - peer.y) > 0.0:
            nx, ny = -nx, -ny
        target = LeaderPoint("Px", peer.x + core * nx, peer.y + core * ny, peer.vx, peer.vy)
        return Decision(
            "ll_rear",
            f"slot beyond the line {peer.id}-{reference.id} and {peer.id} near {reference.id}: rear route",
            (peer.as_leader(), target),
            (body.clearance, body.delta),
        )

    def opposite_side(peer: Peer) -> bool:
        side_me = _side(peer.x, peer.y, reference.x, reference.y, x, y)
        side_slot = _side(peer.x, peer.y, reference.x, reference.y, slot_x, slot_y)
        return side_me * side_slot < 0.0

    # A rear route, once taken, is kept until the robot is on its slot's side of the line and safe.
    if state.mode == "ll_rear" and state.rear_id:
        rear_peer = next((p for p in peers if p.id == state.rear_id), None)
        # Only round a robot that still ranks above this one: a route kept round a robot that now yields to it
        # (one got stuck since) let three stuck followers chase each other's rears away from the formation.
        if (
            rear_peer is not None
            and rear_peer.rank < own_rank
            and (opposite_side(rear_peer) or body.unsafe(math.hypot(x - rear_peer.x, y - rear_peer.y)))
        ):
            others = [p for _, p in actual if p.id != rear_peer.id]
            if not others:
                since = state.since
                return SupervisorState("ll_rear", conflict_ids, rear_peer.id, since), rear_decision(rear_peer)

    if len(actual) >= 2:
        (_, first), (_, second) = actual[0], actual[1]
        decision = Decision(
            "ll_safe",
            f"unsafe with {first.id} and {second.id}: keep clear of both",
            (first.as_leader(), second.as_leader()),
            (body.clearance, body.clearance),
        )
    elif conflicts:
        _, peer = (actual or conflicts)[0]
        if peer.id == reference.id:
            decision = Decision(
                "ll_reference",
                f"unsafe with the reference {peer.id}",
                (peer.as_leader(), vrr),
                (body.clearance, abs(math.hypot(r, l) - core) + body.delta),
            )
        elif opposite_side(peer) and math.hypot(peer.x - reference.x, peer.y - reference.y) <= 2.0 * unsafe:
            decision = rear_decision(peer)
        else:
            rho_vrr = math.hypot(slot_x - peer.x, slot_y - peer.y)
            decision = Decision(
                "ll_follower",
                f"unsafe with follower {peer.id}",
                (peer.as_leader(), vrr),
                (body.clearance, abs(rho_vrr - core) + body.delta),
            )
    else:
        return _tracking(params, state, mode, e_theta, slot_distance, t)
    rear_id = decision.leaders[0].name if decision.mode == "ll_rear" and decision.leaders else ""
    since = state.since if decision.mode == state.mode else t
    return SupervisorState(decision.mode, conflict_ids, rear_id, since), decision


fast_frozen_inits(__name__)
