"""One robot as an OS process: observations in over Zenoh, `agent_step`, command and broadcast out.

This is the thin shell around the pure agent step; the same code runs on a real robot, where the
observation would come from its own localisation and radio instead of the world process.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from formation.agents.agent import AgentConfig, AgentState, agent_step
from formation.protocol.errors import DecodeError, Interrupted
from formation.protocol.messages import Command, Event, Observation
from formation.protocol.stop import STOP
from formation.protocol.transport import (
    BLOCKING,
    DEFAULT_ENDPOINT,
    LOOPBACK_ANY_PORT,
    ProcessInfo,
    ZenohOptions,
    await_tokens,
    open_session,
    report,
    serve_info,
)
from formation.protocol.wire import (
    decode_observation,
    encode_broadcast,
    encode_command,
    encode_event,
    encode_map,
    encode_stamp,
)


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
        poll = min(0.05, self.timeout / 4)
        wait = poll
        while not self.stopping.wait(wait):
            wait = poll
            last = self.last
            if last is None or self.silent:
                continue
            quiet = time.monotonic() - self.last_heard
            if quiet < self.timeout:
                # Wake when the newest observation turns `timeout` old, not every tick: 100 robots share 2 cores.
                wait = self.timeout - quiet
                continue
            self.silent = True
            self.cmd_pub.put(
                encode_command(Command(self.rid, last.tick, 0.0, 0.0, "hold")), attachment=encode_stamp(last.t)
            )
            self._event("world_silent", last.t, f"no observation for {self.timeout:g} s: commanding v = 0")

    def _event(self, kind: str, t: float, detail: str) -> None:
        event = encode_event(Event(kind, t, self.rid, detail))
        self.session.put(self.keys.event(kind, self.rid), event, attachment=encode_stamp(t), **BLOCKING)

    def close(self) -> None:
        self.stopping.set()
        self.join(1.0)


@dataclass(frozen=True, slots=True)
class AgentOptions:
    """How the robot process runs: its network, whom it waits for, and when it gives the world up."""

    zenoh: ZenohOptions
    await_services: tuple[str, ...] = ()
    start_timeout: float = 30.0
    world_timeout: float = 3.0


def run_agent(cfg: AgentConfig, options: AgentOptions) -> int:
    rid = cfg.id
    keys = options.zenoh.keys
    invalid = 0
    watchdog = None
    with open_session(options.zenoh.config(listen=[LOOPBACK_ANY_PORT], connect=[DEFAULT_ENDPOINT])) as session:
        # One FIFO carries both the observations and the end notice, so the loop blocks in one place.
        inbox = session.declare_subscriber(f"{keys.prefix}/world/{rid}/*", zenoh.handlers.FifoChannel(4096))
        pose_pub = session.declare_publisher(keys.pose(rid), **BLOCKING)
        cmd_pub = session.declare_publisher(keys.cmd(rid), **BLOCKING)
        info = serve_info(session, keys, ProcessInfo.here(rid, "agent"))
        try:
            await_tokens(session, {keys.service(name) for name in options.await_services}, options.start_timeout, rid)
            token = session.liveliness().declare_token(keys.alive(rid))
            state = AgentState()
            obs_key, end_key = keys.obs(rid), keys.end(rid)
            watchdog = WorldWatchdog(session, keys, rid, cmd_pub, options.world_timeout)
            watchdog.start()
            with STOP.interruptible():
                ended = False
                while not ended:
                    # Act on the newest valid observation only: a robot that fell behind (frozen, overloaded)
                    # skips the backlog instead of replaying stale ticks. In lockstep there is never more than one.
                    obs: Observation | None = None
                    sample = inbox.recv()
                    while sample is not None:
                        key = str(sample.key_expr)
                        if key == obs_key:
                            try:
                                got = decode_observation(sample.payload.to_bytes())
                                if got.id != rid:
                                    raise DecodeError(f"observation of {got.id!r} on the key of {rid!r}")
                                if obs is None or got.tick > obs.tick:
                                    obs = got
                            except DecodeError:
                                invalid += 1
                        ended = ended or key == end_key
                        sample = inbox.try_recv()
                    if obs is None:
                        continue
                    watchdog.heard(obs)
                    out = agent_step(cfg, state, obs)
                    state = out.state
                    stamp = encode_stamp(obs.t)
                    pose_pub.put(encode_broadcast(out.broadcast), attachment=stamp)
                    for event in out.events:
                        session.put(keys.event(event.kind, rid), encode_event(event), attachment=stamp, **BLOCKING)
                    # The command goes last: in lockstep the world moves on once it has it.
                    cmd_pub.put(encode_command(out.command), attachment=stamp)
            watchdog.close()  # it may still put a hold command: before the robot says it has left
            if not watchdog.is_alive():  # else (stuck in a put) it could put after `left`: the recorder waits instead
                # After every other sample of this session, in the same order (same QoS), and sent at once (express):
                # the recorder ends on it.
                session.put(keys.left(rid), encode_map("left", {"id": rid}), **{**BLOCKING, "express": True})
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
