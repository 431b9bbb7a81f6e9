"""Lockstep ticks/s of `formation run` on the column scenario, against the transport's ceiling.

    python bench/runtime.py [--duration 60] [--repeat 3]

The ceiling is a bare Zenoh lockstep loop measured in the same run with the same processes and the
same message pattern: a hub publishes one sample per robot and one ground-truth sample per tick, each
robot process answers with two samples, a recorder process writes every sample to MCAP, and the hub
waits for all answers before the next tick. Payload sizes match the real messages; there is no
control, physics or message codec. It uses the same wake-up mechanisms as the runtime (FIFO receivers
in hub and robots, a polled FIFO in the recorder).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

OBS, POSE, CMD, TRUTH = 330, 140, 68, 245
"""Payload bytes of the column run's messages (3 robots), measured from a log."""


def _cfg(listen: str | None = None, connect: str | None = None) -> Any:
    from formation.protocol.transport import LOOPBACK_ANY_PORT, ZenohOptions

    return ZenohOptions(listen=(listen or LOOPBACK_ANY_PORT,), connect=(connect,) if connect else ()).config()


def robot(endpoint: str, rid: str) -> None:
    import zenoh

    with zenoh.open(_cfg(connect=endpoint)) as s:
        inbox = s.declare_subscriber(f"bare/world/{rid}/*", zenoh.handlers.FifoChannel(4096))
        block = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
        pose = s.declare_publisher(f"bare/robot/{rid}/pose", **block)
        cmd = s.declare_publisher(f"bare/robot/{rid}/cmd", **block)
        from formation.protocol.transport import await_tokens

        await_tokens(s, {"bare/service/recorder"}, 30.0, rid)
        token = s.liveliness().declare_token(f"bare/alive/{rid}")
        pose_bytes, cmd_bytes = b"p" * POSE, b"c" * CMD
        while True:
            sample = inbox.recv()
            if str(sample.key_expr).endswith("/end"):
                break
            pose.put(pose_bytes)
            cmd.put(cmd_bytes)
        token.undeclare()


def recorder(endpoint: str, out: str) -> None:
    import zenoh

    from formation.analysis.log import LogWriter

    writer = LogWriter(Path(out))
    with zenoh.open(_cfg(connect=endpoint)) as s:
        sub = s.declare_subscriber("bare/**", zenoh.handlers.FifoChannel(1 << 18))
        token = s.liveliness().declare_token("bare/service/recorder")
        while True:
            sample = sub.try_recv()
            if sample is None:
                writer.maybe_flush()
                time.sleep(0.001)
                continue
            t, key = time.time_ns(), str(sample.key_expr)
            writer.write(key, sample.payload.to_bytes(), t, t)
            writer.maybe_flush()
            if key == "bare/event/end":
                break
        token.undeclare()
    writer.finish()


def hub(n: int, ticks: int) -> float:
    import zenoh

    from formation.protocol.transport import await_tokens, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ids = [f"r{i}" for i in range(n)]
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(_cfg(listen=endpoint)) as s:
        inbox = s.declare_subscriber("bare/robot/**", zenoh.handlers.FifoChannel(1 << 16))
        me = [sys.executable, __file__]
        procs = [subprocess.Popen([*me, "recorder", endpoint, f"{tmp}/bare.mcap"])]
        procs += [subprocess.Popen([*me, "robot", endpoint, rid]) for rid in ids]
        try:
            await_tokens(s, {f"bare/alive/{rid}" for rid in ids} | {"bare/service/recorder"}, 30.0, "hub")
            block = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
            obs = [s.declare_publisher(f"bare/world/{rid}/obs", **block) for rid in ids]
            truth = s.declare_publisher("bare/world/truth", **block)
            obs_bytes, truth_bytes = b"o" * OBS, b"t" * TRUTH
            started = time.perf_counter()
            for _ in range(ticks):
                for pub in obs:
                    pub.put(obs_bytes)
                for _ in range(2 * n):
                    inbox.recv()
                truth.put(truth_bytes)
            elapsed = time.perf_counter() - started
            s.put("bare/event/end", b"")
            for rid in ids:
                s.put(f"bare/world/{rid}/end", b"")
            for p in procs:
                p.wait(30)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    return ticks / elapsed


def runtime(duration: float) -> tuple[float, float]:
    """(ticks/s of the world's loop, end-to-end seconds) of `formation run column.toml` in lockstep."""
    from formation.deploy.scenario import bundled

    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        done = subprocess.run(
            [
                sys.executable, "-m", "formation.deploy.cli", "run", str(bundled("column")), "--json", "--quiet",
                "--out", f"{tmp}/run.mcap", "--set", f"run.duration={duration}",
            ],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        total = time.perf_counter() - started
    doc = json.loads(done.stdout)
    return doc["ticks"] / doc["wall_time"], total


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run (dt = 0.01)")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    ticks = round(args.duration / 0.01)
    rates, ceilings = [], []
    for _ in range(args.repeat):
        rate, total = runtime(args.duration)
        rates.append(rate)
        ceilings.append(hub(3, ticks))
        print(f"run {rate:8.0f} ticks/s ({total:.1f} s end to end)   bare {ceilings[-1]:8.0f} ticks/s", flush=True)
    best, ceiling = max(rates), max(ceilings)
    print(f"formation run, lockstep, column (3 robots): {best:.0f} ticks/s (best of {args.repeat})")
    print(f"bare Zenoh lockstep loop, same processes and messages: {ceiling:.0f} ticks/s")
    print(f"ratio {best / ceiling:.2f} (target >= 0.8)")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "robot":
        robot(sys.argv[2], sys.argv[3])
    elif len(sys.argv) > 1 and sys.argv[1] == "recorder":
        recorder(sys.argv[2], sys.argv[3])
    else:
        sys.exit(main())
