"""`formation replay`: re-publish a log's samples on their original keys, with the original timing scaled.

Viewers and other tools subscribe as they would to a live run; the robots and the world need not exist.
Only the msgpack record is replayed (the json viewer channels are not Zenoh keys).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from analysis.log import has_summary, records, segments
from analysis.progress import Progress
from protocol.transport import DEFAULT_ENDPOINT, Interrupted, raise_on_signals, zenoh_config
from protocol.wire import encode_stamp


def replay(path: Path, speed: float, args: argparse.Namespace) -> int:
    """Publish every sample; returns how many were published."""
    import zenoh

    samples = [
        (r[2].log_time, r[1].topic, r[2].data, r[2].publish_time)
        for part in segments(path)
        for r in records(part, has_summary(part))
        if type(r) is tuple and r[1].message_encoding == "msgpack" and not r[1].topic.startswith("/")
    ]
    samples.sort(key=lambda s: s[0])
    raise_on_signals()
    published = 0
    progress = Progress("replay", len(samples))
    with zenoh.open(zenoh_config(args, listen=["tcp/127.0.0.1:0"], connect=[DEFAULT_ENDPOINT])) as session:
        publishers: dict[str, object] = {}
        try:
            time.sleep(args.warmup)
            start_wall = time.perf_counter()
            first = samples[0][0] if samples else 0
            for log_time, topic, data, publish_time in samples:
                due = start_wall + (log_time - first) / 1e9 / speed
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                pub = publishers.get(topic)
                if pub is None:
                    # Blocking, so that a fast replay is slowed by its slowest subscriber instead of dropping.
                    pub = publishers[topic] = session.declare_publisher(
                        topic, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                pub.put(data, attachment=encode_stamp(publish_time / 1e9))  # type: ignore[attr-defined]
                published += 1
                progress.advance()
        except Interrupted:
            pass
        progress.done()
    return published
