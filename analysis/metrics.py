"""The run metrics: one implementation, used by `formation simulate` and by the log analysis.

Everything is computed from ground truth: the true poses of every robot at every tick, the mode each
robot reported for that tick, and which robot was the reference.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from formation.agents.geometry import slot_point
from formation.protocol.body import Body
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

    @property
    def times(self) -> FloatArray:
        return self.ticks.astype(np.float64) * self.dt

    def until(self, t: float) -> Trajectory:
        """The first part of the run, up to time t."""
        rows = self.times <= t + 1e-9
        return Trajectory(
            self.ids, self.dt, self.ticks[rows], self.poses[rows], self.modes[rows], self.reference[rows],
            self.offsets, self.failed,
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
        n = len(ids)
        poses = np.array([g.poses for g in truths], dtype=np.float64).reshape(len(truths), n, 3)
        modes = np.array([[MODE_CODE[m] for m in g.modes] for g in truths], dtype=np.int64).reshape(len(truths), n)
        last = truths[-1]
        rank = np.array([priorities[rid] for rid in ids])
        live = np.array([g.live for g in truths], dtype=bool).reshape(len(truths), n)
        ranked = np.where(live, rank[None, :], np.iinfo(np.int64).max)
        return cls(
            ids=ids,
            dt=dt,
            ticks=np.array([g.tick for g in truths], dtype=np.int64),
            poses=poses,
            modes=modes,
            reference=np.argmin(ranked, axis=1).astype(np.int64),
            offsets=offsets,
            failed=frozenset(rid for rid, live in zip(ids, last.live, strict=True) if not live),
        )


@dataclass(frozen=True, slots=True)
class MetricParams:
    body: Body
    tolerance: float

    @classmethod
    def of(cls, scenario: Scenario) -> MetricParams:
        return cls(scenario.body, scenario.run.tolerance)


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
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    dist: FloatArray = np.hypot(poses[:, a, 0] - poses[:, b, 0], poses[:, a, 1] - poses[:, b, 1])
    return dist, pairs


def entries(dist: FloatArray, inside: Callable[[FloatArray], npt.NDArray[np.bool_]]) -> IntArray:
    """(tick, pair) of each time a pair entered a region (`body.unsafe`, `body.contact`); a pair already
    inside at the first tick counts."""
    now = inside(dist)
    found: IntArray = np.argwhere(np.vstack([now[:1], now[1:] & ~now[:-1]]))
    return found


AXES = ("dx", "dy", "dtheta")


def window_rows(traj: Trajectory, window: tuple[float, float] | None) -> npt.NDArray[np.bool_]:
    """The ticks of the steady-state window (default: the second half of the run)."""
    times = traj.times
    duration = float(times[-1] + traj.dt) if len(times) else 0.0
    lo, hi = window if window is not None else (duration / 2.0, duration)
    rows: npt.NDArray[np.bool_] = (times >= lo - 1e-9) & (times <= hi + 1e-9)
    return rows


def steady_stats(traj: Trajectory, rid: str, window: tuple[float, float] | None) -> dict[str, dict[str, float]]:
    """Section 5.2's quantities for follower rid: per axis (dx, dy, dtheta) the mean and the peak-to-peak
    amplitude over the window, skipping the ticks where rid was itself the reference."""
    delta, _ = slot_errors(traj, rid)
    rows = window_rows(traj, window) & (traj.reference != traj.ids.index(rid))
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
    dist, pairs = pair_distances(traj.poses)
    out: dict[str, Any] = {}
    if pairs:
        flat = int(np.argmin(dist))
        tick, pair = divmod(flat, len(pairs))
        i, j = pairs[pair]
        out["min_separation"] = float(dist[tick, pair])
        out["min_separation_pair"] = sorted([traj.ids[i], traj.ids[j]])
        out["min_separation_time"] = float(times[tick])
        out["contacts"] = len(entries(dist, body.contact))
        out["unsafe_time"] = float(body.unsafe(dist).any(axis=1).sum() * traj.dt)
    else:
        out.update(
            min_separation=math.inf, min_separation_pair=[], min_separation_time=0.0, contacts=0, unsafe_time=0.0
        )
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
        used = sorted({int(c) for c in np.unique(codes)})
        entry: dict[str, Any] = {
            "final_error": 0.0,
            "settling_time": None,
            "mode_switches": int(np.count_nonzero(codes[1:] != codes[:-1])),
            "modes_used": [MODES[c] for c in used],
            "status": "failed" if rid in traj.failed else "ok",
        }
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
            steady[rid] = steady_stats(traj, rid, window)
        robots[rid] = entry
    out["converged"] = converged
    out["robots"] = robots
    out["steady"] = steady
    return out


def controller_label(scenario: Scenario) -> str:
    kinds = sorted({r.controller for r in scenario.followers})
    return kinds[0] if len(kinds) == 1 else "mixed"


def summary_document(
    scenario: Scenario, traj: Trajectory, wall_time: float, window: tuple[float, float] | None = None
) -> dict[str, Any]:
    """The summary of a run, as `formation simulate`, `run` and `analyze` print it."""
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
