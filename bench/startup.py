"""What `formation run` costs beyond its run: end to end against the bare start and stop of the same processes.

    python bench/startup.py [--scenario column] [--duration 1] [--repeat 5]

Alternately, --repeat times:
- `formation run SCENARIO --set run.duration=D --json --quiet`, end to end (process start to exit), and its
  world loop's own `wall_time`;
- the floor: the same number of processes (router, recorder, world, one per robot) started by one launcher process
  with subprocess, as `formation run` starts them, each importing zenoh, opening a client session to the router
  and closing it; the launcher waits for them all and stops the router. No formation code runs in them.
Prints the best of each, the part of the run that is not its loop (end to end - wall_time), and that part over the
floor: 1.0 would be a launcher, recorder and shutdown that cost nothing beyond starting the processes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from formation.deploy.scenario import bundled, load_scenario
from formation.protocol.transport import free_port

CLI = (sys.executable, "-m", "formation.deploy.cli")
SESSION = """
import json, sys, zenoh
mode, endpoint = sys.argv[1:3]
cfg = zenoh.Config()
cfg.insert_json5("mode", json.dumps(mode))
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([endpoint]))
with zenoh.open(cfg):
    if mode == "router":  # up until the launcher closes its stdin
        print("up", flush=True)
        sys.stdin.read()
"""
LAUNCHER = """
import subprocess, sys
endpoint, clients, session = sys.argv[1], int(sys.argv[2]), sys.argv[3]
pipes = {"stdin": subprocess.PIPE, "stdout": subprocess.PIPE}
hub = subprocess.Popen([sys.executable, "-c", session, "router", endpoint], **pipes)
hub.stdout.readline()
procs = [subprocess.Popen([sys.executable, "-c", session, "client", endpoint]) for _ in range(clients)]
codes = [p.wait() for p in procs]
hub.stdin.close()
sys.exit(max([hub.wait(), *codes]))
"""


def run_once(scenario: str, duration: float, out: Path, k: int) -> tuple[float, float]:
    argv = [*CLI, "run", scenario, "--set", f"run.duration={duration:g}", "--json", "--quiet"]
    started = time.perf_counter()
    done = subprocess.run(
        [*argv, "--out", str(out), "--fleet", f"startup{k}"], capture_output=True, text=True, check=True
    )
    return time.perf_counter() - started, float(json.loads(done.stdout)["wall_time"])


def floor_once(clients: int) -> float:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", LAUNCHER, endpoint, str(clients), SESSION], check=True)
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="column")
    parser.add_argument("--duration", type=float, default=1.0)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    scenario = load_scenario(bundled(args.scenario) if "/" not in args.scenario else Path(args.scenario))
    clients = len(scenario.ids) + 2  # every robot, the world and the recorder; the router is the launcher's own
    runs, loops, floors = [], [], []
    with tempfile.TemporaryDirectory(prefix="formation-startup-") as scratch:
        for k in range(args.repeat):
            wall, loop = run_once(args.scenario, args.duration, Path(scratch) / f"{k}.mcap", k)
            runs.append(wall)
            loops.append(loop)
            floors.append(floor_once(clients))
    best_run, best_floor = min(runs), min(floors)
    beyond = min(w - loop for w, loop in zip(runs, loops, strict=True))
    print(f"formation run {args.scenario} --set run.duration={args.duration:g} (best of {args.repeat}, alternately):")
    print(f"  end to end        {best_run:6.2f} s   (all: {', '.join(f'{w:.2f}' for w in runs)})")
    print(f"  beyond its loop   {beyond:6.2f} s   (end to end - the world loop's wall_time)")
    print(f"  floor             {best_floor:6.2f} s   ({clients} zenoh clients and a router, started and stopped)")
    print(f"  beyond the loop / floor: {beyond / best_floor:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
