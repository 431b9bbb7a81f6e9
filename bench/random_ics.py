"""Random initial positions and headings for the column and line formations: contact-free and converged rates.

    python bench/random_ics.py [--trials 100] [--duration 200] [--seed 2026] [--jobs 2] [--json OUT]

Trial k draws the followers' poses with deploy/generate.py's `random_starts` (the rule `formation sweep`
uses), seeded by (seed, k): x in [40, 130], y in [-40, 40], theta in [-pi, pi), no two closer than
2(D + d) + 1 m. The reference starts at (100, 0, 0) with u_r = (2.5, 0), as in Section 5.1.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from trials import finish, outcome, run_trials

from formation.deploy.generate import random_starts
from formation.deploy.scenario import bundled, load_scenario
from formation.deploy.simulate import simulate

BOX = (40.0, 130.0, -40.0, 40.0)
"""x0, x1, y0, y1 of the followers' random start positions (the reference starts at (100, 0))."""


def trial(args: tuple[str, int, int, float, list[str]]) -> dict[str, Any]:
    formation, index, seed, duration, extra = args
    base = load_scenario(bundled(formation))
    starts = random_starts(base, seed, index, BOX)
    poses = [list(p) for p in starts.values()]
    overrides = (
        [f"run.duration={duration}"]
        + [f"robots.{rid}.pose=[{x!r}, {y!r}, {th!r}]" for rid, (x, y, th) in starts.items()]
        + extra
    )
    result = simulate(load_scenario(bundled(formation), overrides))
    summary = result.summary()
    return {
        "formation": formation,
        "trial": index,
        "poses": poses,
        **outcome(result, summary),
        "final_errors": {k: v["final_error"] for k, v in summary["robots"].items()},
        "modes": {k: v["modes_used"] for k, v in summary["robots"].items()},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--duration", type=float, default=200.0)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--formations", nargs="+", default=["column", "line"])
    parser.add_argument("--set", action="append", default=[], help="scenario override for every trial")
    parser.add_argument("--json", help="write every trial's result here")
    args = parser.parse_args()
    work = [(f, i, args.seed, args.duration, args.set) for f in args.formations for i in range(args.trials)]
    started = time.perf_counter()
    results = run_trials(trial, work, args.jobs, chunksize=4)
    print(f"{'formation':<10}{'trials':>7}{'contact-free':>14}{'converged':>11}{'both':>7}{'max |v| median/max':>21}")
    for formation in args.formations:
        rows = [r for r in results if r["formation"] == formation]
        free = sum(r["contacts"] == 0 for r in rows)
        conv = sum(r["converged"] for r in rows)
        both = sum(r["contacts"] == 0 and r["converged"] for r in rows)
        speeds = sorted(r["max_speed"] for r in rows)
        print(
            f"{formation:<10}{len(rows):>7}{free / len(rows):>13.0%}{conv / len(rows):>11.0%}{both / len(rows):>7.0%}"
            f"{speeds[len(speeds) // 2]:>11.1f} / {speeds[-1]:.1f} m/s"
        )
        for r in rows:
            if r["contacts"] or not r["converged"]:
                print(
                    f"   trial {r['trial']:>3}: contacts {r['contacts']} min sep {r['min_separation']:.2f} "
                    f"errors {', '.join(f'{k} {v:.2f}' for k, v in r['final_errors'].items() if v)}",
                    file=sys.stderr,
                )
    finish(results, started, args.jobs, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
