"""The stuck rule: no progress for stuck_time, released after `release` metres gained."""

from __future__ import annotations

from formation.agents.progress import Progress, ProgressParams, advance

P = ProgressParams(stuck_time=10.0, step=1.0, release=5.0)


def run(distances: list[float], dt: float = 1.0) -> list[Progress]:
    state, out = Progress(), []
    for k, d in enumerate(distances):
        state = advance(P, state, k * dt, d, near=0.5)
        out.append(state)
    return out


def test_a_robot_that_does_not_come_closer_for_stuck_time_is_stuck() -> None:
    states = run([50.0] * 9 + [49.5] * 3)  # half a metre is not progress
    assert not states[9].stuck and states[10].stuck and states[10].stuck_at == 50.0


def test_progress_resets_the_clock_and_release_needs_the_release_distance() -> None:
    moving = run([50.0 - 1.5 * k for k in range(30)])
    assert not any(s.stuck for s in moving)
    stuck = run([50.0] * 11 + [47.0, 46.0, 44.0])
    assert [s.stuck for s in stuck[10:]] == [True, True, True, False]  # freed once 5 m closer than 50


def test_a_robot_in_its_slot_is_never_stuck() -> None:
    assert not any(s.stuck for s in run([0.2] * 30))
