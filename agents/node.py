"""One robot as an OS process: observations in over Zenoh, `agent_step`, command and broadcast out.

This is the thin shell around the pure agent step; the same code runs on a real robot, where the
observation would come from its own localisation and radio instead of the world process.
"""

from __future__ import annotations

import argparse
from typing import Any

import zenoh

from agents.agent import AgentState, agent_step
from deploy.scenario import Scenario
from protocol.errors import DecodeError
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

END = "end"
"""The last chunk of the world's `world/<id>/end` key: the run is over."""


def run_agent(scenario: Scenario, rid: str, args: argparse.Namespace) -> int:
    cfg = scenario.agent_config(rid)
    keys = fleet_keys(args)
    raise_on_signals()
    zcfg = zenoh_config(args, listen=[LOOPBACK_ANY_PORT], connect=[DEFAULT_ENDPOINT])
    invalid = 0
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
            obs_key = keys.obs(rid)
            while True:
                sample = inbox.recv()
                key = str(sample.key_expr)
                if key != obs_key:
                    if key.endswith("/" + END):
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
            info.undeclare()
    if invalid:
        report(f"agent {rid}: dropped {invalid} invalid observations")
    return 0
