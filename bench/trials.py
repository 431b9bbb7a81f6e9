"""What the random-trial benchmarks (fleet.py, generated.py, random_ics.py) share: their trials run on spawned
processes, the outcome every trial reports, and the closing line and JSON file."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any, TypeVar

Job = TypeVar("Job")


def run_trials(
    trial: Callable[[Job], dict[str, Any]], jobs: Sequence[Job], workers: int, chunksize: int = 1
) -> list[dict[str, Any]]:
    """Every job's result, in order, from `workers` spawned processes (each imports the package afresh)."""
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        return list(pool.map(trial, jobs, chunksize=chunksize))


def outcome(result: Any, doc: dict[str, Any]) -> dict[str, Any]:
    """What every trial reports of its in-process run (a `SimResult` and its summary document): contacts,
    converged, the closest pair, the largest commanded speed, and each follower farther from its slot than the
    scenario's tolerance at the end."""
    tolerance = result.scenario.run.tolerance
    return {
        "contacts": doc["contacts"],
        "converged": doc["converged"],
        "min_separation": doc["min_separation"],
        "max_speed": float(abs(result.commands[:, :, 0]).max()),
        "off_slot": {rid: r["final_error"] for rid, r in doc["robots"].items() if r["final_error"] > tolerance},
    }


def finish(results: list[dict[str, Any]], started: float, workers: int, json_path: str | None) -> None:
    """The closing line (how many trials, how long, on how many processes) and, if asked, every result as JSON."""
    print(f"({len(results)} trials in {time.perf_counter() - started:.0f} s on {workers} processes)")
    if json_path:
        with open(json_path, "w") as out:
            json.dump(results, out)
