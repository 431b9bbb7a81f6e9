"""The pure agent step: one robot's observation in, its command and broadcast out.

The in-process simulator and the agent process both call `agent_step`; nothing here touches a
clock, a socket or a random generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from formation.agents.geometry import desired_slot, rigid_velocity, slot_angle, slot_velocity, turning_reference
from formation.agents.laws import (
    FlGains,
    LeaderPoint,
    LLGains,
    LLGeometry,
    OrientationGains,
    ParkGains,
    Vec2,
    VssGains,
    fl_ll,
    fl_orientation,
    fl_point,
    fl_vr,
    ll_geometry,
    park,
    vss_ll,
    vss_orientation,
    vss_point,
    vss_vr,
)
from formation.agents.progress import Progress, ProgressParams, advance
from formation.agents.safety import SafetyParams, guard
from formation.agents.supervisor import (
    Decision,
    Peer,
    SupervisorParams,
    SupervisorState,
    decide,
    is_obstacle,
    orientation_speed,
    rank,
    tracking_mode,
)
from formation.protocol.body import Limits
from formation.protocol.frozen import fast_frozen_inits
from formation.protocol.messages import Broadcast, Command, Event, Observation
from formation.protocol.unicycle import arc_step, wrap_angle

CONTROLLERS = ("vss", "fl")
DEFAULT_MAX_AGE = 0.5
"""Seconds after which a neighbour's last broadcast is no longer used (it is predicted forward until then)."""


@dataclass(frozen=True, slots=True)
class AgentConfig:
    """Everything one robot knows before it starts: its identity, its slot, its laws and gains."""

    id: str
    priority: int
    role: str
    offset: Vec2
    controller: str
    dt: float
    lead_velocity: Vec2
    vss: VssGains = field(default_factory=VssGains)
    orientation: OrientationGains = field(default_factory=OrientationGains)
    ll: LLGains = field(default_factory=LLGains)
    fl: FlGains = field(default_factory=FlGains)
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    limits: Limits = field(default_factory=Limits)
    safety: SafetyParams = field(default_factory=SafetyParams)
    progress: ProgressParams = field(default_factory=ProgressParams)
    park: ParkGains = field(default_factory=ParkGains)
    tolerance: float = 0.5
    """Metres from its slot within which a follower is where it should be."""
    max_age: float = DEFAULT_MAX_AGE
    neighbour_radius: float = -1.0
    """Override of `relevance` (negative: derived from the limits, the normal case)."""

    @property
    def slot_angle(self) -> float:
        """From the reference's heading to this follower's on its slot while the formation keeps the lead velocity
        (`geometry.slot_angle`): the formation's planned turn, not the reference's momentary one (a reference
        slowed or steered by its safety layer does not swing every follower's target); 0 without a turn."""
        v, omega = self.lead_velocity
        if (omega == 0.0 and v >= 0.0) or not self.supervisor.slot_tracking:  # the paper's case first: per tick
            return 0.0
        return slot_angle(v, omega, *self.offset)

    @property
    def parked(self) -> bool:
        """The lead velocity is zero, so every slot stands still: the followers park there (`park`). A slot at the
        centre of a lead turn stands still too, but its heading turns: it is left to VR tracking."""
        return self.lead_velocity == (0.0, 0.0) and self.supervisor.slot_tracking

    @property
    def relevance(self) -> float:
        """Beyond this distance from this robot a neighbour's last broadcast cannot matter to the supervisor or
        to the safety layer (both robots at top speed over the lookahead and the data's age cannot bring it
        within the unsafe distance and its release margin); those neighbours are not even predicted."""
        if self.neighbour_radius >= 0.0:
            return self.neighbour_radius
        v = self.limits.v_max
        if v == math.inf:
            return math.inf
        sup = self.supervisor
        horizon = sup.lookahead + self.max_age + 2.0 * self.dt
        return sup.body.unsafe_distance + sup.release_margin + self.safety.margin + 2.0 * v * horizon


@dataclass(frozen=True, slots=True)
class AgentState:
    mode: str = "hold"
    leaders: tuple[str, ...] = ()
    supervisor: SupervisorState = field(default_factory=SupervisorState)
    theta_integral: float = 0.0
    command: tuple[float, float] = (0.0, 0.0)
    """This robot's last command: where the rate limits of its motors start."""
    heard: tuple[Broadcast, ...] = ()
    """The newest broadcast heard from each neighbour, kept across ticks so a lost message is bridged."""
    references: tuple[Broadcast, ...] = ()
    """The newest state of each reference this robot knows, heard directly or relayed, kept the same way."""
    guarded: str = ""
    """The neighbour for which the safety layer slowed this robot last tick ("" if it did not)."""
    progress: Progress = field(default_factory=Progress)


