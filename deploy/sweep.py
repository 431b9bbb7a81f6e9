"""`formation sweep`: contact-free and converged rates over random starts, crossed with a grid of channel faults.

Every trial draws the followers' start poses and headings at random (seeded) and runs the scenario in
process. Without `--vary` the rates are the scenario's own; each `--vary KIND.KEY=V1,V2,...` adds a channel
fault on every link at each grid value, and every grid point runs the same trials (the same starts, the same
seeds). The in-process run is the lockstep run (tested byte for byte), so these are the rates of the
distributed system under the same channel.

The document depends only on the scenario, the overrides, the grid, the number of trials and the seed (and
a `wall_time`): trial k of every grid point always gets the same starts and the same seed, and the results
are gathered in trial order whichever executor ran them, local processes or a Dask cluster.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.analysis.progress import Progress
from formation.protocol.errors import FormationError, ScenarioError
from formation.protocol.stop import STOP
from formation.world.faults import CHANNEL, KINDS, P, number_text, parse_fault_text, refuse_process_faults

Z95 = 1.959963984540054
"""The normal quantile of a two-sided 95 % interval."""


@dataclass(frozen=True, slots=True)
class Axis:
    kind: str
    key: str
    values: tuple[float, ...]

    @property
    def label(self) -> str:
        return f"{self.kind}.{self.key}"


def parse_axis(text: str) -> Axis:
    """`KIND.KEY=V1,V2,...` (a channel fault's key and its values)."""
    name, sep, values = text.partition("=")
    kind, dot, key = name.partition(".")
    if not sep or not dot:
        raise ScenarioError("--vary", text, "must be KIND.KEY=V1,V2,... (e.g. loss.p=0,0.1,0.3)")
    numeric = {k.name: [x.name for x in k.keys if x.numeric] for k in KINDS.values() if k.acts_in == CHANNEL}
    if key not in numeric.get(kind, ()):
        choices = ", ".join(f"{k}.{x}" for k, keys in numeric.items() for x in keys)
        raise ScenarioError("--vary", name, f"must be a numeric key of a channel fault ({choices})")
    try:
        numbers = tuple(float(v) for v in values.split(","))
    except ValueError:
        raise ScenarioError("--vary", name, f"values must be numbers, got {values!r}") from None
    return Axis(kind, key, numbers)


def _faults(axes: Sequence[Axis], point: tuple[float, ...]) -> list[str]:
    grouped: dict[str, list[tuple[str, float]]] = {}
    for axis, value in zip(axes, point, strict=True):
        grouped.setdefault(axis.kind, []).append((axis.key, value))
    out = []
    for kind, items in grouped.items():
        # A fault whose only key is a probability, at 0, changes nothing; leaving it out keeps the baseline exact.
        if [key.name for key in KINDS[kind].keys] == [P.name] and all(value == 0.0 for _, value in items):
            continue
        out.append(" ".join([kind, *(f"{key}={number_text(value)}" for key, value in items)]))
    return out


@dataclass(frozen=True, slots=True)
class Job:
    """One trial at one grid point: everything a worker needs, as plain data (it pickles to any executor)."""

    text: str
    """The scenario file's text."""
    source: str
    overrides: tuple[str, ...]
    faults: tuple[str, ...]
    seed: int
    trial: int
    engine: str = "python"
    """The engine the worker must be running (deploy/compiled.py); a mismatch is an error, never a silent fallback."""


def trial(job: Job) -> tuple[bool, bool, float]:
    """Run one trial: (contact-free, converged, minimum separation)."""
    from formation.deploy.compiled import require_engine
    from formation.deploy.generate import random_starts
    from formation.deploy.scenario import scenario_from_text
    from formation.deploy.simulate import simulate

    hint = "a compiled build on PYTHONPATH? give the same --engine, or unset PYTHONPATH"
    require_engine(job.engine, "a sweep worker", hint)

    base = scenario_from_text(job.text, job.source, Path(job.source).stem, job.overrides)
    starts = random_starts(base, job.seed, job.trial)
    placed = [f"robots.{rid}.pose=[{x!r}, {y!r}, {th!r}]" for rid, (x, y, th) in starts.items()]
    run_seed = f"run.seed={job.seed * 1_000_003 + job.trial}"
    scenario = scenario_from_text(
        job.text, job.source, Path(job.source).stem, [*job.overrides, *placed, run_seed], None, job.faults
    )
    doc = simulate(scenario).summary()
    return doc["contacts"] == 0, bool(doc["converged"]), float(doc["min_separation"])


def wilson(successes: int, trials: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of a rate: honest at 0 % and 100 % and for few trials."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    z2 = Z95 * Z95
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = Z95 * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    # At 0 and at n successes an end is exactly 0 or 1; floating point would leave it a hair inside.
    return (0.0 if successes == 0 else centre - half), (1.0 if successes == trials else centre + half)


Executor = Callable[[Callable[[Job], tuple[bool, bool, float]], list[Job]], Iterable[tuple[bool, bool, float]]]


def _worker() -> None:
    """A worker leaves SIGINT to the parent (a terminal's Ctrl-C reaches the whole process group)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _trials(fn: Callable[[Job], tuple[bool, bool, float]], jobs: list[Job]) -> list[tuple[bool, bool, float]]:
    """One worker call: a chunk of trials."""
    return [fn(job) for job in jobs]


class WorkerLost(FormationError, RuntimeError):
    """A local sweep worker died (killed, or out of memory) before its trials were done."""


def local_executor(workers: int = 2, build: Path | None = None) -> Executor:
    """Trials in this machine's processes (spawned: zenoh-free, fork-free), in chunks, results in job order. A
    worker that dies ends the sweep with `WorkerLost` rather than leaving it waiting for trials that never come.

    With `build` (a compiled build, deploy/compiled.py) the workers start with it first on their import path."""

    def run(fn: Callable[[Job], tuple[bool, bool, float]], jobs: list[Job]) -> Iterable[tuple[bool, bool, float]]:
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker)
        finished = False
        try:
            # A spawned worker takes its import path from this process's sys.path when it starts, and the pool
            # starts its workers as the first chunks are submitted: the build is on the path for exactly that moment.
            if build is not None:
                sys.path.insert(0, str(build))
            size = max(1, len(jobs) // (workers * 16))
            try:
                # Submitted here, not by `map`, whose iterator cancels what is left when the sweep stops early: that
                # races with the pool failing the futures of the killed workers, and its thread prints a traceback.
                chunks = [pool.submit(_trials, fn, jobs[i : i + size]) for i in range(0, len(jobs), size)]
            finally:
                if build is not None:
                    sys.path.remove(str(build))
            for chunk in chunks:
                yield from chunk.result()
            finished = True
        except BrokenProcessPool as exc:
            STOP.check()  # the workers died of the signal that stops this sweep too (a whole process group's)
            raise WorkerLost(
                f"a sweep worker died before its trials were done (killed, or out of memory): {exc}"
            ) from exc
        finally:
            if not finished:  # interrupted, failed or abandoned: the trials in flight are not waited for
                for process in list((pool._processes or {}).values()):  # public from Python 3.14: terminate_workers()
                    process.terminate()
            # Not cancel_futures: the pool then fails the futures of the killed workers itself (cancelling them first
            # races with that, and its thread prints an InvalidStateError).
            pool.shutdown(wait=True)

    return run


def dask_executor(address: str) -> Executor:
    """Trials on a Dask distributed cluster (the optional extra `formation[cluster]`), results in job order."""
    try:
        from distributed import Client
    except ImportError:
        raise ScenarioError(
            "--scheduler", address, "needs the Dask distributed package: pip install 'formation[cluster]'"
        ) from None

    def run(fn: Callable[[Job], tuple[bool, bool, float]], jobs: list[Job]) -> Iterable[tuple[bool, bool, float]]:
        with Client(address, timeout="30s") as client:
            futures = client.map(fn, jobs, pure=False)
            for future in futures:
                yield future.result()

    return run


def sweep(
    path: str,
    axes: Sequence[Axis],
    trials: int,
    overrides: Sequence[str] = (),
    seed: int = 0,
    executor: Executor | None = None,
    engine: str = "python",
    faults: Sequence[str] = (),
) -> dict[str, Any]:
    """Rates per grid point (one point, the scenario itself, without axes), each with the channel `faults` (--fault
    specs) added to every trial. Bad input (the file, an override, a process fault, an axis given twice, a value its
    fault refuses such as loss.p=2) is refused here, before any trial, rather than in a worker."""
    from formation.deploy.scenario import load_scenario
    from formation.deploy.simulate import refuse_beyond_memory

    labels = [a.label for a in axes]
    for label in labels:
        if labels.count(label) > 1:  # the second would silently replace the first in every grid point's fault
            raise ScenarioError("--vary", label, "is given twice: give one axis per key, with all its values")
    scenario = load_scenario(path, overrides, faults=faults)
    refuse_process_faults(scenario.faults, "sweep")
    refuse_beyond_memory(scenario)  # each trial holds its ground truth in its worker: said before any starts
    text = Path(path).read_text(encoding="utf-8")
    points = list(itertools.product(*(a.values for a in axes)))
    varied = [tuple(_faults(axes, point)) for point in points]
    for plan in varied:
        for spec in plan:
            parse_fault_text(spec, "--vary", scenario.ids)
    plans = [(*faults, *plan) for plan in varied]
    jobs = [Job(text, path, tuple(overrides), plan, seed, k, engine) for plan in plans for k in range(trials)]
    progress = Progress("sweep", len(jobs))
    results: list[tuple[bool, bool, float]] = []
    for result in (executor or local_executor())(trial, jobs):
        results.append(result)
        progress.advance()
    progress.done()
    rows = []
    for n, (point, plan) in enumerate(zip(points, plans, strict=True)):
        chunk = results[n * trials : (n + 1) * trials]
        free, conv = sum(c for c, _, _ in chunk), sum(v for _, v, _ in chunk)
        both = sum(c and v for c, v, _ in chunk)
        rows.append(
            {
                **{a.label: v for a, v in zip(axes, point, strict=True)},
                "faults": list(plan),
                "contact_free": free / trials,
                "contact_free_95": list(wilson(free, trials)),
                "converged": conv / trials,
                "converged_95": list(wilson(conv, trials)),
                "both": both / trials,
                "both_95": list(wilson(both, trials)),
                "min_separation": min(m for _, _, m in chunk),
            }
        )
    return {"scenario": path, "trials": trials, "seed": seed, "axes": [a.label for a in axes], "rows": rows}


def heatmap(doc: dict[str, Any], axes: Sequence[Axis], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 4.5))
    if len(axes) == 1:
        grid = np.array([[r["both"] for r in doc["rows"]]])
        ylabels = [""]
    else:
        a = axes[0]
        grid = np.array([[r["both"] for r in doc["rows"] if r[a.label] == va] for va in a.values])
        ylabels = [f"{v:g}" for v in a.values]
    xs = axes[-1].values
    image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="RdYlGn", origin="lower", aspect="auto")
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_yticks(range(len(ylabels)), ylabels)
    ax.set_xlabel(axes[-1].label)
    if len(axes) > 1:
        ax.set_ylabel(axes[0].label)
    for (i, j), value in np.ndenumerate(grid):
        ax.text(j, i, f"{100 * value:.0f}%", ha="center", va="center", fontsize=9)
    fig.colorbar(image, ax=ax, label="contact-free and converged")
    ax.set_title(f"{Path(doc['scenario']).stem}: {doc['trials']} random starts per cell")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
