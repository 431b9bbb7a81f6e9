"""The interpreted and the compiled engine side by side: same numbers, and how much faster.

    python bench/engine.py [--trials 100] [--workers 2] [--repeat 3]

Builds the compiled engine (deploy/compiled.py; once per source version, cached), then in the same run:
- `formation simulate column --json` end to end (process start to exit), best of --repeat: interpreted
  (`--engine python`), with `--engine compiled` and with no `--engine` (the build being cached; both run the
  command again on it, in the same process) and with the build on PYTHONPATH;
- `formation sweep column --trials N --json` on --workers local processes, per engine;
and checks that both engines give the same documents apart from `wall_time` (it exits 1 if not). The ratio
compiled / interpreted is the gain; the issue's targets (simulate <= 1 s, 1000 trials <= 60 s on two cores)
are printed beside the measured and extrapolated figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

from formation.deploy.compiled import build

CLI = (sys.executable, "-m", "formation.deploy.cli")


def timed(args: list[str], env: dict[str, str]) -> tuple[float, dict[str, Any]]:
    started = time.perf_counter()
    done = subprocess.run([*CLI, *args], env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - started
    doc: dict[str, Any] = json.loads(done.stdout)
    doc.pop("wall_time", None)
    return wall, doc


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    started = time.perf_counter()
    where = build(quiet=False)
    print(f"compiled engine: {where} (ready in {time.perf_counter() - started:.1f} s)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    engines = {"python": env, "compiled": {**env, "PYTHONPATH": str(where)}}
    same = True

    # The compiled engine three ways: `--engine compiled` and the default with the build cached (the command runs
    # again on the build, in the same process) and the build on PYTHONPATH (imported first, nothing run twice).
    ways = {
        "python": (["--engine", "python"], env),
        "compiled": (["--engine", "compiled"], env),
        "default": ([], env),
        "PYTHONPATH": ([], engines["compiled"]),
    }
    sims: dict[str, float] = {}
    docs: dict[str, dict[str, Any]] = {}
    for name, (extra, engine_env) in ways.items():
        walls = []
        for _ in range(args.repeat):
            wall, docs[name] = timed(["simulate", "column", "--json", *extra], engine_env)
            walls.append(wall)
        sims[name] = min(walls)
    same &= docs["python"] == docs["compiled"] == docs["default"] == docs["PYTHONPATH"]
    print(f"simulate column.toml end to end (best of {args.repeat}), target <= 1 s:")
    for name, wall in sims.items():
        label = {
            "python": "interpreted (--engine python)",
            "compiled": "compiled (--engine compiled)",
            "default": "compiled (no --engine, cached)",
            "PYTHONPATH": "compiled (build on PYTHONPATH)",
        }
        print(f"  {label[name]:31} {wall:6.2f} s")
    print(f"  compiled / interpreted speed: {sims['python'] / sims['compiled']:.2f}x; same summary: {same}")

    sweep = ["sweep", "column", "--trials", str(args.trials), "--workers", str(args.workers), "--json"]
    sweeps: dict[str, float] = {}
    for name in engines:
        extra = ["--engine", name]
        sweeps[name], docs[name] = timed([*sweep, *extra], env)
    same_sweep = docs["python"] == docs["compiled"]
    same &= same_sweep
    print(f"sweep column.toml, {args.trials} trials of 200 s on {args.workers} workers, target 1000 trials <= 60 s:")
    for name, wall in sweeps.items():
        print(f"  {name:9} {wall:7.1f} s   -> {wall * 1000 / args.trials:7.0f} s per 1000 trials")
    print(f"  compiled / interpreted speed: {sweeps['python'] / sweeps['compiled']:.2f}x; same table: {same_sweep}")
    row = docs["compiled"]["rows"][0]
    print(f"  contact-free {100 * row['contact_free']:.1f} %, converged {100 * row['converged']:.1f} %")
    if not same:
        print("the engines disagree: " + json.dumps(docs), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
