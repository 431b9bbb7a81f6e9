"""Lockstep ticks/s of `formation run` at n = 3, 10 and 30 robots, against the transport's ceiling.

    python bench/runtime.py [--robots 3 10 30] [--ticks 3000] [--repeat 3] [--engine python|compiled]

n = 3 is the bundled column; n = 10 and 30 are wedges written by `formation scenario` (seed 1). The ceiling
is a bare Zenoh lockstep loop measured in the same run with the same processes and the same message
pattern and topology: a router process, and as its clients a hub that publishes one sample per robot and
one ground-truth sample per tick, one process per robot that answers with two samples (pose and command),
and a recorder process that writes every sample to MCAP; the hub waits for all answers before the next
tick. The payload sizes are the mean sizes of those messages in the real run's own log. There is no
control, physics or message codec. It uses the runtime's publisher options (protocol.transport.BLOCKING)
and the same wake-up mechanisms (FIFO receivers in hub and robots, a polled FIFO in the recorder).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Sizes:
    """Mean payload bytes of one tick's messages, from a run's log."""

    obs: int
    pose: int
    cmd: int
    truth: int


def _cfg(connect: str | None = None, listen: str | None = None, mode: str = "client") -> Any:
    from formation.protocol.transport import ZenohOptions

    return ZenohOptions(mode=mode, listen=(listen,) if listen else (), connect=(connect,) if connect else ()).config()


def router(endpoint: str) -> None:
    import zenoh

    with zenoh.open(_cfg(listen=endpoint, mode="router")):
        while True:
            time.sleep(1.0)


def robot(endpoint: str, rid: str, pose_size: int, cmd_size: int, echo: bool = False) -> None:
    """A bare robot: two samples back for every observation (with `echo`, the command starts with the
    observation's first 8 bytes, its tick, so that a paced hub can time each answer)."""
    import zenoh

    with zenoh.open(_cfg(connect=endpoint)) as s:
        inbox = s.declare_subscriber(f"bare/world/{rid}/*", zenoh.handlers.FifoChannel(4096))
        from formation.protocol.transport import BLOCKING, await_tokens

        pose = s.declare_publisher(f"bare/robot/{rid}/pose", **BLOCKING)
        cmd = s.declare_publisher(f"bare/robot/{rid}/cmd", **BLOCKING)

        await_tokens(s, {"bare/service/recorder"}, 30.0, rid)
        token = s.liveliness().declare_token(f"bare/alive/{rid}")
        pose_bytes, cmd_bytes = b"p" * pose_size, b"c" * cmd_size
        while True:
            sample = inbox.recv()
            if str(sample.key_expr).endswith("/end"):
                break
            pose.put(pose_bytes)
            cmd.put(sample.payload.to_bytes()[:8] + cmd_bytes[8:] if echo else cmd_bytes)
        token.undeclare()


def recorder(endpoint: str, out: str) -> None:
    import zenoh

    from formation.analysis.log import LogWriter
    from formation.deploy.record import FIFO

    writer = LogWriter(Path(out))
    with zenoh.open(_cfg(connect=endpoint)) as s:
        sub = s.declare_subscriber("bare/**", zenoh.handlers.FifoChannel(FIFO))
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


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time the process has used so far (all its threads), from /proc/<pid>/stat."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Paced:
    """What a paced bare loop measured, counted as the realtime world counts: the latency of an answer that
    arrives while its tick is the current one; an answer after the next tick went out is late (not timed)."""

    latencies: list[float]
    on_time: int
    late: int
    expected: int
    overruns: int
    rate: float
    robot_cpu: float
    """CPU seconds of all the bare robot processes over the paced ticks."""

    @property
    def latency(self) -> dict[str, float | None]:
        """p50 and p99, computed as the world computes its own (protocol.stats.percentiles)."""
        from formation.protocol.stats import percentiles

        return percentiles(self.latencies)


@dataclass
class BareFleet:
    """A started bare fleet: the hub's session, its inbox of answers, one observation publisher per robot."""

    session: Any
    inbox: Any
    obs: list[Any]
    truth: Any
    obs_bytes: bytes
    truth_bytes: bytes
    robots: list[subprocess.Popen[bytes]]


@contextlib.contextmanager
def bare_fleet(n: int, sizes: Sizes, echo: bool = False) -> Iterator[BareFleet]:
    """A router, a recorder and n bare robots, all started and heard from; ended and reaped on the way out."""
    import zenoh

    from formation.protocol.transport import BLOCKING, await_tokens, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ids = [f"r{i}" for i in range(n)]
    me = [sys.executable, __file__]
    with tempfile.TemporaryDirectory() as tmp:
        procs = [subprocess.Popen([*me, "router", endpoint])]
        try:
            for _ in range(300):  # the router listens within a second or so
                try:
                    s = zenoh.open(_cfg(connect=endpoint))
                    break
                except Exception:
                    time.sleep(0.1)
            else:
                raise RuntimeError("the bare router never listened")
            with s:
                inbox = s.declare_subscriber("bare/robot/**", zenoh.handlers.FifoChannel(1 << 16))
                procs.append(subprocess.Popen([*me, "recorder", endpoint, f"{tmp}/bare.mcap"]))
                flag = ["echo"] if echo else []
                robots = [
                    subprocess.Popen([*me, "robot", endpoint, rid, str(sizes.pose), str(sizes.cmd), *flag])
                    for rid in ids
                ]
                procs += robots
                await_tokens(s, {f"bare/alive/{rid}" for rid in ids} | {"bare/service/recorder"}, 120.0, "hub")
                obs = [s.declare_publisher(f"bare/world/{rid}/obs", **BLOCKING) for rid in ids]
                truth = s.declare_publisher("bare/world/truth", **BLOCKING)
                yield BareFleet(s, inbox, obs, truth, b"o" * sizes.obs, b"t" * sizes.truth, robots)
                s.put("bare/event/end", b"")
                for rid in ids:
                    s.put(f"bare/world/{rid}/end", b"")
                for p in procs[1:]:
                    p.wait(120)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()


def hub(n: int, ticks: int, sizes: Sizes) -> float:
    """Ticks/s of the bare lockstep loop with n robots: the next tick once every answer is in."""
    with bare_fleet(n, sizes) as fleet:
        started = time.perf_counter()
        for _ in range(ticks):
            for pub in fleet.obs:
                pub.put(fleet.obs_bytes)
            for _ in range(2 * n):
                fleet.inbox.recv()
            fleet.truth.put(fleet.truth_bytes)
        return ticks / (time.perf_counter() - started)


def paced_hub(n: int, ticks: int, sizes: Sizes, period: float) -> Paced:
    """The bare loop paced by the wall clock like the realtime world: a thread publishes each tick at its
    deadline (skipping ahead after a late start instead of bursting) while this one times the answers."""
    with bare_fleet(n, sizes, echo=True) as fleet:
        before = sum(cpu_seconds(p.pid) or 0.0 for p in fleet.robots)
        paced = _paced(fleet, ticks, period)
        used = sum(cpu_seconds(p.pid) or 0.0 for p in fleet.robots) - before
        return dataclasses.replace(paced, robot_cpu=used)


def _paced(fleet: BareFleet, ticks: int, period: float) -> Paced:
    sent: dict[int, float] = {}
    overruns = 0
    current = -1
    started = time.perf_counter()

    def pace() -> None:
        nonlocal overruns, current
        try:
            due = time.perf_counter()
            for k in range(ticks):
                now = time.perf_counter()
                if now < due:
                    time.sleep(due - now)
                    now = time.perf_counter()
                if now - due > 0.5 * period:  # the world's Pacer rule: a late start skips ahead, no burst
                    overruns += 1
                    due = now
                due += period
                sent[k] = time.perf_counter()
                current = k
                stamp = k.to_bytes(8, "little")
                for pub in fleet.obs:
                    pub.put(stamp + fleet.obs_bytes[8:])
                fleet.truth.put(fleet.truth_bytes)
            time.sleep(2 * period)  # the last answers
        finally:
            fleet.session.put("bare/robot/hub/stop", b"")  # the receiving loop below ends whatever happened here

    pacer = threading.Thread(target=pace)
    pacer.start()
    latencies: list[float] = []
    on_time = late = 0
    while True:
        sample = fleet.inbox.recv()
        key = str(sample.key_expr)
        if key.endswith("/stop"):
            break
        if key.endswith("/cmd"):
            k = int.from_bytes(sample.payload.to_bytes()[:8], "little")
            if k != current:
                late += 1
                continue
            latency = time.perf_counter() - sent[k]
            latencies.append(latency)
            on_time += latency <= period
    pacer.join()
    rate = ticks / (time.perf_counter() - started - 2 * period)
    return Paced(latencies, on_time, late, ticks * len(fleet.obs), overruns, rate, 0.0)


def scenario_file(n: int, tmp: str) -> Path:
    """The bundled column for n = 3; otherwise a generated wedge of n robots."""
    from formation.deploy.generate import FleetSpec, scenario_toml
    from formation.deploy.scenario import bundled

    if n == 3:
        return bundled("column")
    path = Path(tmp) / f"wedge{n}.toml"
    path.write_text(scenario_toml(FleetSpec("wedge", n, 20.0, seed=1, range=150.0)))
    return path


def log_sizes(log: Path) -> Sizes:
    from mcap.reader import make_reader

    seen: dict[str, list[int]] = {"obs": [], "pose": [], "cmd": [], "truth": []}
    with open(log, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            kind = channel.topic.rsplit("/", 1)[-1]
            if kind in seen:
                seen[kind].append(len(message.data))
    return Sizes(*(round(statistics.fmean(seen[k])) for k in ("obs", "pose", "cmd", "truth")))


def runtime(path: Path, ticks: int, engine: str = "python") -> tuple[float, float, Sizes]:
    """(ticks/s of the world's loop, end-to-end seconds, message sizes) of `formation run` in lockstep."""
    from formation.deploy.scenario import load_scenario

    duration = ticks * load_scenario(path).run.dt
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        done = subprocess.run(
            [
                sys.executable, "-m", "formation.deploy.cli", "run", str(path), "--json", "--quiet",
                "--out", f"{tmp}/run.mcap", "--set", f"run.duration={duration!r}", "--engine", engine,
            ],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        total = time.perf_counter() - started
        sizes = log_sizes(Path(tmp) / "run.mcap")
    doc = json.loads(done.stdout)
    return doc["ticks"] / doc["wall_time"], total, sizes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, nargs="+", default=[3, 10, 30])
    parser.add_argument("--ticks", type=int, default=3000, help="lockstep ticks per run")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--engine", choices=("python", "compiled"), default="python", help="formation run --engine")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.robots:
            path = scenario_file(n, tmp)
            rates, ceilings = [], []
            for _ in range(args.repeat):
                rate, total, sizes = runtime(path, args.ticks, args.engine)
                rates.append(rate)
                ceilings.append(hub(n, args.ticks, sizes))
                print(
                    f"n={n:3d}  run {rate:7.0f} ticks/s ({total:.1f} s end to end)   bare {ceilings[-1]:7.0f} ticks/s"
                    f"   (obs {sizes.obs} B, pose {sizes.pose} B, cmd {sizes.cmd} B, truth {sizes.truth} B)",
                    flush=True,
                )
            rows.append((n, max(rates), max(ceilings)))
    print(f"lockstep, {args.engine} engine, best of {args.repeat}, {args.ticks} ticks (target: ratio >= 0.8 at each n)")
    print("    n   formation run   bare Zenoh loop   ratio")
    for n, best, ceiling in rows:
        print(f"  {n:3d}   {best:9.0f}/s   {ceiling:11.0f}/s     {best / ceiling:.2f}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "robot":
        robot(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6:7] == ["echo"])
    elif len(sys.argv) > 1 and sys.argv[1] == "recorder":
        recorder(sys.argv[2], sys.argv[3])
    elif len(sys.argv) > 1 and sys.argv[1] == "router":
        router(sys.argv[2])
    else:
        sys.exit(main())
