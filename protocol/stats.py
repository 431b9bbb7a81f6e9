"""Summary statistics shared by the world's link account, `analyze` and the benchmarks."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


def percentiles(values: Sequence[float] | np.ndarray, qs: Sequence[int] = (50, 99)) -> dict[str, float | None]:
    """{"p50": ..., "p99": ...} of the values (None for each when there are none)."""
    import numpy as np  # here: the processes that only report (robots) never load it

    if len(values) == 0:
        return {f"p{q}": None for q in qs}
    found = np.percentile(np.asarray(values, dtype=np.float64), list(qs))
    return {f"p{q}": float(v) for q, v in zip(qs, found, strict=True)}
