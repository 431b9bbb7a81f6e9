"""The pure agent step: one robot's observation in, its command and broadcast out.

The in-process simulator and the agent process both call `agent_step`; nothing here touches a
clock, a socket or a random generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from formation.agents.laws import (
    FlGains,
    LeaderPoint,
    LLGains,
    OrientationGains,
    Vec2,
    VssGains,
    fl_ll,
    fl_orientation,
    fl_vr,
    ll_geometry,
    vss_ll,
    vss_orientation,
    vss_vr,
)
from formation.agents.supervisor import Decision, Peer, SupervisorParams, SupervisorState, decide
from formation.protocol.messages import Broadcast, Command, Event, Observation
from formation.protocol.unicycle import arc_step, wrap_angle

CONTROLLERS = ("vss", "fl")
OBSTACLE_PRIORITY = -1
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
    v_max: float = math.inf
    omega_max: float = math.inf
    max_age: float = DEFAULT_MAX_AGE


@dataclass(frozen=True, slots=True)
class AgentState:
    mode: str = "hold"
    leaders: tuple[str, ...] = ()
    supervisor: SupervisorState = field(default_factory=SupervisorState)
    theta_integral: float = 0.0
    heard: tuple[Broadcast, ...] = ()
    """The newest broadcast heard from each neighbour, kept across ticks so a lost message is bridged."""


@dataclass(frozen=True, slots=True)
class AgentOutput:
    state: AgentState
    command: Command
    broadcast: Broadcast
    events: tuple[Event, ...]


def remember(heard: tuple[Broadcast, ...], obs: Observation, max_age: float) -> tuple[Broadcast, ...]:
    """The newest broadcast per neighbour after this observation, dropping those older than max_age."""
    newest = {b.id: b for b in heard}
    for b in obs.neighbours:
        known = newest.get(b.id)
        if b.id != obs.id and (known is None or b.tick > known.tick):
            newest[b.id] = b
    return tuple(b for b in newest.values() if obs.t - b.t <= max_age)


def peers_now(heard: tuple[Broadcast, ...], t: float) -> list[Peer]:
    """Each remembered neighbour moved forward to time t along its own arc."""
    peers = []
    for b in heard:
        age = t - b.t
        x, y, th = arc_step(b.x, b.y, b.theta, b.v, b.omega, age) if age > 0.0 else (b.x, b.y, b.theta)
        # A failed robot is an obstacle every robot yields to, whatever its priority was.
        priority = OBSTACLE_PRIORITY if b.mode == "failed" else b.priority
        peers.append(Peer(b.id, x, y, th, b.v, b.omega, priority))
    return peers


def tracking_command(cfg: AgentConfig, pose: tuple[float, float, float], reference: Peer) -> Vec2:
    r, l = cfg.offset
    ref_pose = (reference.x, reference.y, reference.theta)
    u_r = (reference.v, reference.omega)
    if cfg.controller == "fl":
        return fl_vr(pose, ref_pose, u_r, r, l, cfg.fl)
    return vss_vr(pose, ref_pose, u_r, r, l, cfg.vss)


def mode_command(
    cfg: AgentConfig,
    decision: Decision,
    pose: tuple[float, float, float],
    reference: Peer,
    vr_command: Vec2,
    theta_integral: float,
) -> Vec2:
    """The command of the law that implements the decided mode, in the configured law family."""
    if decision.mode == "vr":
        return vr_command
    if decision.mode == "orientation":
        # Pure orientation tracking turns on the spot (v = 0): driving on while facing away would
        # only grow the position error that VR tracking must then remove.
        if cfg.controller == "fl":
            return 0.0, fl_orientation(pose[2], reference.theta, reference.omega, cfg.fl)
        return 0.0, vss_orientation(pose[2], reference.theta, reference.omega, theta_integral, cfg.orientation)
    assert decision.leaders is not None and decision.desired is not None
    geom = ll_geometry(pose, decision.leaders[0], decision.leaders[1], cfg.supervisor.body.D)
    if cfg.controller == "fl":
        return fl_ll(geom, decision.desired, cfg.fl, cfg.ll)
    return vss_ll(geom, decision.desired, cfg.ll)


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
        if p.priority != OBSTACLE_PRIORITY:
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
    command = fl_ll(geom, desired, cfg.fl, cfg.ll) if cfg.controller == "fl" else vss_ll(geom, desired, cfg.ll)
    since = sup_state.since if avoiding else t
    return SupervisorState("ll_safe", (obstacle.id,), "", since), "ll_safe", command, f"leading past {obstacle.id}"


def _limit(value: float, bound: float) -> float:
    return value if -bound <= value <= bound else math.copysign(bound, value)


def agent_step(cfg: AgentConfig, state: AgentState, obs: Observation) -> AgentOutput:
    """One control tick of one robot, using only its observation."""
    pose = obs.pose
    heard = remember(state.heard, obs, cfg.max_age)
    peers = peers_now(heard, obs.t)
    events: list[Event] = []
    reference = None
    for p in peers:
        if OBSTACLE_PRIORITY < p.priority < cfg.priority and (reference is None or p.priority < reference.priority):
            reference = p
    sup_state = state.supervisor
    theta_integral = state.theta_integral
    leaders: tuple[str, ...] = ()
    reason = ""
    # A follower takes the lead only when a robot of higher priority is known to have failed and no live one
    # is heard; every robot that hears the same makes the same choice, without a coordinator. A reference
    # that is merely silent or late is waited for (hold), not replaced.
    succeeds = reference is None and any(b.mode == "failed" and b.priority < cfg.priority for b in heard)
    if reference is None and (cfg.role == "leader" or succeeds):
        sup_state, mode, (v, omega), reason = lead_command(cfg, sup_state, pose, peers, obs.t)
        if not reason and cfg.role != "leader":
            reason = "the robots of higher priority have failed: taking the lead"
    elif reference is None:
        mode, (v, omega), reason = "hold", (0.0, 0.0), "reference not heard"
    else:
        vr_cmd = tracking_command(cfg, pose, reference)
        others = [p for p in peers if p.id != reference.id]
        e_theta = wrap_angle(pose[2] - reference.theta)
        sup_state, decision = decide(
            cfg.supervisor, sup_state, pose, cfg.priority, cfg.offset, reference, others, e_theta, vr_cmd, obs.t
        )
        mode, leaders, reason = decision.mode, decision.leader_ids, decision.reason
        theta_integral = theta_integral if state.mode == "orientation" and mode == "orientation" else 0.0
        v, omega = mode_command(cfg, decision, pose, reference, vr_cmd, theta_integral)
        if mode == "orientation":
            theta_integral += e_theta * cfg.dt
    if not (math.isfinite(v) and math.isfinite(omega)):
        # Never pass a non-finite command to the wheels; stop and say so.
        events.append(Event("nonfinite_command", obs.t, cfg.id, f"mode {mode}: ({v}, {omega}) replaced by (0, 0)"))
        v, omega = 0.0, 0.0
    v, omega = _limit(v, cfg.v_max), _limit(omega, cfg.omega_max)
    if mode != state.mode:
        events.append(Event("mode", obs.t, cfg.id, f"{state.mode} -> {mode}: {reason}"))
    new_state = AgentState(mode, leaders, sup_state, theta_integral, heard)
    command = Command(cfg.id, obs.tick, v, omega, mode)
    broadcast = Broadcast(cfg.id, obs.tick, obs.t, pose[0], pose[1], pose[2], v, omega, cfg.priority, mode, leaders)
    return AgentOutput(new_state, command, broadcast, tuple(events))
