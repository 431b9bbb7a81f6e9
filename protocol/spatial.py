"""Who is near whom: a uniform grid over the plane, so that finding every pair within a radius costs about
one look at each point's own and adjacent cells instead of a look at every pair."""

from __future__ import annotations

import math
from collections.abc import Sequence

BRUTE_FORCE_MAX = 16
"""Up to this many points a look at every pair is cheaper than building the grid (the same answer for finite
coordinates: poses are always finite, the world never integrates a non-finite command)."""


def within(points: Sequence[tuple[float, ...]], radius: float) -> list[list[int]]:
    """For each point, the indices of the other points at most `radius` away (ascending).

    An infinite radius gives every other point. Only the first two coordinates count.
    """
    n = len(points)
    if not math.isfinite(radius):
        return [[j for j in range(n) if j != i] for i in range(n)]
    if n <= BRUTE_FORCE_MAX:
        # Each list fills in ascending order: the j < i from earlier rows, then the j > i of its own row.
        found: list[list[int]] = [[] for _ in range(n)]
        for i in range(n):
            xi, yi = points[i][0], points[i][1]
            for j in range(i + 1, n):
                if math.hypot(points[j][0] - xi, points[j][1] - yi) <= radius:
                    found[i].append(j)
                    found[j].append(i)
        return found
    # Any cell at least the radius wide finds every pair in adjacent cells; a hair wider (relative, and a few
    # ulps of the coordinates), because a rounded distance can be `radius` while the exact gap is wider.
    scale = max((abs(c) for p in points for c in p[:2]), default=0.0)
    cell = max(radius, 1e-6) * (1.0 + 1e-9) + 4.0 * math.ulp(scale)
    grid: dict[tuple[int, int], list[int]] = {}
    keys = []
    for i, p in enumerate(points):
        key = (math.floor(p[0] / cell), math.floor(p[1] / cell))
        keys.append(key)
        grid.setdefault(key, []).append(i)
    found = [[] for _ in range(n)]
    for i, (cx, cy) in enumerate(keys):
        xi, yi = points[i][0], points[i][1]
        near = found[i]
        for gx in (cx - 1, cx, cx + 1):
            for gy in (cy - 1, cy, cy + 1):
                for j in grid.get((gx, gy), ()):
                    if j != i and math.hypot(points[j][0] - xi, points[j][1] - yi) <= radius:
                        near.append(j)
        near.sort()
    return found


def pairs_within(points: Sequence[tuple[float, ...]], radius: float) -> list[tuple[int, int]]:
    """Every pair (i, j), i < j, at most `radius` apart, in ascending order."""
    return [(i, j) for i, near in enumerate(within(points, radius)) for j in near if j > i]


def unlinked(points: Sequence[tuple[float, ...]], radius: float, root: int) -> list[int]:
    """The indices of the points that no chain of points, each at most `radius` from the next, joins to `root`."""
    near = within(points, radius)
    linked, frontier = {root}, [root]
    while frontier:
        for j in near[frontier.pop()]:
            if j not in linked:
                linked.add(j)
                frontier.append(j)
    return [i for i in range(len(points)) if i not in linked]
