"""`formation analyze`: the summary document of a run from its log alone, plus what only a log can tell.

The metric fields are those of `formation simulate` (the same `summarize`, on the logged ground truth);
to them it adds channel statistics, each robot's mode timeline and the contact and unsafe events.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from formation.agents.geometry import slot_point
from formation.analysis.log import RunLog, read_run
from formation.analysis.metrics import (
    AXES,
    MetricParams,
    Trajectory,
    controller_label,
    entries,
    following_rows,
    pair_blocks,
    steady_stats,
    summary_document,
)
from formation.protocol.collector import collector_paused
from formation.protocol.errors import InputError, ScenarioError
from formation.protocol.stats import percentiles
from formation.protocol.unicycle import wrap_angle


class IncompleteLogError(InputError):
    """A log without what a tool needs (no ground truth, no scenario)."""


def scenario_from_log(log: RunLog, extra_overrides: tuple[str, ...] | list[str] = ()) -> Any:
    """The scenario of a run, rebuilt from the scenario text and settings the log carries."""
    from formation.deploy.scenario import scenario_from_text

    if log.scenario_text is None:
        raise IncompleteLogError(f"{log.path}: the log carries no scenario (attachment scenario.toml)")
    source = log.run.get("scenario_source") or str(log.path)
    overrides = [*json.loads(log.run.get("overrides", "[]")), *extra_overrides]
    controller = log.run.get("controller") or None
    faults = json.loads(log.run.get("faults", "[]"))
    try:
        return scenario_from_text(
            log.scenario_text, source, Path(source).stem, overrides, controller, faults, check_formation=False
        )
    except ScenarioError as exc:
        raise ScenarioError(f"{log.path} (scenario {source})", exc.key, exc.problem) from None


def trajectory(log: RunLog, scenario: Any) -> Trajectory:
    if not log.truths:
        raise IncompleteLogError(f"{log.path}: no ground-truth samples (world/truth)")
    return Trajectory.from_truth(log.truths, scenario.run.dt, scenario.offsets, scenario.priorities)


def mode_timeline(traj: Trajectory) -> dict[str, list[dict[str, Any]]]:
    """Per robot, the runs of equal mode: [{mode, from, to}] with times in seconds (to = end of last tick)."""
    from formation.protocol.messages import MODES

    times = traj.times
    end = float(times[-1] + traj.dt)
    out: dict[str, list[dict[str, Any]]] = {}
    for k, rid in enumerate(traj.ids):
        codes = traj.modes[:, k]
        starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
        bounds = [*(float(times[i]) for i in starts), end]
        out[rid] = [
            {"mode": MODES[int(codes[i])], "from": bounds[n], "to": bounds[n + 1]} for n, i in enumerate(starts)
        ]
    return out


def proximity_entries(traj: Trajectory, params: MetricParams) -> list[dict[str, Any]]:
    """Each time a pair came within 2(D + d) (unsafe) or 2D (contact), with both robots' modes then."""
    from formation.protocol.messages import MODES

    events = []
    previous: dict[str, Any] = {"contact": None, "unsafe": None}
    for start, dist, pairs in pair_blocks(traj.poses):
        for level, inside in (("contact", params.body.contact), ("unsafe", params.body.unsafe)):
            for tick, p in entries(dist, inside, previous[level]):
                i, j = pairs[p]
                a, b = traj.ids[i], traj.ids[j]
                row = start + tick
                events.append(
                    {
                        "time": float(traj.times[row]),
                        "kind": level,
                        "pair": [a, b],
                        "distance": float(dist[tick, p]),
                        "modes": {a: MODES[int(traj.modes[row, i])], b: MODES[int(traj.modes[row, j])]},
                    }
                )
            previous[level] = inside(dist[-1])
    return sorted(events, key=lambda e: (e["time"], e["kind"]))


RUN_FIELDS = (
    "wall_time", "latency", "missed_ticks", "missed_on_time", "missed_answered_late", "overruns", "late_commands",
    "late_latency", "publish_lateness",
)  # fmt: skip
"""Summary fields that measure the run, not the motion: only these may differ between a lockstep run and its
simulation."""


def motion_fields(doc: dict[str, Any]) -> dict[str, Any]:
    """A summary without RUN_FIELDS: what a lockstep run and `formation simulate` must agree on exactly."""
    return {k: v for k, v in doc.items() if k not in RUN_FIELDS}


def summary_from_log(
    scenario: Any, log: RunLog, window: tuple[float, float] | None = None, traj: Trajectory | None = None
) -> dict[str, Any]:
    """The summary document of `formation simulate`, computed from a recording (plus the scenario); a run of
    processes adds the world's latency (observation published to command received), its robot-ticks run
    without their command (missed_ticks; missed_on_time: of those, in ticks the world started on time), its
    late starts (overruns, realtime), the commands that came after their tick (late_commands), how late they
    came (late_latency) and how many missed robot-ticks they answered (missed_answered_late), and how long
    after the start of its slot each tick's observations went out (publish_lateness, realtime)."""
    stats = log.stats or {}
    traj = traj if traj is not None else trajectory(log, scenario)
    wall_time: Any = stats.get("wall_time")
    doc = summary_document(scenario, traj, float(wall_time) if _is_number(wall_time) else None, window)
    if stats.get("clock") in ("lockstep", "realtime"):
        doc["latency"] = _read_spread(stats, "latency", ("p50", "p99")) or {"p50": None, "p99": None}
        for name in ("missed_ticks", "missed_on_time", "missed_answered_late", "overruns", "late_commands"):
            count = stats.get(name)
            doc[name] = count if isinstance(count, int) and not isinstance(count, bool) and count >= 0 else 0
        doc["late_latency"] = _read_spread(stats, "late_latency")
        doc["publish_lateness"] = _read_spread(stats, "publish_lateness")
    return doc


