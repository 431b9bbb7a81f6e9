"""Robot bodies and motors: the distances of Section 2.3 (the one definition of "unsafe" and "contact") and
the actuator limits that the world enforces and the robots plan within.

Every part that judges a distance (the supervisor's switching, the world's events, the metrics,
`analyze`, the plots and the viewer channels) asks this class, so that at exactly 2(D + d) a mode
switch, the unsafe time and the event list agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, overload

from formation.protocol.frozen import fast_frozen_inits

if TYPE_CHECKING:  # numpy only for the annotations: the robot process never needs it
    import numpy as np
    import numpy.typing as npt


PAPER_SAFETY_RADIUS = 4.0
"""D + d of the paper's robots (m): the size every default distance of the reactive layer was chosen for."""


@dataclass(frozen=True, slots=True)
class Body:
    """A disc of radius D about the control point, the clearance d and the l-l margin delta."""

    D: float = 3.0
    d: float = 1.0
    delta: float = 0.3

    @property
    def contact_distance(self) -> float:
        """Two bodies touch when their centres are closer than 2D."""
        return 2.0 * self.D

    @property
    def unsafe_distance(self) -> float:
        """(9): a pair is unsafe at rho <= 2(D + d)."""
        return 2.0 * (self.D + self.d)

    @property
    def safety_radius(self) -> float:
        """D + d, the dashed circle of Fig. 3."""
        return self.D + self.d

    @property
    def scale(self) -> float:
        """D + d against the paper's robots: the factor on the default margins, so small robots get small ones."""
        return self.safety_radius / PAPER_SAFETY_RADIUS

    @property
    def clearance(self) -> float:
        """2(D + d) + D + delta, the castor distance that (35)-(38) keep from a leader."""
        return 2.0 * (self.D + self.d) + self.D + self.delta

    @overload
    def unsafe(self, rho: float) -> bool: ...
    @overload
    def unsafe(self, rho: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]: ...
    def unsafe(self, rho: Any) -> Any:
        """(9), for a distance or an array of them."""
        return rho <= self.unsafe_distance

    @overload
    def contact(self, rho: float) -> bool: ...
    @overload
    def contact(self, rho: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]: ...
    def contact(self, rho: Any) -> Any:
        """Bodies overlap, for a distance or an array of them."""
        return rho < self.contact_distance


@dataclass(frozen=True, slots=True)
class Limits:
    """The motors: speed bounds and, optionally, how much the speeds may change per second.

    The world enforces them on every command it integrates (`enforce`); the robots plan within them
    (`scale`, then `enforce`), so that a well-behaved robot's command passes the world unchanged.
    """

    v_max: float = math.inf
    omega_max: float = math.inf
    a_max: float = math.inf
    alpha_max: float = math.inf

    @property
    def bounded(self) -> bool:
        isinf = math.isinf
        return not (isinf(self.v_max) and isinf(self.omega_max) and isinf(self.a_max) and isinf(self.alpha_max))

    def scale(self, v: float, omega: float) -> tuple[float, float]:
        """(v, omega) shrunk by one factor until both fit their bounds: the path's curvature is kept."""
        over = max(abs(v) / self.v_max, abs(omega) / self.omega_max)
        return (v / over, omega / over) if over > 1.0 else (v, omega)

    def clip(self, v: float, omega: float) -> tuple[float, float]:
        """Each speed clamped to its own bound: the robot turns at omega_max and keeps its speed, on a wider path."""
        return _clamp(v, -self.v_max, self.v_max), _clamp(omega, -self.omega_max, self.omega_max)

    def enforce(self, v: float, omega: float, previous: tuple[float, float], dt: float) -> tuple[float, float]:
        """The command the motors can apply this tick: each speed clamped to its bound and to its rate of
        change from the previous tick's applied speeds."""
        v, omega = self.clip(v, omega)
        if self.a_max < math.inf:
            v = _clamp(v, previous[0] - self.a_max * dt, previous[0] + self.a_max * dt)
        if self.alpha_max < math.inf:
            omega = _clamp(omega, previous[1] - self.alpha_max * dt, previous[1] + self.alpha_max * dt)
        return v, omega

    def stopping_distance(self, speed: float, dt: float) -> float:
        """How far a robot at `speed` travels before it stands still, braking at a_max from the next tick."""
        speed = abs(speed)
        if self.a_max == math.inf:
            return 0.0
        return speed * dt + speed * speed / (2.0 * self.a_max)


def _clamp(value: float, low: float, high: float) -> float:
    return low if value < low else (high if value > high else value)


fast_frozen_inits(__name__)
