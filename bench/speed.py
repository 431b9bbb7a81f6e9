"""Wall time of `formation simulate deploy/scenarios/column.toml` (200 s simulated), with its ceiling.

    python bench/speed.py [--repeat 5]

Reports the best of N end-to-end runs of the real command (process start, imports, simulation,
metrics, printing), the in-process simulation rate, and in the same run the rate of a bare loop that
only integrates the same robots with the world's integrator and no control (the physics ceiling).
Also `formation --help`, against the interpreter's own start (`python -c pass`), its floor.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

from formation.deploy.compiled import engine
from formation.deploy.scenario import bundled, load_scenario
from formation.deploy.simulate import simulate
from formation.world.model import integrate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    path = bundled("column")

    def timed(argv: list[str]) -> list[float]:
        """Wall seconds of --repeat runs of a command, process start to exit."""
        times = []
        for _ in range(args.repeat):
            started = time.perf_counter()
            subprocess.run(argv, check=True, capture_output=True)
            times.append(time.perf_counter() - started)
        return times

    # The engine this process runs, as the in-process figures below (a cached build would be used otherwise).
    walls = timed([sys.executable, "-m", "formation.deploy.cli", "simulate", str(path), "--engine", engine()])
    helps = min(timed([sys.executable, "-m", "formation.deploy.cli", "--help"]))
    floor = min(timed([sys.executable, "-c", "pass"]))
    sc = load_scenario(path)
    sim = min(simulate(sc).wall_time for _ in range(args.repeat))
    config = sc.world_config()
    world = config.params
    commands = [(2.5, 0.01)] * len(sc.robots)
    bare = []
    for _ in range(args.repeat):
        state = config.initial_state()
        started = time.perf_counter()
        for _ in range(sc.run.ticks):
            state = integrate(world, state, commands)
        bare.append(time.perf_counter() - started)
    ticks = sc.run.ticks
    print(f"formation simulate column.toml ({sc.run.duration:g} s simulated, {ticks} ticks, {len(sc.robots)} robots)")
    print(
        f"  end-to-end wall (best of {args.repeat}): {min(walls):.2f} s"
        f"   (median {sorted(walls)[len(walls) // 2]:.2f} s)"
    )
    print(f"  in-process simulation: {sim:.2f} s = {ticks / sim:,.0f} ticks/s")
    print(f"  ceiling, integration only: {min(bare):.3f} s = {ticks / min(bare):,.0f} ticks/s")
    print(f"  ratio simulation / ceiling: {min(bare) / sim:.2f}")
    print(f"formation --help (best of {args.repeat}): {helps:.3f} s; python -c pass: {floor:.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
