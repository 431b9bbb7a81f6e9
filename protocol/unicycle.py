"""The unicycle model (1), integrated exactly under a zero-order hold.

The world integrates ground truth with it and agents use it to predict where a neighbour is now
from its last broadcast, so both sides share this single copy.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, overload

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt


def arc_step(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
    """Exact solution of x' = v cos(th), y' = v sin(th), th' = omega over dt with (v, omega) held.

    Written with sinc(omega dt / 2) so that omega -> 0 is the straight line with no cancellation.
    """
    half = 0.5 * omega * dt
    # sin(h)/h via its series below 1e-4: the truncation error there is below 1e-17.
    chord = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    step = v * dt * chord
    mid = theta + half
    return x + step * math.cos(mid), y + step * math.sin(mid), theta + 2.0 * half


@overload
def wrap_angle(angle: float) -> float: ...
@overload
def wrap_angle(angle: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
def wrap_angle(angle: Any) -> Any:
    """The angle in [-pi, pi), for one angle or an array of them."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
