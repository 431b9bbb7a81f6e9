"""Realtime clock: wall time against simulated time, latency and missed ticks, and this machine's own timer jitter.

    python bench/realtime.py [--duration 30]

Runs `formation run column.toml --clock realtime` and, in the same run, a bare Python loop that only
sleeps to the same 10 ms tick deadlines (nothing else: the ceiling of any Python realtime loop here).
A world tick handled more than dt late makes the robots miss it, so the bare loop's fraction of
deadlines overshot by more than dt is what the runtime's missed-tick fraction should be compared with.
From the run's log it also counts the robot answers slower than one tick and the world's own stalls and
catch-up bursts (the spacing of its ground-truth samples), which tell where missed ticks come from.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from formation.protocol.stats import percentiles


def bare_timer(duration: float, dt: float) -> np.ndarray:
    """Lateness (s) of each deadline of a loop that sleeps to t0 + k dt, as the world's clock thread does."""
    lateness = []
    start = time.perf_counter()
    for k in range(1, round(duration / dt) + 1):
        due = start + k * dt
        while (now := time.perf_counter()) < due:
            time.sleep(min(0.005, due - now))
        lateness.append(time.perf_counter() - due)
    return np.array(lateness)


def where_ticks_go(log: Path, dt: float) -> tuple[dict[str, int], np.ndarray]:
    """From a realtime log: per robot, observations answered more than one tick later (by log time), and the
    spacing of the world's ticks (log times of its ground truth), which shows its own stalls and catch-ups."""
    from mcap.reader import make_reader

    from formation.analysis.log import read_run

    run = read_run(log)
    slow = {rid: int(sum(1 for s in lat if s > dt)) for rid, lat in sorted(run.latencies.items())}
    with open(log, "rb") as f:
        times = [m.log_time for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith("/world/truth")]
    return slow, np.diff(np.array(sorted(times))) / 1e9


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=30.0)
    args = parser.parse_args()
    from formation.deploy.scenario import bundled

    with tempfile.TemporaryDirectory() as tmp:
        done = subprocess.run(
            [
                sys.executable, "-m", "formation.deploy.cli", "run", str(bundled("column")), "--clock", "realtime",
                "--json", "--quiet", "--set", f"run.duration={args.duration}", "--out", f"{tmp}/rt.mcap",
            ],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        doc = json.loads(done.stdout)
        slow, spacing = where_ticks_go(Path(tmp) / "rt.mcap", doc["dt"])
    robot_ticks = doc["ticks"] * len(doc["robots"])
    late = bare_timer(args.duration, doc["dt"])
    lateness = percentiles(late)
    print(f"formation run --clock realtime, column, {args.duration:g} s simulated:")
    print(f"  wall time {doc['wall_time']:.3f} s ({100 * (doc['wall_time'] / args.duration - 1):+.2f} %)")
    p50, p99 = doc["latency"]["p50"] * 1e3, doc["latency"]["p99"] * 1e3
    print(f"  latency observation -> command: p50 {p50:.2f} ms, p99 {p99:.2f} ms")
    missed = doc["missed_ticks"]
    print(f"  missed robot-ticks {missed} of {robot_ticks} ({100 * missed / robot_ticks:.1f} %)")
    print(f"  contacts {doc['contacts']}, converged {doc['converged']}")
    per_robot = ", ".join(f"{rid} {n}" for rid, n in slow.items())
    print(f"  from the log: robot answers slower than one tick: {per_robot} (of {doc['ticks']} ticks each)")
    print(
        f"  world tick spacing: max {spacing.max() * 1e3:.0f} ms, {int((spacing > 1.5 * doc['dt']).sum())} stalls over "
        f"1.5 dt, {int((spacing < 0.5 * doc['dt']).sum())} catch-up intervals under 0.5 dt"
    )
    print("bare 10 ms sleep loop, same machine, same length, alone:")
    print(
        f"  lateness p50 {lateness['p50'] * 1e3:.2f} ms, p99 {lateness['p99'] * 1e3:.2f} ms, "
        f"max {late.max() * 1e3:.1f} ms; deadlines overshot by more than dt: {100 * np.mean(late > doc['dt']):.1f} %"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
