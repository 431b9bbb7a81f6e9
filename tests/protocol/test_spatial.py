"""The spatial grid finds exactly the pairs a look at every pair would."""

from __future__ import annotations

import math

from hypothesis import example, given
from hypothesis import strategies as st

from formation.protocol.spatial import pairs_within, unlinked, within

points = st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200)), max_size=60)


@given(points, st.floats(0.0, 150.0))
@example([(1.0, 0.0), (-3.143688294689588e-76, 0.0)], 1.0)  # rounded distance exactly the radius, cells 2 apart
def test_within_is_the_brute_force_answer(pts: list[tuple[float, float]], radius: float) -> None:
    expected = [[j for j, q in enumerate(pts) if j != i and math.dist(p, q) <= radius] for i, p in enumerate(pts)]
    assert within(pts, radius) == expected
    assert pairs_within(pts, radius) == [(i, j) for i, near in enumerate(expected) for j in near if j > i]


def test_an_infinite_radius_reaches_everyone() -> None:
    assert within([(0.0, 0.0), (1e6, 0.0), (0.0, -1e6)], math.inf) == [[1, 2], [0, 2], [0, 1]]


@given(points, st.floats(0.0, 150.0))
def test_unlinked_is_what_no_chain_from_the_root_reaches(pts: list[tuple[float, float]], radius: float) -> None:
    if not pts:
        return
    # The fixed point of "within radius of a reached point", by repeated brute force.
    reached = {0}
    while grown := {j for j, q in enumerate(pts) for i in reached if math.dist(pts[i], q) <= radius} - reached:
        reached |= grown
    assert unlinked(pts, radius, 0) == [i for i in range(len(pts)) if i not in reached]


def test_a_chain_links_what_one_hop_cannot() -> None:
    line = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (45.0, 0.0)]
    assert unlinked(line, 10.0, 0) == [3] and unlinked(line, 9.9, 0) == [1, 2, 3] and unlinked(line, 25.0, 0) == []
