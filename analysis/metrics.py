"""The run metrics: one implementation, used by `formation simulate` and by the log analysis.

Everything is computed from ground truth: the true poses of every robot at every tick, the mode each
robot reported for that tick, and which robot was the reference.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import chain
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from formation.agents.geometry import slot_point
from formation.agents.progress import Progress, ProgressParams, advance
from formation.protocol.body import Body
from formation.protocol.errors import InputError
from formation.protocol.messages import MODES, Truth
from formation.protocol.unicycle import wrap_angle

if TYPE_CHECKING:
    from formation.deploy.scenario import Scenario

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
MODE_CODE = {mode: code for code, mode in enumerate(MODES)}


@dataclass(frozen=True)
class Trajectory:
    """Ground truth of a run, one row per tick: poses[t, robot] = (x, y, theta)."""

    ids: tuple[str, ...]
    dt: float
    ticks: IntArray
    poses: FloatArray
    modes: IntArray
    reference: IntArray
    offsets: dict[str, tuple[float, float]]
    failed: frozenset[str] = frozenset()
    commands: FloatArray | None = None
    """commands[t, robot] = (v, omega) the motors applied during the tick."""
    saturated: npt.NDArray[np.bool_] | None = None
    """saturated[t, robot]: the motors could not follow the robot's command."""

    @property
    def times(self) -> FloatArray:
        return self.ticks.astype(np.float64) * self.dt

    def until(self, t: float) -> Trajectory:
        """The first part of the run, up to time t."""
        rows = self.times <= t + 1e-9
        return Trajectory(
            self.ids, self.dt, self.ticks[rows], self.poses[rows], self.modes[rows], self.reference[rows],
            self.offsets, self.failed,
            None if self.commands is None else self.commands[rows],
            None if self.saturated is None else self.saturated[rows],
        )  # fmt: skip

    @classmethod
    def from_truth(
        cls, truths: Sequence[Truth], dt: float, offsets: dict[str, tuple[float, float]], priorities: dict[str, int]
    ) -> Trajectory:
        """The trajectory of a run from its ground-truth messages, in tick order (the simulator's and the logs').

        The reference at each tick is the live robot of highest priority (lowest number): the robot every
        follower chooses once the previous reference has failed.
        """
        if not truths:
            raise ValueError("a run needs at least one ground-truth message")
        ids = truths[0].ids
        n, rows = len(ids), len(truths)
        shapes = ((len(g.ids), len(g.poses), len(g.commands), len(g.modes), len(g.saturated) or n) for g in truths)
        if any(shape != (n,) * 5 for shape in shapes):
            raise ValueError("every ground-truth message of a run must list the same robots, one pose each")
        flat = chain.from_iterable
        last = truths[-1]
        order = [priorities[rid] for rid in ids]
        # The live set changes only when a robot fails: work the reference out once per distinct set.
        reference_by_live = {live: reference_of(live, order) for live in {g.live for g in truths}}
        none = (False,) * n
        return cls(
            ids=ids,
            dt=dt,
            ticks=np.fromiter((g.tick for g in truths), np.int64, count=rows),
            poses=np.fromiter(flat(flat(g.poses for g in truths)), np.float64, count=rows * n * 3).reshape(rows, n, 3),
            modes=np.fromiter(
                map(MODE_CODE.__getitem__, flat(g.modes for g in truths)), np.int64, count=rows * n
            ).reshape(rows, n),
            reference=np.fromiter((reference_by_live[g.live] for g in truths), np.int64, count=rows),
            offsets=offsets,
            failed=frozenset(rid for rid, live in zip(ids, last.live, strict=True) if not live),
            commands=np.fromiter(flat(flat(g.commands for g in truths)), np.float64, count=rows * n * 2).reshape(
                rows, n, 2
            ),
            saturated=np.fromiter(flat(g.saturated or none for g in truths), bool, count=rows * n).reshape(rows, n),
        )


def reference_of(live: Sequence[bool], priorities: Sequence[int]) -> int:
    """Which robot is the reference at a tick: the live one of highest priority (lowest number), the one every
    follower turns to once the previous reference has failed (the first robot when none is live)."""
    best = 0
    for i, (alive, p) in enumerate(zip(live, priorities, strict=True)):
        if alive and (not live[best] or p < priorities[best]):
            best = i
    return best


@dataclass(frozen=True, slots=True)
class MetricParams:
    body: Body
    tolerance: float
    progress: ProgressParams = field(default_factory=ProgressParams)

    @classmethod
    def of(cls, scenario: Scenario) -> MetricParams:
        return cls(scenario.body, scenario.run.tolerance, scenario.progress)


