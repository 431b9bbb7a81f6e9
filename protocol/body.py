"""Robot bodies and the distances of Section 2.3: the one definition of "unsafe" and "contact".

Every part that judges a distance (the supervisor's switching, the world's events, the metrics,
`analyze`, the plots and the viewer channels) asks this class, so that at exactly 2(D + d) a mode
switch, the unsafe time and the event list agree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, overload

if TYPE_CHECKING:  # numpy only for the annotations: the robot process never needs it
    import numpy as np
    import numpy.typing as npt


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
