"""The recorder process: every sample under formation/<fleet>/ written unchanged to MCAP.

One channel per key, msgpack encoding; log_time is the wall time of receipt, publish_time the simulated
time carried in the sample's attachment (the receipt time for samples without one). The scenario text
is attached and the roster of processes (pid, host) becomes metadata. The file is flushed every
FLUSH_INTERVAL seconds, and the recorder tells the world how far it has written (in lockstep the world stays
within world.node.RECORDER_LAG ticks of it), so a killed recorder loses at most that much; a stopped one
finishes its file.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from formation.analysis.foxglove import ViewerTap
from formation.analysis.log import PROCESS_METADATA, RECORDER_METADATA, RUN_METADATA, SCENARIO_ATTACHMENT, LogWriter
from formation.protocol.body import Body
from formation.protocol.stop import STOP
from formation.protocol.transport import (
    BLOCKING,
    DEFAULT_ENDPOINT,
    LOOPBACK_ANY_PORT,
    ProcessInfo,
    ZenohOptions,
    open_session,
    serve_info,
)
from formation.protocol.wire import decode_stamp, encode_map

IDLE_SLEEP = 0.001
BURST = 256
"""Samples written between two looks at the clock, the flush timer and the stop flag."""
FIFO = 1 << 14
"""Samples the recorder's subscriber holds before the transport waits for it."""
END_GRACE = 1.0
"""After the world's end event, the recorder stops once every robot of the scenario has said it left (`left/<id>`,
its last sample), else once nothing has arrived for this many seconds (a robot that failed never says so), or
after END_LIMIT seconds at most."""
END_LIMIT = 10.0
END_TAIL = 0.1
"""Seconds of quiet the recorder still waits once every robot has left: for the launcher's own last events, which
come from another session (a fault event on the last tick)."""
PROGRESS_PERIOD = 0.01
"""Seconds between two progress reports at most (with the world's RECORDER_LAG of 128 ticks, reports this
often hold back only a world faster than 12 800 ticks/s)."""
PROGRESS = encode_map("recorded", {})
"""The progress report's payload; its attachment is the stamp of the newest ground truth written."""


@dataclass
class _Progress:
    """How far the log has got, said to the world at most every PROGRESS_PERIOD."""

    publisher: Any
    stamp: bytes | None = None
    """The attachment (simulated time) of the newest ground truth written."""
    said: bytes | None = None
    said_at: float = 0.0

    def report(self, now: float) -> None:
        if self.stamp != self.said and now - self.said_at >= PROGRESS_PERIOD:
            self.publisher.put(PROGRESS, attachment=self.stamp)
            self.said, self.said_at = self.stamp, now


@dataclass(frozen=True, slots=True)
class RecordConfig:
    """What the recorder writes besides the samples: where, the scenario text, the run's settings."""

    out: Path
    scenario_text: bytes | None = None
    run: dict[str, str] = field(default_factory=dict)
    body: Body | None = None
    """With a body, the viewer channels (foxglove.SceneUpdate, foxglove.Log) are written live too."""
    robots: tuple[str, ...] = ()
    """The scenario's robots: once the run has ended and each has said it left, nothing of theirs is in flight."""


def run_recorder(config: RecordConfig, options: ZenohOptions) -> int:
    keys = options.keys
    roster: dict[str, Any] = {}
    end_key = keys.event("end")
    # The file is finished before the session is closed: closing can take seconds on a loaded machine, and a
    # launcher that is stopping sends SIGKILL after TERM_WAIT.
    with (
        open_session(options.config(listen=[LOOPBACK_ANY_PORT], connect=[DEFAULT_ENDPOINT])) as session,
        LogWriter(config.out) as writer,
    ):
        if config.scenario_text is not None:
            writer.attach(SCENARIO_ATTACHMENT, config.scenario_text)
        writer.metadata(RUN_METADATA, config.run)
        tap = ViewerTap(writer, config.body) if config.body is not None else None
        ended = "stopped"  # by a signal or a failure, unless the loop below sees the run end
        try:
            # A FIFO drained by this thread: no Python callback (and no GIL hand-off) per sample. Bounded: a
            # recorder that falls behind holds the publishers back (they block) instead of filling memory.
            sub = session.declare_subscriber(keys.everything, zenoh.handlers.FifoChannel(FIFO))
            info = serve_info(session, keys, ProcessInfo.here("recorder", "recorder"))
            token = session.liveliness().declare_token(keys.service("recorder"))
            # For the world, not for this log (the recorder hears everything else it puts).
            to_others = zenoh.Locality.REMOTE
            progress = _Progress(session.declare_publisher(keys.recorded, allowed_destination=to_others, **BLOCKING))
            ending_at = last_heard = None
            roster_key, truth_key = keys.roster, keys.truth
            staying = {keys.left(rid) for rid in config.robots}
            while not STOP:
                # Drain a burst with no per-sample bookkeeping beyond the write; flush, clock and stop checks
                # once per burst (a burst is bounded, so a stop request waits for at most BURST writes).
                wrote = 0
                while wrote < BURST and (sample := sub.try_recv()) is not None:
                    key = _write(writer, sample, tap)
                    wrote += 1
                    if key == truth_key:
                        progress.stamp = sample.attachment.to_bytes() if sample.attachment is not None else None
                    elif key == roster_key:
                        roster = _roster(sample.payload.to_bytes()) or roster
                    elif key == end_key and ending_at is None:
                        ending_at = time.monotonic() + END_LIMIT
                    elif ending_at is not None and key in staying:  # a robot leaves after the end, never before
                        staying.discard(key)
                writer.maybe_flush()
                now = time.monotonic()
                progress.report(now)
                if wrote:
                    last_heard = now
                    continue
                if ending_at is not None and (
                    reason := _ended(bool(config.robots) and not staying, now, last_heard, ending_at)
                ):
                    ended = reason
                    break
                time.sleep(IDLE_SLEEP)
            token.undeclare()
            info.undeclare()
            while (sample := sub.try_recv()) is not None:  # what arrived before we stopped listening
                _write(writer, sample, tap)
            sub.undeclare()
        finally:
            writer.metadata(PROCESS_METADATA, {name: json.dumps(entry) for name, entry in roster.items()})
            writer.metadata(RECORDER_METADATA, {"ended": ended})
    return 0


def _ended(all_left: bool, now: float, last_heard: float | None, limit: float) -> str:
    """Why the recorder stops now, after the run's end event ("" while it listens on)."""
    quiet = now - (last_heard or now)
    if all_left and quiet > END_TAIL:
        return "every robot left"
    if quiet > END_GRACE:
        return f"nothing heard for {END_GRACE:g} s"
    return f"{END_LIMIT:g} s after the end" if now > limit else ""


def _write(writer: LogWriter, sample: Any, tap: ViewerTap | None) -> str:
    log_time = time.time_ns()
    key = str(sample.key_expr)
    attachment = sample.attachment
    sim = decode_stamp(attachment.to_bytes()) if attachment is not None else None
    payload = sample.payload.to_bytes()
    writer.write(key, payload, log_time, sim if sim is not None else log_time)
    if tap is not None:
        tap.feed(key, payload, log_time)
    return key


def _roster(payload: bytes) -> dict[str, Any]:
    """The processes of a `world/roster` sample; empty if the sample is not one."""
    try:
        doc = msgpack.unpackb(payload, raw=False)
        processes = doc["processes"]
        return {str(k): dict(v) for k, v in processes.items()} if isinstance(processes, dict) else {}
    except Exception:  # anything else on the roster key (garbage, another tool's sample)
        return {}