@dataclass(frozen=True, slots=True)
class AgentOutput:
    state: AgentState
    command: Command
    broadcast: Broadcast
    events: tuple[Event, ...]


def remember(
    heard: tuple[Broadcast, ...],
    obs: Observation,
    max_age: float,
    radius: float = math.inf,
    keep: frozenset[str] = frozenset(),
) -> tuple[Broadcast, ...]:
    """The newest broadcast per neighbour after this observation, dropping those older than max_age and those
    farther than `radius` from this robot (failed robots and the ids in `keep` are kept wherever they are)."""
    newest = {b.id: b for b in heard}
    for b in obs.neighbours:
        known = newest.get(b.id)
        if b.id != obs.id and (known is None or b.tick > known.tick):
            newest[b.id] = b
    x, y, t = obs.x, obs.y, obs.t
    return tuple(
        b
        for b in newest.values()
        if t - b.t <= max_age and (b.mode == "failed" or b.id in keep or math.hypot(b.x - x, b.y - y) <= radius)
    )


def remember_references(known: tuple[Broadcast, ...], obs: Observation, max_age: float) -> tuple[Broadcast, ...]:
    """The newest state per reference this robot knows: a leading robot's own broadcast, or a neighbour's relay
    of it. A relayed state ages like a direct broadcast (its age is now minus the reference's own time), so it
    counts against max_age the same way. A newer direct broadcast of a known reference that no longer leads
    (it failed, or handed over) replaces its state, so that an older relay cannot bring the lead back."""
    newest = {b.id: b for b in known}
    for b in obs.neighbours:
        for ref in (b, b.ref):
            if ref is None or ref.id == obs.id or not (ref.lead or ref.id in newest):
                continue
            have = newest.get(ref.id)
            if have is None or ref.t > have.t:
                newest[ref.id] = ref
    return tuple(b for b in newest.values() if obs.t - b.t <= max_age)


def choose_reference(references: tuple[Broadcast, ...], priority: int) -> Broadcast | None:
    """The newest known state of the reference of highest priority above `priority`, heard directly or relayed:
    only a robot that says it leads is a reference (a follower in range is not, whatever its priority)."""
    best: Broadcast | None = None
    for b in references:
        if not b.lead or b.priority >= priority:
            continue
        if best is None or b.priority < best.priority or (b.priority == best.priority and b.t > best.t):
            best = b
    return best


def predict(b: Broadcast, t: float) -> Peer:
    """A broadcast state moved forward to time t along its own arc."""
    age = t - b.t
    x, y, th = arc_step(b.x, b.y, b.theta, b.v, b.omega, age) if age > 0.0 else (b.x, b.y, b.theta)
    # A failed robot is an obstacle every robot yields to, whatever its priority was.
    return Peer(
        b.id, x, y, th, b.v, b.omega, rank(b.priority, failed=b.mode == "failed", lead=b.lead, stuck=b.stuck), age
    )


def peers_now(heard: tuple[Broadcast, ...], t: float) -> list[Peer]:
    """Each remembered neighbour moved forward to time t along its own arc."""
    return [predict(b, t) for b in heard]


def saturate(limits: Limits, mode: str, v: float, omega: float) -> Vec2:
    """The command within the motors' bounds: scaled by one factor, which keeps the path's curvature, except far
    from the slot (`approach`), where the robot turns at omega_max and keeps its speed. There the castor law asks
    for more turn than omega_max whenever the heading is off, and scaling v down with it made robots crawl behind
    the formation for whole runs (docs/reactive.md, "Bounded motors")."""
    return limits.clip(v, omega) if mode == "approach" else limits.scale(v, omega)


def heading_on_slot(reference: Peer, phi: float) -> float:
    """A robot's heading on its slot: the reference's, phi off it on a lead turn (the same float without one)."""
    return reference.theta + phi if phi != 0.0 else reference.theta


