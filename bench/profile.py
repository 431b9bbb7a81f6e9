"""Where each process of a lockstep run spends its time: py-spy samples of the world, a robot, the recorder,
the router and the launcher, as tables of the functions on top of the stack.

    pip install py-spy   # a benchmark-only tool; the project does not depend on it
    python bench/profile.py [SCENARIO] [--seconds 10] [--out DIR]

Starts `formation run SCENARIO` in lockstep (long enough to outlast the sampling), waits until every
process is up, then samples each of them at 200 Hz for `--seconds` in parallel (`py-spy record
--nonblocking --format raw`: the process is never paused). For each process kind it prints the process's
CPU use over the window (all its threads, zenoh's Rust runtime included, from /proc/PID/stat), how busy its
Python threads were (on-CPU samples over the period; 100 % is one core), and the share of those samples per
line on top of the Python stack. A thread blocked in zenoh's receive, a sleep or a lock is idle to py-spy
and not counted. `--out` keeps the raw collapsed stacks, which any flame-graph tool reads.
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from processes import fleet_processes
from runtime import cpu_seconds

RATE = 200
"""py-spy samples per second."""


def leaf_shares(raw: Path) -> tuple[int, collections.Counter[str]]:
    """(samples, samples per leaf frame) of a py-spy raw file: lines 'frame;frame;...;leaf COUNT'."""
    counts: collections.Counter[str] = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack:
            continue
        leaf = stack.rsplit(";", 1)[-1]
        counts[leaf] += int(n)
        total += int(n)
    return total, counts


def spy(pid: int, seconds: float, raw: Path) -> subprocess.Popen[bytes]:
    argv = ["py-spy", "record", "--pid", str(pid), "--duration", str(round(seconds)), "--rate", str(RATE)]
    argv += ["--nonblocking", "--format", "raw", "--output", str(raw)]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default="column")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument("--out", help="keep the raw collapsed stacks here")
    args = parser.parse_args()
    if shutil.which("py-spy") is None:
        print("bench/profile.py needs py-spy: pip install py-spy", file=sys.stderr)
        return 2
    fleet = f"prof{os.getpid()}"
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    run = subprocess.Popen(
        [sys.executable, "-m", "formation.deploy.cli", "run", args.scenario, "--quiet", "--fleet", fleet,
         "--out", str(out / "run.mcap"), "--set", "run.duration=100000"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            roles = fleet_processes(fleet)
            if "world" in roles.values() and (out / "run.mcap").exists() and (out / "run.mcap").stat().st_size:
                break
            if time.monotonic() > deadline or run.poll() is not None:
                print("the run did not start", file=sys.stderr)
                return 1
            time.sleep(0.2)
        time.sleep(2.0)  # past the start-up
        chosen: dict[str, int] = {}
        for pid, role in sorted(fleet_processes(fleet).items()):
            kind = "robot" if role.startswith("agent") else {"record": "recorder", "run": "launcher"}.get(role, role)
            chosen.setdefault(kind, pid)
        spies = {kind: spy(pid, args.seconds, out / f"{kind}.txt") for kind, pid in chosen.items()}
        cpu_before = {kind: cpu_seconds(pid) or 0.0 for kind, pid in chosen.items()}
        started = time.monotonic()
        for sampler in spies.values():
            sampler.wait(args.seconds + 60)
        elapsed = time.monotonic() - started
        cpu = {kind: ((cpu_seconds(pid) or 0.0) - cpu_before[kind]) / elapsed for kind, pid in chosen.items()}
    finally:
        run.send_signal(2)
        try:
            run.wait(60)
        except subprocess.TimeoutExpired:
            run.kill()
    print(f"py-spy, {args.seconds:g} s at {RATE} Hz per process, formation run {args.scenario} (lockstep)")
    for kind in ("world", "robot", "recorder", "router", "launcher"):
        raw = out / f"{kind}.txt"
        if not raw.exists():
            continue
        total, counts = leaf_shares(raw)
        if not total:
            continue
        busy = total / (RATE * args.seconds)
        print(
            f"\n{kind}: process CPU {100 * cpu[kind]:.0f} % of one core (all threads, /proc); Python threads on CPU "
            f"{100 * busy:.0f} % ({total} samples), by line:"
        )
        for leaf, n in counts.most_common(args.top):
            print(f"  {100 * n / total:5.1f} %  {leaf}")
    if args.out:
        print(f"\nraw stacks in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
