"""The recorder process: every sample under formation/<fleet>/ written unchanged to MCAP.

One channel per key, msgpack encoding; log_time is the wall time of receipt, publish_time the simulated
time carried in the sample's attachment (the receipt time for samples without one). The scenario text
is attached and the roster of processes (pid, host) becomes metadata. The file is flushed every
FLUSH_INTERVAL seconds, so a killed recorder loses at most that much.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from analysis.foxglove import ViewerTap
from analysis.log import PROCESS_METADATA, RUN_METADATA, SCENARIO_ATTACHMENT, LogWriter, run_metadata
from deploy.scenario import load_scenario
from protocol.transport import DEFAULT_ENDPOINT, LOOPBACK_ANY_PORT, ProcessInfo, fleet_keys, serve_info, zenoh_config
from protocol.wire import decode_stamp

IDLE_SLEEP = 0.001
END_GRACE = 0.5
"""Seconds the recorder keeps listening after the world's end event, for samples still in flight."""


def run_recorder(args: argparse.Namespace) -> int:
    keys = fleet_keys(args)
    stopping = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stopping.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    writer = LogWriter(Path(args.out))
    tap = None
    if args.scenario:
        writer.attach(SCENARIO_ATTACHMENT, Path(args.scenario).read_bytes())
        scenario = load_scenario(args.scenario, args.set or (), args.controller, args.fault or ())
        tap = ViewerTap(writer, scenario.supervisor.D, scenario.supervisor.d)
    writer.metadata(
        RUN_METADATA,
        run_metadata(
            args.scenario or "",
            list(args.set or ()),
            args.controller,
            fleet=keys.fleet,
            clock=args.clock,
            faults=json.dumps(args.fault or []),
        ),
    )
    roster: dict[str, Any] = {}
    end_key = keys.event("end")
    try:
        zcfg = zenoh_config(args, listen=[LOOPBACK_ANY_PORT], connect=[DEFAULT_ENDPOINT])
        with zenoh.open(zcfg) as session:
            # A FIFO drained by this thread: no Python callback (and no GIL hand-off) per sample.
            sub = session.declare_subscriber(keys.everything, zenoh.handlers.FifoChannel(1 << 18))
            info = serve_info(session, keys, ProcessInfo.here("recorder", "recorder"))
            token = session.liveliness().declare_token(keys.service("recorder"))
            ending_at = None
            while not stopping.is_set():
                sample = sub.try_recv()
                if sample is None:
                    writer.maybe_flush()
                    if ending_at is not None and time.monotonic() > ending_at:
                        break
                    time.sleep(IDLE_SLEEP)
                    continue
                key = _write(writer, sample, tap)
                if key == keys.roster:
                    roster = _roster(sample.payload.to_bytes())
                elif key == end_key and ending_at is None:
                    ending_at = time.monotonic() + END_GRACE
            token.undeclare()
            info.undeclare()
            while (sample := sub.try_recv()) is not None:  # what arrived before we stopped listening
                _write(writer, sample, tap)
            sub.undeclare()
    finally:
        writer.metadata(PROCESS_METADATA, {name: json.dumps(entry) for name, entry in roster.items()})
        writer.finish()
    return 0


def _write(writer: LogWriter, sample: Any, tap: ViewerTap | None) -> str:
    log_time = time.time_ns()
    key = str(sample.key_expr)
    attachment = sample.attachment
    sim = decode_stamp(attachment.to_bytes()) if attachment is not None else None
    payload = sample.payload.to_bytes()
    writer.write(key, payload, log_time, sim if sim is not None else log_time)
    if tap is not None:
        tap.feed(key, payload, log_time)
    writer.maybe_flush()
    return key


def _roster(payload: bytes) -> dict[str, Any]:
    try:
        doc = msgpack.unpackb(payload, raw=False)
        processes = doc["processes"]
        return {str(k): dict(v) for k, v in processes.items()} if isinstance(processes, dict) else {}
    except Exception:  # not the world's roster: keep what we had
        return {}