def slot_errors(traj: Trajectory, rid: str) -> tuple[FloatArray, FloatArray]:
    """(dx, dy, dtheta) = reference pose - follower pose per tick for follower rid, and its slot error."""
    i = traj.ids.index(rid)
    rows = np.arange(len(traj.ticks))
    ref = traj.poses[rows, traj.reference]
    own = traj.poses[:, i]
    r, l = traj.offsets[rid]
    slot_x, slot_y = slot_point(ref[:, 0], ref[:, 1], np.cos(ref[:, 2]), np.sin(ref[:, 2]), r, l)
    error = np.hypot(own[:, 0] - slot_x, own[:, 1] - slot_y)
    delta = ref - own
    delta[:, 2] = wrap_angle(delta[:, 2])
    return delta, error


def pair_distances(poses: FloatArray) -> tuple[FloatArray, list[tuple[int, int]]]:
    n = poses.shape[1]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if not pairs:
        return np.zeros((poses.shape[0], 0)), pairs
    a, b = np.array(pairs).T
    # np.take along the robot axis of contiguous x and y columns: 3x the speed of poses[:, a, 0], same values.
    x, y = np.ascontiguousarray(poses[:, :, 0]), np.ascontiguousarray(poses[:, :, 1])
    dist: FloatArray = np.hypot(
        np.take(x, a, axis=1) - np.take(x, b, axis=1), np.take(y, a, axis=1) - np.take(y, b, axis=1)
    )
    return dist, pairs


def entries(
    dist: FloatArray, inside: Callable[[FloatArray], npt.NDArray[np.bool_]], before: npt.NDArray[np.bool_] | None = None
) -> IntArray:
    """(tick, pair) of each time a pair entered a region (`body.unsafe`, `body.contact`); a pair already
    inside at the first tick counts, unless `before` (the row before this block) says it already was."""
    now = inside(dist)
    first = now[:1] if before is None else now[:1] & ~before[None, :]
    found: IntArray = np.argwhere(np.vstack([first, now[1:] & ~now[:-1]]))
    return found


BLOCK_FLOATS = 4_000_000
"""Pair distances are worked out this many at a time (32 MB), so that 100 robots over a long run fit."""


