"""A whole fleet as OS processes: `formation run` of a scenario, its rate, and each process's peak memory.

    python bench/processes.py [SCENARIO] [--clock lockstep|realtime] [--duration S] [--set KEY=VALUE ...] [--engine E]

Runs `formation run` (one process per robot, a world, a recorder and a router) and, while it runs, reads every one
of its processes' peak resident set size (VmHWM in /proc/<pid>/status, the kernel's own high-water mark).
Prints the run's summary figures, the end-to-end and world-loop wall times, the CPU each kind of process
used over the run (from /proc/<pid>/stat: all threads, start-up included), and the peak RSS of the robot
processes (median and worst), of the world and of the recorder.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from runtime import cpu_seconds, log_sizes, paced_hub


def peak_rss(pid: int) -> int | None:
    """VmHWM of a process in kB (None once it has gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def fleet_processes(fleet: str) -> dict[int, str]:
    """pid -> role (agent id, world, record) of the processes whose command line carries the fleet's name."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if fleet.encode() not in argv or b"formation.deploy.cli" not in argv:
            continue
        words = [a.decode(errors="replace") for a in argv]
        role = next((w for w in ("agent", "world", "record", "router", "run") if w in words), "?")
        if role == "agent":
            role = "agent " + words[words.index("--id") + 1]
        found[int(entry)] = role
    return found


class Sampler(threading.Thread):
    def __init__(self, fleet: str) -> None:
        super().__init__(daemon=True)
        self.fleet = fleet
        self.peaks: dict[str, int] = {}
        self.cpu: dict[int, tuple[str, float]] = {}
        """pid -> (role, CPU seconds at the last look): a process's last look is within 0.5 s of its exit."""
        self.stopping = threading.Event()

    def run(self) -> None:
        while not self.stopping.wait(0.5):
            for pid, role in fleet_processes(self.fleet).items():
                kb = peak_rss(pid)
                if kb is not None:
                    self.peaks[role] = max(self.peaks.get(role, 0), kb)
                used = cpu_seconds(pid)
                if used is not None:
                    self.cpu[pid] = (role, used)

    def cpu_by_kind(self) -> dict[str, tuple[int, float]]:
        """kind (agent, world, record, router, run) -> (processes, CPU seconds in all)."""
        kinds: dict[str, tuple[int, float]] = {}
        for role, used in self.cpu.values():
            kind = role.split()[0]
            n, total = kinds.get(kind, (0, 0.0))
            kinds[kind] = (n + 1, total + used)
        return kinds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default="grid100")
    parser.add_argument("--clock", default="lockstep", choices=("lockstep", "realtime"))
    parser.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    parser.add_argument("--set", action="append", default=[], help="scenario override")
    parser.add_argument("--engine", choices=("python", "compiled"), default="python", help="formation run --engine")
    parser.add_argument(
        "--bare", action="store_true",
        help="realtime: also run the bare paced Zenoh loop (bench/runtime.py) with the same processes, dt, ticks "
        "and message sizes, in the same run, and compare latencies",
    )  # fmt: skip
    args = parser.parse_args()
    if args.bare and args.clock != "realtime":
        parser.error("--bare is the paced ceiling of a realtime run: give --clock realtime")
    fleet = f"bench{os.getpid()}"
    sets = [a for item in args.set for a in ("--set", item)]
    if args.duration is not None:
        sets += ["--set", f"run.duration={args.duration}"]
    sampler = Sampler(fleet)
    sampler.start()
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "formation.deploy.cli", "run", args.scenario, "--clock", args.clock, "--json",
             "--quiet", "--out", f"{tmp}/run.mcap", "--fleet", fleet, "--engine", args.engine, *sets],
            capture_output=True, text=True,
        )  # fmt: skip
        total = time.perf_counter() - started
        sampler.stopping.set()
        sampler.join()
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            return done.returncode
        doc = json.loads(done.stdout)
        bare = None
        if args.bare:
            from formation.deploy.scenario import bundled, bundled_names, load_scenario

            path = bundled(args.scenario) if args.scenario in bundled_names() else Path(args.scenario)
            dt = load_scenario(path, sets[1::2]).run.dt
            bare = paced_hub(len(doc["robots"]), doc["ticks"], log_sizes(Path(f"{tmp}/run.mcap")), dt)
    robots = [kb for role, kb in sampler.peaks.items() if role.startswith("agent")]
    print(f"formation run {args.scenario} --clock {args.clock}: {len(doc['robots'])} robots, {doc['ticks']} ticks")
    rate = doc["ticks"] / doc["wall_time"]
    print(f"  end to end {total:.1f} s; world loop {doc['wall_time']:.1f} s = {rate:.1f} ticks/s")
    print(f"  contacts {doc['contacts']}, converged {doc['converged']}, min separation {doc['min_separation']:.2f} m")
    if doc.get("latency"):
        latency = doc["latency"]
        robot_ticks = doc["ticks"] * len(doc["robots"])
        print(
            f"  missed robot-ticks {doc['missed_ticks']} of {robot_ticks} "
            f"({100 * doc['missed_ticks'] / robot_ticks:.1f} %), "
            f"{doc.get('missed_on_time', 0)} in on-time ticks; world overruns {doc.get('overruns', 0)}; "
            f"latency p50 {latency['p50']:.4f} s, p99 {latency['p99']:.4f} s"
        )
    kinds = sampler.cpu_by_kind()
    if "agent" in kinds:
        n, used = kinds["agent"]
        print(f"  robots' CPU: {1e3 * used / (n * doc['ticks']):.2f} ms per robot-tick (start-up included)")
    if kinds:
        cells = [
            f"{kind} {100 * used / total:.0f} %" + (f" ({100 * used / total / n:.1f} % each of {n})" if n > 1 else "")
            for kind, (n, used) in sorted(kinds.items())
        ]
        machine = 100 * sum(used for _, used in kinds.values()) / total
        print(f"  CPU over the run, % of one core: {', '.join(cells)}; all {machine:.0f} % of {100 * os.cpu_count()} %")
    if robots:
        print(
            f"  peak RSS of the {len(robots)} robot processes: median {statistics.median(robots) / 1024:.1f} MB, "
            f"max {max(robots) / 1024:.1f} MB"
        )
    for role in ("world", "record", "router", "run"):
        if role in sampler.peaks:
            print(f"  peak RSS of {role}: {sampler.peaks[role] / 1024:.1f} MB")
    if bare is not None:
        missing = bare.expected - bare.on_time
        print(
            f"bare paced Zenoh loop, same processes, dt, ticks and message sizes: {bare.rate:.1f} ticks/s, "
            f"{missing} of {bare.expected} answers not within their tick ({100 * missing / bare.expected:.1f} %; "
            f"{bare.late} after the next tick went out), {bare.overruns} overruns; "
            f"latency (answers within their tick, as the world counts) p50 {bare.latency['p50']:.4f} s, "
            f"p99 {bare.latency['p99']:.4f} s; bare robots' CPU "
            f"{1e3 * bare.robot_cpu / (bare.expected or 1):.2f} ms per robot-tick"
        )
        if doc.get("latency"):
            ratio = doc["latency"]["p99"] / (bare.latency["p99"] or math.inf)
            print(f"  p99 ratio formation run / bare: {ratio:.2f} (target <= 2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
