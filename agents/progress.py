"""Progress towards the slot, and when a robot is stuck: one rule for the robots and for the metrics.

A robot makes progress when its distance to its slot drops by `step` below the best it has reached. With no
progress for `stuck_time` seconds (and outside `near` of its slot) it is *stuck*, until it has come
`release` metres closer than where it got stuck (or reached its slot). The robots apply this to their own
estimate of their slot and act on it (docs/reactive.md, "Deadlock and livelock"); `formation.analysis`
applies it to ground truth for the summary's `status: "stuck"`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from formation.protocol.frozen import fast_frozen_inits


@dataclass(frozen=True, slots=True)
class ProgressParams:
    stuck_time: float = 20.0
    """Seconds without progress after which a robot is stuck."""
    step: float = 1.0
    """Metres of progress that count."""
    release: float = 10.0
    """Metres a stuck robot must gain, from where it got stuck, to be no longer stuck."""

    def scaled(self, factor: float) -> ProgressParams:
        """The same with its distances times `factor` (`Body.scale`: the rule for robots of another size)."""
        return ProgressParams(self.stuck_time, self.step * factor, self.release * factor)


@dataclass(frozen=True, slots=True)
class Progress:
    best: float = math.inf
    since: float = 0.0
    stuck_at: float = math.nan
    """The best distance when the robot got stuck; NaN while it is not stuck."""

    @property
    def stuck(self) -> bool:
        return not math.isnan(self.stuck_at)


def advance(params: ProgressParams, state: Progress, t: float, distance: float, near: float) -> Progress:
    """The progress state after this tick, at `distance` from the slot (within `near`: where it should be)."""
    if distance <= near:
        return Progress(distance, t)
    best, since = state.best, state.since
    if distance < best - params.step or math.isinf(best):
        best, since = distance, t
    stuck_at = state.stuck_at
    if math.isnan(stuck_at):
        if t - since >= params.stuck_time:
            stuck_at = best
    elif distance < stuck_at - params.release:
        stuck_at, since = math.nan, t
    return Progress(best, since, stuck_at)


fast_frozen_inits(__name__)
