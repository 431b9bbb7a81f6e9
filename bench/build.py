"""The compiled engine's build: one C file per module on every core (this version) against mypyc's default, one C
file for all of them, which is compiled on one core.

    python bench/build.py [--repeat 5]

Builds the engine both ways, each into an empty cache of its own (deploy/compiled.py, `build`; the default's recipe
is the same setup script with `multi_file=False`), timing each build; then runs `formation simulate column --json`
end to end on each build, alternately, best of --repeat, and checks that the two give the same document apart from
`wall_time` (it exits 1 if not). Prints the build times, the simulate times and their ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import formation.deploy.compiled as compiled

CLI = (sys.executable, "-m", "formation.deploy.cli")
ONE_FILE = compiled.BUILD_SETUP.replace("multi_file=True", "multi_file=False")


def simulate(build_dir: Path) -> tuple[float, float, dict[str, Any]]:
    """End to end wall time, the simulation loop's own (`wall_time`), and the document without it."""
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, "PYTHONPATH": str(build_dir)}
    started = time.perf_counter()
    done = subprocess.run([*CLI, "simulate", "column", "--json"], env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - started
    doc: dict[str, Any] = json.loads(done.stdout)
    return wall, float(doc.pop("wall_time")), doc


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    if "multi_file=True" not in compiled.BUILD_SETUP:
        print("deploy/compiled.py's setup script no longer says multi_file=True: nothing to compare", file=sys.stderr)
        return 1
    recipes = {"per module, parallel": compiled.BUILD_SETUP, "one file (mypyc's default)": ONE_FILE}
    builds: dict[str, Path] = {}
    seconds: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="formation-build-bench-") as scratch:
        for name, recipe in recipes.items():
            compiled.BUILD_SETUP = recipe  # the build key hashes the recipe too: each gets a build of its own
            started = time.perf_counter()
            builds[name] = compiled.build(Path(scratch) / str(len(builds)))
            seconds[name] = time.perf_counter() - started
        jobs = len(os.sched_getaffinity(0))
        print(f"build into an empty cache ({jobs} cores):")
        for name, wall in seconds.items():
            print(f"  {name:28} {wall:6.1f} s")
        base, ours = seconds["one file (mypyc's default)"], seconds["per module, parallel"]
        print(f"  one file / per module: {base / ours:.2f}x")
        walls: dict[str, list[float]] = {name: [] for name in builds}
        loops: dict[str, list[float]] = {name: [] for name in builds}
        docs: dict[str, dict[str, Any]] = {}
        for _ in range(args.repeat):
            for name, where in builds.items():
                wall, loop, docs[name] = simulate(where)
                walls[name].append(wall)
                loops[name].append(loop)
    print(f"simulate column.toml on each build (best of {args.repeat}, alternately): end to end, and its loop alone")
    for name in builds:
        print(f"  {name:28} {min(walls[name]):6.2f} s   {min(loops[name]):6.3f} s")
    same = len({json.dumps(doc, sort_keys=True) for doc in docs.values()}) == 1
    one, per = "one file (mypyc's default)", "per module, parallel"
    print(
        f"  per module / one file: end to end {min(walls[per]) / min(walls[one]):.3f}, loop "
        f"{min(loops[per]) / min(loops[one]):.3f}; same summary: {same}"
    )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