def vr_command(cfg: AgentConfig, pose: tuple[float, float, float], reference: Peer, phi: float) -> Vec2:
    """VR tracking, in the configured law family, of the pose whose tracking puts the robot on its slot: the
    reference itself, or on a lead turn (phi = `cfg.slot_angle` != 0) the pose `turning_reference` gives (the
    paper's VR would sit off the slot)."""
    r, l = cfg.offset
    u_r = (reference.v, reference.omega)
    ref_pose, velocity = turning_reference(reference.x, reference.y, reference.theta, *u_r, r, l, phi)
    if cfg.controller == "fl":
        return fl_vr(pose, ref_pose, u_r, r, l, cfg.fl, velocity)
    return vss_vr(pose, ref_pose, u_r, r, l, cfg.vss, velocity)


def heading_settling_rate(cfg: AgentConfig, step: float = 1e-6) -> float:
    """How fast VR tracking's zero dynamics turn the heading to the slot's while the formation keeps the lead
    velocity: -d(omega)/d(theta) of the law itself on the manifold where its output is zero (FL: the VR point on the
    tracked one; VSS: S = 0), by central difference. On a straight lead at u it is u / (|r| + l) (VSS) or u / l (FL);
    negative when the heading turns away (docs/derivations.md, "Time step")."""
    v, omega = cfg.lead_velocity
    reference = Peer("", 0.0, 0.0, 0.0, v, omega, 0.0)
    phi = cfg.slot_angle
    tracked, _ = turning_reference(0.0, 0.0, 0.0, v, omega, *cfg.offset, phi)
    ahead = _turn_on_zero_output(cfg, reference, phi, tracked, step)
    behind = _turn_on_zero_output(cfg, reference, phi, tracked, -step)
    return -(ahead - behind) / (2.0 * step)


def _turn_on_zero_output(
    cfg: AgentConfig, reference: Peer, phi: float, tracked: tuple[float, float, float], e: float
) -> float:
    """The VR law's omega for a robot heading e off the tracked pose, placed where the law's output is zero."""
    r, l = cfg.offset
    theta = tracked[2] + e
    c, s = math.cos(theta), math.sin(theta)
    # S = 0 puts the VR point e |r| (sin, -cos) off the tracked one (S_1 = e_x - e |r| s, S_2 = e_y + e |r| c).
    lift = 0.0 if cfg.controller == "fl" else e * abs(r)
    x_v, y_v = tracked[0] + lift * s, tracked[1] - lift * c
    return vr_command(cfg, (x_v + r * s - l * c, y_v - r * c - l * s, theta), reference, phi)[1]


def approach_command(cfg: AgentConfig, pose: tuple[float, float, float], reference: Peer, phi: float) -> Vec2:
    """The castor tracks the point D ahead of the slot (the VRR) along the slot's heading, moving with it: the
    control point then comes to the slot as the heading turns to the slot's own heading."""
    r, l = cfg.offset
    D = cfg.supervisor.body.D
    x_r, y_r, th_r, v_r, w_r = reference.x, reference.y, reference.theta, reference.v, reference.omega
    if phi == 0.0:
        ahead = desired_slot(x_r, y_r, th_r, r, l - D)
        velocity = slot_velocity(x_r, y_r, th_r, v_r, w_r, r, l - D)
    else:
        x_s, y_s = desired_slot(x_r, y_r, th_r, r, l)
        ahead = x_s + D * math.cos(th_r + phi), y_s + D * math.sin(th_r + phi)
        velocity = rigid_velocity(x_r, y_r, th_r, v_r, w_r, ahead[0], ahead[1])
    if cfg.controller == "fl":
        return fl_point(pose, D, ahead, velocity, cfg.fl)
    return vss_point(pose, D, ahead, velocity, cfg.vss)


def tracking_command(
    cfg: AgentConfig,
    mode: str,
    pose: tuple[float, float, float],
    reference: Peer,
    theta_integral: float,
    phi: float,
) -> Vec2:
    """The command of a tracking mode (no conflict): approach, orientation (to the slot's heading, phi off the
    reference's) or VR tracking."""
    if mode == "approach":
        return approach_command(cfg, pose, reference, phi)
    if mode == "park":
        r, l = cfg.offset
        return park(pose, (*desired_slot(reference.x, reference.y, reference.theta, r, l), reference.theta), cfg.park)
    if mode == "orientation":
        # The paper does not say what v does while the heading is tracked. The robot keeps pace with its slot
        # along its own heading, v = v_r cos(e_theta) without a turn (backwards when facing away): turning on the
        # spot while the formation drives off would leave it behind, out of range of everyone.
        if phi == 0.0:
            v = orientation_speed(reference, pose[2])
        else:
            vx, vy = slot_velocity(reference.x, reference.y, reference.theta, reference.v, reference.omega, *cfg.offset)
            v = vx * math.cos(pose[2]) + vy * math.sin(pose[2])
        heading = heading_on_slot(reference, phi)
        if cfg.controller == "fl":
            return v, fl_orientation(pose[2], heading, reference.omega, cfg.fl)
        return v, vss_orientation(pose[2], heading, reference.omega, theta_integral, cfg.orientation)
    return vr_command(cfg, pose, reference, phi)