def _is_number(value: Any) -> bool:
    """Whether a value of the world's stats sample (untrusted: it comes from the log) is a number."""
    return isinstance(value, float | int) and not isinstance(value, bool)


def _read_spread(
    stats: dict[str, Any], name: str, qs: tuple[str, ...] = ("p50", "p99", "max")
) -> dict[str, float | None] | None:
    """A {p50, p99, max} entry of the world's stats sample (world.model's `_spread`), None unless it is a map of
    numbers or nulls."""
    entry = stats.get(name)
    if not isinstance(entry, dict):
        return None
    values = {q: entry.get(q) for q in qs}
    if not all(v is None or _is_number(v) for v in values.values()):
        return None
    return {q: None if v is None else float(v) for q, v in values.items()}


def analyze(path: str | Path, window: tuple[float, float] | None = None) -> dict[str, Any]:
    """The analysis document of a log (README, "formation analyze")."""
    with collector_paused():  # the whole way: the log's objects die with this call, before any collection
        return _analyze(path, window)


def _analyze(path: str | Path, window: tuple[float, float] | None) -> dict[str, Any]:
    log = read_run(path)
    scenario = scenario_from_log(log)
    traj = trajectory(log, scenario)
    doc = summary_from_log(scenario, log, window, traj)
    ticks = [g.tick for g in log.truths]
    doc["log"] = {
        "path": str(log.path),
        "complete": log.complete,
        "clock": log.run.get("clock", ""),
        "messages": sum(log.counts.values()),
        "invalid": log.invalid,
        "damaged_chunks": log.damaged_chunks,
        "truth_ticks_missing": int(ticks[-1] + 1 - len(ticks)),
        "warning": None
        if log.complete
        else f"unfinished log: read up to its last complete chunk, {len(ticks)} of {scenario.run.ticks} ticks",
    }
    doc["channels"] = {topic: {"messages": n} for topic, n in sorted(log.counts.items(), key=lambda item: item[0])}
    doc["links"] = {
        rid: {
            "unanswered_observations": log.unanswered.get(rid, 0),
            "latency": percentiles(log.latencies.get(rid, [])),
            "late_answers": len(log.late_latencies.get(rid, [])),
        }
        for rid in sorted(set(log.unanswered) | set(log.latencies) | set(log.late_latencies))
    }
    doc["modes"] = mode_timeline(traj)
    doc["events"] = proximity_entries(traj, MetricParams.of(scenario))
    return doc


def steady_state(
    traj: Trajectory, window: tuple[float, float] | None, slot_angles: dict[str, float] | None = None
) -> dict[str, dict[str, dict[str, float]]]:
    """Per follower and axis: `steady_stats` (the summary's steady-state means and amplitudes) plus the ideal
    value, the slot offset turned by the reference heading, averaged over the same ticks; the ideal heading
    difference is -phi, the follower's `slot_angle` (0 unless the lead turns)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    rows = np.arange(len(traj.ticks))
    for rid, (r, l) in traj.offsets.items():
        sel = following_rows(traj, rid, window)
        ref_theta = traj.poses[rows, traj.reference, 2][sel]
        # The slot relative to the reference: dx = x_r - x_slot, dy = y_r - y_slot.
        sx, sy = slot_point(0.0, 0.0, np.cos(ref_theta), np.sin(ref_theta), r, l)
        phi = (slot_angles or {}).get(rid, 0.0)
        # No tick to average (it was the reference all through the window): nan, as steady_stats says.
        dx, dy = (-float(np.mean(sx)), -float(np.mean(sy))) if sel.any() else (math.nan, math.nan)
        ideal = {"dx": dx, "dy": dy, "dtheta": float(wrap_angle(-phi))}
        stats = steady_stats(traj, rid, window)
        out[rid] = {axis: {**stats[axis], "ideal": ideal[axis]} for axis in AXES}
    return out


def compare(a: str | Path, b: str | Path, window: tuple[float, float] | None = None) -> dict[str, Any]:
    """Section 5.2 for two logs: per follower and axis, both means against the ideal and both amplitudes."""
    runs = []
    for path in (a, b):
        log = read_run(path)
        scenario = scenario_from_log(log)
        angles = {r.id: scenario.agent_config(r.id).slot_angle for r in scenario.followers}
        runs.append((scenario, steady_state(trajectory(log, scenario), window, angles)))
    rows = []
    for rid in runs[0][1]:
        if rid not in runs[1][1]:
            continue
        for axis in AXES:
            x, y = runs[0][1][rid][axis], runs[1][1][rid][axis]
            err_a, err_b = abs(x["mean"] - x["ideal"]), abs(y["mean"] - y["ideal"])
            rows.append(
                {
                    "robot": rid,
                    "axis": axis,
                    "ideal": x["ideal"],
                    "mean": [x["mean"], y["mean"]],
                    "mean_error": [err_a, err_b],
                    "amplitude": [x["amplitude"], y["amplitude"]],
                    "amplitude_ratio": x["amplitude"] / y["amplitude"] if y["amplitude"] else float("inf"),
                    "mean_error_ratio": err_a / err_b if err_b else float("inf"),
                }
            )
    if not rows:
        raise IncompleteLogError(f"{a} and {b} have no follower in common: there is nothing to compare")
    labels = [f"{Path(p).name} ({controller_label(runs[i][0])})" for i, p in enumerate((a, b))]
    return {"logs": labels, "window": list(window) if window else None, "rows": rows}