def pair_blocks(poses: FloatArray) -> Iterator[tuple[int, FloatArray, list[tuple[int, int]]]]:
    """(first tick, distances[tick, pair], pairs) over the run, in blocks of ticks that bound the memory."""
    n = poses.shape[1]
    rows = max(1, BLOCK_FLOATS // max(1, n * (n - 1) // 2))
    for start in range(0, poses.shape[0], rows):
        dist, pairs = pair_distances(poses[start : start + rows])
        yield start, dist, pairs


AXES = ("dx", "dy", "dtheta")


def window_rows(traj: Trajectory, window: tuple[float, float] | None) -> npt.NDArray[np.bool_]:
    """The ticks of the steady-state window (default: the second half of the run); a window given must hold one."""
    times = traj.times
    if window is not None:
        return window_ticks(times, window)
    duration = float(times[-1] + traj.dt) if len(times) else 0.0
    return _between(times, duration / 2.0, duration)


def window_ticks(times: FloatArray, window: tuple[float, float]) -> npt.NDArray[np.bool_]:
    """Which of the run's tick `times` lie in `window` (s). InputError if none: every statistic over it would be nan."""
    rows = _between(times, *window)
    if not rows.any():
        span = f"from {times[0]:g} to {times[-1]:g} s" if len(times) else "none"
        raise InputError(f"--window {window[0]:g} {window[1]:g}: holds no tick of the run (its ticks: {span})")
    return rows


def _between(times: FloatArray, lo: float, hi: float) -> npt.NDArray[np.bool_]:
    rows: npt.NDArray[np.bool_] = (times >= lo - 1e-9) & (times <= hi + 1e-9)
    return rows


def following_rows(traj: Trajectory, rid: str, window: tuple[float, float] | None) -> npt.NDArray[np.bool_]:
    """The window's ticks at which follower rid was following (not itself the reference)."""
    rows: npt.NDArray[np.bool_] = window_rows(traj, window) & (traj.reference != traj.ids.index(rid))
    return rows


def steady_stats(traj: Trajectory, rid: str, window: tuple[float, float] | None) -> dict[str, dict[str, float]]:
    """Section 5.2's quantities for follower rid: per axis (dx, dy, dtheta) the mean and the peak-to-peak
    amplitude over the window, skipping the ticks where rid was itself the reference."""
    delta, _ = slot_errors(traj, rid)
    rows = following_rows(traj, rid, window)
    out = {}
    for a, axis in enumerate(AXES):
        values = delta[rows, a]
        out[axis] = (
            {"mean": float(values.mean()), "amplitude": float(values.max() - values.min())}
            if values.size
            else {"mean": math.nan, "amplitude": math.nan}
        )
    return out


def summarize(traj: Trajectory, params: MetricParams, window: tuple[float, float] | None = None) -> dict[str, Any]:
    """The metric fields of the summary document (docs/scenarios.md, "The summary document")."""
    times = traj.times
    body = params.body
    out: dict[str, Any] = {
        "min_separation": math.inf, "min_separation_pair": [], "min_separation_time": 0.0, "contacts": 0,
        "unsafe_time": 0.0,
    }  # fmt: skip
    previous = None
    unsafe_ticks = 0
    for start, dist, pairs in pair_blocks(traj.poses):
        if not pairs:
            break
        flat = int(np.argmin(dist))
        tick, pair = divmod(flat, len(pairs))
        if dist[tick, pair] < out["min_separation"]:
            i, j = pairs[pair]
            out["min_separation"] = float(dist[tick, pair])
            out["min_separation_pair"] = sorted([traj.ids[i], traj.ids[j]])
            out["min_separation_time"] = float(times[start + tick])
        out["contacts"] += len(entries(dist, body.contact, previous))
        previous = body.contact(dist[-1])
        unsafe_ticks += int(body.unsafe(dist).any(axis=1).sum())
    out["unsafe_time"] = float(unsafe_ticks * traj.dt)
    robots: dict[str, Any] = {}
    steady: dict[str, Any] = {}
    converged = True
    changes = np.flatnonzero(traj.reference[1:] != traj.reference[:-1]) + 1
    out["reference_changes"] = [
        {"time": float(times[i]), "from": traj.ids[traj.reference[i - 1]], "to": traj.ids[traj.reference[i]]}
        for i in changes
    ]
    final_reference = int(traj.reference[-1]) if len(traj.reference) else -1
    for k, rid in enumerate(traj.ids):
        codes = traj.modes[:, k]
        used = sorted(set(codes.tolist()))  # not np.unique: it imports numpy.ma, 7 ms of a simulate
        entry: dict[str, Any] = {
            "final_error": 0.0,
            "settling_time": None,
            "mode_switches": int(np.count_nonzero(codes[1:] != codes[:-1])),
            "modes_used": [MODES[c] for c in used],
            "status": "failed" if rid in traj.failed else "ok",
            "saturated_ticks": int(traj.saturated[:, k].sum()) if traj.saturated is not None else 0,
        }
        if rid in traj.offsets:
            steady[rid] = steady_stats(traj, rid, window)
        if rid in traj.offsets and k == final_reference:
            entry["status"] = "reference"
        elif rid in traj.offsets:
            _, error = slot_errors(traj, rid)
            final = float(error[-1])
            entry["final_error"] = final
            if final <= params.tolerance:
                bad = np.flatnonzero((error > params.tolerance) | (traj.reference == k))
                entry["settling_time"] = float(times[bad[-1] + 1]) if bad.size else float(times[0])
            elif rid not in traj.failed:
                converged = False
                if stuck_at_end(params, times, error, traj.reference != k):
                    entry["status"] = "stuck"
        robots[rid] = entry
    out["converged"] = converged
    out["saturated_ticks"] = sum(r["saturated_ticks"] for r in robots.values())
    out["robots"] = robots
    out["steady"] = steady
    return out


def stuck_at_end(params: MetricParams, times: FloatArray, error: FloatArray, following: npt.NDArray[np.bool_]) -> bool:
    """Whether the robots' own stuck rule, applied to the true slot error, says stuck at the last tick."""
    state = Progress()
    for t, e, f in zip(times.tolist(), error.tolist(), following.tolist(), strict=True):
        if f:
            state = advance(params.progress, state, t, e, params.tolerance)
    return state.stuck


def controller_label(scenario: Scenario) -> str:
    """The followers' law family: one name, "mixed", or "none" for a leader alone."""
    kinds = sorted({r.controller for r in scenario.followers})
    return kinds[0] if len(kinds) == 1 else ("mixed" if kinds else "none")


def summary_document(
    scenario: Scenario, traj: Trajectory, wall_time: float | None, window: tuple[float, float] | None = None
) -> dict[str, Any]:
    """The summary of a run, as `formation simulate`, `run` and `analyze` print it; wall_time None: not known (a log
    cut short before the world's stats)."""
    doc: dict[str, Any] = {
        "scenario": scenario.name,
        "duration": scenario.run.duration,
        "dt": scenario.run.dt,
        "controller": controller_label(scenario),
        "ticks": len(traj.ticks),
        "wall_time": wall_time,
    }
    doc.update(summarize(traj, MetricParams.of(scenario), window))
    return doc