def mode_command(
    cfg: AgentConfig,
    decision: Decision,
    pose: tuple[float, float, float],
    tracking: Vec2,
) -> Vec2:
    """The command of the law that implements the decided mode, in the configured law family."""
    if decision.leaders is None:
        return tracking
    assert decision.desired is not None
    geom = ll_geometry(pose, decision.leaders[0], decision.leaders[1], cfg.supervisor.body.D)
    return ll_command(cfg, geom, decision.desired)


def ll_command(cfg: AgentConfig, geom: LLGeometry, desired: Vec2) -> Vec2:
    """l-l control in the configured law family; with bounded motors each distance's rate is bounded by half
    the top speed (the other half is left for the leaders' own motion)."""
    bound = 0.5 * cfg.limits.v_max
    if cfg.controller == "fl":
        return fl_ll(geom, desired, cfg.fl, cfg.ll, bound)
    return vss_ll(geom, desired, cfg.ll, bound)


def lead_command(
    cfg: AgentConfig, sup_state: SupervisorState, pose: tuple[float, float, float], peers: list[Peer], t: float
) -> tuple[SupervisorState, str, Vec2, str]:
    """The reference robot's command: its lead velocity, unless a failed robot is in the way.

    The paper's reference never yields; a failed robot cannot either, so the reference keeps clear of
    it with the l-l law: the obstacle at the clearance 2(D + d) + D + delta, and a point 2(D + d) ahead
    that moves with the lead speed, which carries the robot past.
    """
    v, omega = cfg.lead_velocity
    sup = cfg.supervisor
    body = sup.body
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    avoiding = sup_state.mode == "ll_safe"
    nearest = None
    for p in peers:
        if not is_obstacle(p.rank):
            continue
        rho = math.hypot(x - p.x, y - p.y)
        closing = -v * (c * (p.x - x) + s * (p.y - y)) / rho if rho > 1e-9 else 0.0
        margin = sup.release_margin if avoiding and p.id in sup_state.conflicts else 0.0
        held = avoiding and p.id in sup_state.conflicts and t - sup_state.since < sup.min_dwell
        ahead_rho = rho + min(0.0, closing) * sup.lookahead
        if (body.unsafe(rho - margin) or body.unsafe(ahead_rho - margin) or held) and (
            nearest is None or rho < nearest[0]
        ):
            nearest = (rho, p)
    if nearest is None:
        return SupervisorState("lead", since=t), "lead", (v, omega), ""
    obstacle = nearest[1]
    reach = body.unsafe_distance
    ahead = LeaderPoint("ahead", x + reach * c, y + reach * s, v * c, v * s)
    geom = ll_geometry(pose, obstacle.as_leader(), ahead, body.D)
    desired = (body.clearance, reach - body.D)
    command = ll_command(cfg, geom, desired)
    since = sup_state.since if avoiding else t
    return SupervisorState("ll_safe", (obstacle.id,), "", since), "ll_safe", command, f"leading past {obstacle.id}"


def _stuck_event(cfg: AgentConfig, t: float, progress: Progress, distance: float) -> Event:
    if progress.stuck:
        detail = (
            f"{distance:.1f} m from its slot, no progress for {cfg.progress.stuck_time:g} s: taking precedence "
            "over the followers in its way"
        )
        return Event("stuck", t, cfg.id, detail)
    return Event("unstuck", t, cfg.id, f"{distance:.1f} m from its slot: progressing again")


