"""Fleets from random starts: contact-free and converged rates, minimum separation, worst transient speed.

    python bench/fleet.py [--trials N] [--jobs 2] [--cases n3-column n3-line n9-wedge ...] [--json OUT]

Each trial is a scenario written by `formation scenario` (deploy/generate.py) with its own seed: the
leader at the origin at 2.5 m/s, limits v_max = 2 x lead speed and omega_max = 1 rad/s, followers at
random points of the case's start box with random headings, run in process for the case's duration.
A trial is contact-free with no pair ever closer than 2D, converged with every follower within the
tolerance of its slot at the end. The default trials are the issue's targets: 200 for n = 3, 100 for
n = 9 and n = 30. `--set` applies a scenario override to every trial (e.g. `--set safety.enabled=false`).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from trials import finish, outcome, run_trials


@dataclass(frozen=True)
class Case:
    shape: str
    robots: int
    spacing: float
    scatter: tuple[float, float] | None
    """None: the generator's box, the slots' extent plus a spacing on each side."""
    range: float
    trials: int
    duration: float = 600.0


CASES = {
    "n3-column": Case("column", 3, 15.0, (90.0, 80.0), 80.0, 200),
    "n3-line": Case("line", 3, 10.0, (90.0, 80.0), 80.0, 200),
    "n9-wedge": Case("wedge", 9, 20.0, None, 80.0, 100),
    "n9-grid": Case("grid", 9, 20.0, None, 80.0, 100),
    "n30-wedge": Case("wedge", 30, 20.0, None, 150.0, 100),
    "n30-grid": Case("grid", 30, 20.0, None, 150.0, 100),
}


def trial(job: tuple[str, int, list[str]]) -> dict[str, Any]:
    from formation.deploy.generate import FleetSpec, scenario_toml
    from formation.deploy.scenario import scenario_from_text
    from formation.deploy.simulate import simulate

    name, seed, overrides = job
    case = CASES[name]
    spec = FleetSpec(
        case.shape, case.robots, case.spacing, case.scatter, seed, range=case.range, duration=case.duration
    )
    scenario = scenario_from_text(scenario_toml(spec), f"{name}#{seed}", name, overrides)
    result = simulate(scenario)
    doc = result.summary()
    settled = [doc["robots"][rid]["settling_time"] for rid in doc["steady"]]
    return {
        "case": name,
        "seed": seed,
        **outcome(result, doc),
        "settled": None if None in settled else max(s for s in settled if s is not None),
        "stuck": [rid for rid, r in doc["robots"].items() if r["status"] == "stuck"],
        "stuck_episodes": sum(1 for e in result.events if e.kind == "stuck"),
        "safety_events": sum(1 for e in result.events if e.kind == "safety"),
        "wall_time": result.wall_time,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--trials", type=int, help="trials per case (default: the case's target count)")
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], help="scenario override for every trial")
    parser.add_argument("--json", help="write every trial's result here")
    args = parser.parse_args()
    jobs = [
        (name, seed, args.set)
        for name in args.cases
        for seed in range(args.first_seed, args.first_seed + (args.trials or CASES[name].trials))
    ]
    started = time.perf_counter()
    results = run_trials(trial, jobs, args.jobs)
    print(
        f"{'case':<11}{'trials':>7}{'contact-free':>14}{'converged':>11}{'min sep (m)':>13}"
        f"{'worst |v|':>11}{'slowest settle':>16}{'stuck at end':>14}{'stuck episodes':>16}{'safety':>8}"
    )
    for name in args.cases:
        rows = [r for r in results if r["case"] == name]
        free = sum(r["contacts"] == 0 for r in rows) / len(rows)
        conv = sum(r["converged"] for r in rows) / len(rows)
        settles = [r["settled"] for r in rows if r["settled"] is not None]
        print(
            f"{name:<11}{len(rows):>7}{free:>13.0%}{conv:>11.0%}{min(r['min_separation'] for r in rows):>13.2f}"
            f"{max(r['max_speed'] for r in rows):>9.2f} m/s{(max(settles) if settles else float('nan')):>13.1f} s"
            f"{sum(bool(r['stuck']) for r in rows):>14}"
            f"{sum(r['stuck_episodes'] for r in rows) / len(rows):>11.2f}/trial"
            f"{sum(r['safety_events'] for r in rows) / len(rows):>8.1f}"
        )
        for r in rows:
            if r["contacts"] or not r["converged"]:
                worst = ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["off_slot"].items())[:6])
                print(
                    f"   seed {r['seed']:>3}: contacts {r['contacts']}, min sep {r['min_separation']:.2f}, "
                    f"stuck {r['stuck']}, off slot: {worst}",
                    file=sys.stderr,
                )
    finish(results, started, args.jobs, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
