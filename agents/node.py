"""One robot as an OS process: observations in over Zenoh, `agent_step`, command and broadcast out.

This is the thin shell around the pure agent step; the same code runs on a real robot, where the
observation would come from its own localisation and radio instead of the world process.
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import zenoh

from agents.agent import AgentState, agent_step
from deploy.scenario import Scenario
from protocol.errors import DecodeError
from protocol.messages import Command, Event, Observation
from protocol.transport import (
    DEFAULT_ENDPOINT,
    LOOPBACK_ANY_PORT,
    Interrupted,
    ProcessInfo,
    await_tokens,
    fleet_keys,
    raise_on_signals,
    report,
    serve_info,
    zenoh_config,
)
from protocol.wire import decode_observation, encode_broadcast, encode_command, encode_event, encode_stamp


class WorldWatchdog(threading.Thread):
    """Stops the robot when the world goes quiet: after `timeout` seconds without an observation it commands
    zero velocity and says so; when observations come back it says that too (the step loop resumes)."""

    def __init__(self, session: Any, keys: Any, rid: str, cmd_pub: Any, timeout: float) -> None:
        super().__init__(name="world-watchdog", daemon=True)
        self.session, self.keys, self.rid, self.cmd_pub, self.timeout = session, keys, rid, cmd_pub, timeout
        self.last_heard = 0.0
        self.last: Observation | None = None
        self.silent = False
        self.stopping = threading.Event()

    def heard(self, obs: Observation) -> None:
        self.last_heard = time.monotonic()
        self.last = obs
        if self.silent:
            self.silent = False
            self._event("world_back", obs.t, "observations again: control resumes")

    def run(self) -> None:
        while not self.stopping.wait(min(0.05, self.timeout / 4)):
            last = self.last
            if last is None or self.silent or time.monotonic() - self.last_heard < self.timeout:
                continue
            self.silent = True
            self.cmd_pub.put(
                encode_command(Command(self.rid, last.tick, 0.0, 0.0, "hold")), attachment=encode_stamp(last.t)
            )
            self._event("world_silent", last.t, f"no observation for {self.timeout:g} s: commanding v = 0")

    def _event(self, kind: str, t: float, detail: str) -> None:
        self.session.put(
            self.keys.event(kind, self.rid), encode_event(Event(kind, t, self.rid, detail)), attachment=encode_stamp(t)
        )

    def close(self) -> None:
        self.stopping.set()
        self.join(1.0)


def run_agent(scenario: Scenario, rid: str, args: argparse.Namespace) -> int:
    cfg = scenario.agent_config(rid)
    keys = fleet_keys(args)
    raise_on_signals()
    zcfg = zenoh_config(args, listen=[LOOPBACK_ANY_PORT], connect=[DEFAULT_ENDPOINT])
    invalid = skipped = 0
    watchdog = None
    with zenoh.open(zcfg) as session:
        # One FIFO carries both the observations and the end notice, so the loop blocks in one place.
        inbox = session.declare_subscriber(f"{keys.prefix}/world/{rid}/*", zenoh.handlers.FifoChannel(4096))
        reliable: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
        pose_pub = session.declare_publisher(keys.pose(rid), **reliable)
        cmd_pub = session.declare_publisher(keys.cmd(rid), **reliable)
        info = serve_info(session, keys, ProcessInfo.here(rid, "agent"))
        try:
            await_tokens(session, {keys.service(name) for name in args.await_service or ()}, args.start_timeout, rid)
            token = session.liveliness().declare_token(keys.alive(rid))
            state = AgentState()
            obs_key, end_key = keys.obs(rid), keys.end(rid)
            watchdog = WorldWatchdog(session, keys, rid, cmd_pub, args.world_timeout)
            watchdog.start()
            while True:
                sample = inbox.recv()
                # Act on the newest observation only: a robot that fell behind (frozen, overloaded) skips
                # the backlog instead of replaying stale ticks. In lockstep there is never more than one.
                while (newer := inbox.try_recv()) is not None:
                    if str(sample.key_expr) == obs_key:
                        skipped += 1
                    sample = newer
                key = str(sample.key_expr)
                if key != obs_key:
                    if key == end_key:
                        break
                    continue
                try:
                    obs = decode_observation(sample.payload.to_bytes())
                except DecodeError:
                    invalid += 1
                    continue
                if obs.id != rid:
                    invalid += 1
                    continue
                watchdog.heard(obs)
                out = agent_step(cfg, state, obs)
                state = out.state
                stamp = encode_stamp(obs.t)
                pose_pub.put(encode_broadcast(out.broadcast), attachment=stamp)
                for event in out.events:
                    session.put(keys.event(event.kind, rid), encode_event(event), attachment=stamp)
                # The command goes last: in lockstep the world moves on once it has it.
                cmd_pub.put(encode_command(out.command), attachment=stamp)
            token.undeclare()
        except Interrupted:
            pass
        finally:
            if watchdog is not None:
                watchdog.close()
            info.undeclare()
    if invalid:
        report(f"agent {rid}: dropped {invalid} invalid observations")
    return 0