def agent_step(cfg: AgentConfig, state: AgentState, obs: Observation) -> AgentOutput:
    """One control tick of one robot, using only its observation."""
    pose = obs.pose
    limits = cfg.limits
    bounded = limits.bounded
    held = frozenset((*state.supervisor.conflicts, state.supervisor.rear_id))
    heard = remember(state.heard, obs, cfg.max_age, cfg.relevance, held)
    references = remember_references(state.references, obs, cfg.max_age)
    peers = peers_now(heard, obs.t)
    events: list[Event] = []
    known_reference = choose_reference(references, cfg.priority)
    reference = predict(known_reference, obs.t) if known_reference is not None else None
    sup_state = state.supervisor
    theta_integral = state.theta_integral
    progress = state.progress
    leaders: tuple[str, ...] = ()
    reason = ""
    # A follower takes the lead only when a robot of higher priority is known to have failed and no live one
    # is heard; every robot that hears the same makes the same choice, without a coordinator. A reference
    # that is merely silent or late is waited for (hold), not replaced.
    succeeds = reference is None and any(b.mode == "failed" and b.priority < cfg.priority for b in heard)
    leading = reference is None and (cfg.role == "leader" or succeeds)
    if leading:
        sup_state, mode, (v, omega), reason = lead_command(cfg, sup_state, pose, peers, obs.t)
        if not reason and cfg.role != "leader":
            reason = "the robots of higher priority have failed: taking the lead"
    elif reference is None:
        mode, (v, omega), reason = "hold", (0.0, 0.0), "reference not heard"
    else:
        r, l = cfg.offset
        phi = cfg.slot_angle
        e_theta = wrap_angle(pose[2] - heading_on_slot(reference, phi))
        slot = desired_slot(reference.x, reference.y, reference.theta, r, l)
        distance = math.hypot(slot[0] - pose[0], slot[1] - pose[1])
        progress = advance(cfg.progress, state.progress, obs.t, distance, cfg.tolerance)
        if progress.stuck != state.progress.stuck:
            events.append(_stuck_event(cfg, obs.t, progress, distance))
        track = tracking_mode(cfg.supervisor, sup_state.mode, e_theta, distance, cfg.parked)
        integral = state.theta_integral if state.mode == "orientation" else 0.0
        tracking = tracking_command(cfg, track, pose, reference, integral, phi)
        others = [p for p in peers if p.id != reference.id]
        own = rank(cfg.priority, stuck=progress.stuck)
        # Predict with the motion the motors allow: a faster law command predicts closing that never happens.
        motion = saturate(limits, track, *tracking) if bounded else tracking
        sup_state, decision = decide(
            cfg.supervisor, sup_state, pose, own, cfg.offset, reference, others, e_theta, motion, obs.t, track
        )
        mode, leaders, reason = decision.mode, decision.leader_ids, decision.reason
        v, omega = mode_command(cfg, decision, pose, tracking)
        theta_integral = integral + e_theta * cfg.dt if mode == "orientation" else 0.0
    if not (math.isfinite(v) and math.isfinite(omega)):
        # Never pass a non-finite command to the wheels; stop and say so.
        events.append(Event("nonfinite_command", obs.t, cfg.id, f"mode {mode}: ({v}, {omega}) replaced by (0, 0)"))
        v, omega = 0.0, 0.0
    if bounded:
        v, omega = saturate(limits, mode, v, omega)
    # Steered round the followers pressing on it, a reference turned a whole tight line in a circle with it.
    guarded = guard(cfg.safety, cfg.supervisor.body, limits, cfg.dt, pose, v, omega, peers, steer=mode != "lead")
    if guarded.binding:
        v, omega = guarded.v, guarded.omega
        if state.guarded != guarded.binding:
            events.append(Event("safety", obs.t, cfg.id, f"{mode}: slowed to {v:.3f} m/s for {guarded.binding}"))
    if bounded:
        v, omega = limits.enforce(v, omega, state.command, cfg.dt)
    if mode != state.mode:
        events.append(Event("mode", obs.t, cfg.id, f"{state.mode} -> {mode}: {reason}"))
    new_state = AgentState(
        mode, leaders, sup_state, theta_integral, (v, omega), heard, references, guarded.binding, progress
    )
    command = Command(cfg.id, obs.tick, v, omega, mode)
    # Relay what this robot knows of its reference (without that state's own relay: one level deep).
    relay = known_reference
    if relay is not None and relay.ref is not None:
        relay = replace(relay, ref=None)
    broadcast = Broadcast(
        cfg.id, obs.tick, obs.t, pose[0], pose[1], pose[2], v, omega, cfg.priority, mode, leaders, relay, leading,
        progress.stuck,
    )  # fmt: skip
    return AgentOutput(new_state, command, broadcast, tuple(events))


fast_frozen_inits(__name__)
