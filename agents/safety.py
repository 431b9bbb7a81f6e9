"""The decentralised safety layer: the last word on every command, whatever the mode and the priority.

The paper's reactive modes make the lower-priority robot yield; with bounded inputs they cannot always
open a gap in time (many robots, a robot boxed in, a fast one from behind). This layer keeps every pair
at least `stop_distance = 2D + margin` apart under one rule that each robot applies to itself, on
received data only: **within the guard, a robot closes in on a neighbour by at most half of the gap that
is left above the stop distance, per tick** (all of it for a failed robot, which stands still).

Why it holds: over one tick robot i moves by its chord a_i and j by a_j; with u the unit vector from j to
i, the new distance is at least d + a_i.u - a_j.u (the distance from j to i grows with any motion across
the line), and each term is bounded by half of (d - stop_distance - e), so the pair ends at least
`stop_distance + e` apart. `e` covers what i cannot know of j: the commands j gave after the broadcast i
holds (age minus the one tick every broadcast takes), at the top speed the motors allow. With
acceleration limits a robot cannot stop at once, so the gap also keeps both robots' stopping distances.

The rule constrains only v: turning on the spot never moves the control point, and v = 0 always meets
it (without acceleration limits), so a safe command always exists. Because it binds only when the
reactive modes have already failed to keep 2(D + d), it slows a higher-priority robot only when a
lower-priority one could not get out of its way in time. docs/reactive.md has the measurements.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from formation.agents.supervisor import Peer, is_obstacle
from formation.protocol.body import Body, Limits
from formation.protocol.frozen import fast_frozen_inits
from formation.protocol.unicycle import wrap_angle

SLIDE_TIME = 0.5
"""Seconds in which a held-back robot turns to the tangent of the neighbour holding it."""
SLIDE_OUTWARD = math.radians(10.0)
"""How far beyond the tangent, away from the neighbour, a held-back robot aims."""


@dataclass(frozen=True, slots=True)
class SafetyParams:
    enabled: bool = True
    margin: float = 0.3
    """Metres above 2D that every pair keeps: the stop distance is 2D + margin."""

    def scaled(self, factor: float) -> SafetyParams:
        """The same with its distance times `factor` (`Body.scale`: the margin for robots of another size)."""
        return SafetyParams(self.enabled, self.margin * factor)


@dataclass(frozen=True, slots=True)
class Guarded:
    v: float
    omega: float
    binding: str
    """The neighbour whose gap limited v ("" when the command was left as it was)."""


def _speed_bounds(
    params: SafetyParams,
    body: Body,
    limits: Limits,
    dt: float,
    pose: tuple[float, float, float],
    v: float,
    omega: float,
    peers: Sequence[Peer],
) -> tuple[float, str, float, str, tuple[float, float]]:
    """The interval of forward speeds (low, its binder, high, its binder) that keeps the rule at this omega,
    and the unit vector away from the neighbour that binds the side `v` is on."""  # fmt: skip
    x, y, th = pose
    half = 0.5 * omega * dt
    chord = dt * (1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half)
    # The displacement this tick is v * (gx, gy): the exact arc's chord under (v, omega).
    gx, gy = chord * math.cos(th + half), chord * math.sin(th + half)
    stop = body.contact_distance + params.margin
    own_stop = limits.stopping_distance(v, dt)
    top = limits.v_max
    step = abs(v) * dt
    low, high, low_id, high_id = -math.inf, math.inf, "", ""
    low_away, high_away = (0.0, 0.0), (0.0, 0.0)
    for p in peers:
        dx, dy = x - p.x, y - p.y
        d = math.hypot(dx, dy)
        speed = top if top < math.inf else max(abs(p.v), abs(v))
        unknown = max(0.0, p.age - dt) * 2.0 * speed
        peer_stop = limits.stopping_distance(p.v, dt)
        if d - stop - unknown > 2.0 * (step + abs(p.v) * dt) + own_stop + peer_stop:
            continue  # too far for anything this tick to matter
        ux, uy = (dx / d, dy / d) if d > 1e-9 else (math.cos(th), math.sin(th))
        gap = d - stop - unknown - own_stop - peer_stop
        allowed = max(0.0, gap) * (1.0 if is_obstacle(p.rank) and p.v == 0.0 else 0.5)
        away = gx * ux + gy * uy  # d(distance)/dv, to first order
        if away < 0.0 and -away * high > allowed:
            high, high_id, high_away = allowed / -away, p.id, (ux, uy)
        elif away > 0.0 and -away * low > allowed:
            low, low_id, low_away = -allowed / away, p.id, (ux, uy)
    return low, low_id, high, high_id, (high_away if v > 0.0 else low_away)


def guard(
    params: SafetyParams,
    body: Body,
    limits: Limits,
    dt: float,
    pose: tuple[float, float, float],
    v: float,
    omega: float,
    peers: Sequence[Peer],
    steer: bool = True,
) -> Guarded:
    """The command closest to (v, omega) that keeps the rule against every neighbour.

    When the rule holds the robot back to less than half its speed, it also steers (with `steer`): towards the
    tangent of the binding neighbour that lies nearest its direction of travel, so that it slides past instead
    of waiting for the neighbour (which may be waiting for it) to move. The reference on its lead path does not
    steer: the followers yield to it, and it carries the formation's slots with it.
    """
    if not params.enabled or v == 0.0:
        return Guarded(v, omega, "")
    low, low_id, high, high_id, away = _speed_bounds(params, body, limits, dt, pose, v, omega, peers)
    if low <= v <= high:
        return Guarded(v, omega, "")
    binding = high_id if v > high else low_id
    allowed = max(high, 0.0) if v > high else min(low, 0.0)
    if steer and abs(allowed) < 0.5 * abs(v):
        th = pose[2]
        travel = th if v > 0.0 else th + math.pi
        # The two tangents of the binding neighbour's circle; take the one nearer the direction of travel.
        bearing = math.atan2(away[1], away[0])
        tangents = (bearing + 0.5 * math.pi, bearing - 0.5 * math.pi)
        target = min(tangents, key=lambda a: abs(wrap_angle(a - travel)))
        # Aim a little outwards (away from the neighbour) so that sliding opens the gap.
        target += math.copysign(SLIDE_OUTWARD, wrap_angle(bearing - target))
        turn = wrap_angle(target - travel)
        omega = (
            max(-limits.omega_max, min(limits.omega_max, turn / SLIDE_TIME)) if limits.omega_max < math.inf else turn
        )
        low, _, high, _, _ = _speed_bounds(params, body, limits, dt, pose, v, omega, peers)
        allowed = max(high, 0.0) if v > high else (min(low, 0.0) if v < low else v)
    return Guarded(allowed, omega, binding)


fast_frozen_inits(__name__)
