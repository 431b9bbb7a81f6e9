"""`formation sweep`: contact-free and converged rates over a grid of channel faults on every link.

Each grid point adds channel faults to the scenario (`--vary latency.delay=0,0.1` makes the fault
`latency delay=...` on all links); each trial runs it in process with its own seed (the seed drives loss,
jitter and noise draws). The in-process run is the lockstep run (tested byte for byte), so these rates
are those of the distributed system under the same channel.
"""

from __future__ import annotations

import itertools
import multiprocessing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.analysis.progress import Progress
from formation.protocol.errors import ScenarioError
from formation.world.faults import CHANNEL, KINDS, P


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
        out.append(" ".join([kind, *(f"{key}={value:g}" for key, value in items)]))
    return out


def _worker() -> None:
    """A worker leaves SIGINT to the parent (a terminal's Ctrl-C reaches the whole process group)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _trial(job: tuple[str, list[str], list[str], int]) -> tuple[bool, bool]:
    from formation.deploy.scenario import load_scenario
    from formation.deploy.simulate import simulate

    path, overrides, faults, seed = job
    scenario = load_scenario(path, [*overrides, f"run.seed={seed}"], None, faults)
    doc = simulate(scenario).summary()
    return doc["contacts"] == 0, bool(doc["converged"])


def sweep(
    path: str, axes: Sequence[Axis], trials: int, overrides: Sequence[str] = (), workers: int = 2
) -> dict[str, Any]:
    points = list(itertools.product(*(a.values for a in axes)))
    jobs = [(path, list(overrides), _faults(axes, p), seed) for p in points for seed in range(1, trials + 1)]
    progress = Progress("sweep", len(jobs))
    results: list[tuple[bool, bool]] = []
    with multiprocessing.get_context("spawn").Pool(workers, initializer=_worker) as pool:
        for result in pool.imap(_trial, jobs):
            results.append(result)
            progress.advance()
    progress.done()
    rows = []
    for n, point in enumerate(points):
        chunk = results[n * trials : (n + 1) * trials]
        rows.append(
            {
                **{a.label: v for a, v in zip(axes, point, strict=True)},
                "faults": _faults(axes, point),
                "contact_free": sum(c for c, _ in chunk) / trials,
                "converged": sum(v for _, v in chunk) / trials,
                "both": sum(c and v for c, v in chunk) / trials,
            }
        )
    return {"scenario": path, "trials": trials, "axes": [a.label for a in axes], "rows": rows}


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
    ax.set_title(f"{Path(doc['scenario']).stem}: {doc['trials']} trials per cell")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
