"""The MCAP run log: one writer for the recorder and `formation simulate --out`, one reader for the tools.

Every sample is written unchanged on a channel named by its Zenoh key, encoding msgpack, schemaless
(msgpack describes itself). log_time is the wall time the sample was received, publish_time its
simulated time. The scenario text is an attachment; the run's settings and the processes that took
part (pid and host per robot) are metadata records.
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Message, Metadata
from mcap.records import Channel as ChannelRecord
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from protocol.errors import FormationError
from protocol.messages import Truth
from protocol.wire import decode_truth

PROFILE = "formation"
LIBRARY = "formation 0.1"
SCENARIO_ATTACHMENT = "scenario.toml"
RUN_METADATA = "run"
PROCESS_METADATA = "processes"
FLUSH_INTERVAL = 0.5
"""Seconds between flushes: a killed writer loses at most this much (plus the sample in hand)."""


_TRUNCATED = (McapError, EOFError, ValueError, KeyError, AssertionError, struct.error)
"""What the mcap readers raise on a file that ends early (its writer was killed or it was cut)."""


class LogError(FormationError, OSError):
    """A log file that cannot be read or written."""


@dataclass
class LogWriter:
    """Writes samples to an MCAP file, registering one channel per key on first use, flushing on a timer."""

    path: Path
    chunk_size: int = 1 << 20
    flush_interval: float = FLUSH_INTERVAL
    _stream: IO[bytes] = field(init=False)
    _writer: Writer = field(init=False)
    _channels: dict[str, int] = field(init=False, default_factory=dict)
    _sequence: dict[int, int] = field(init=False, default_factory=dict)
    _last_flush: float = field(init=False, default=0.0)
    messages: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        except OSError as exc:
            raise LogError(f"{self.path}: cannot write: {exc.strerror}") from None
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._last_flush = time.monotonic()

    def write(self, key: str, data: bytes, log_time: int, publish_time: int) -> None:
        channel = self._channels.get(key)
        if channel is None:
            channel = self._writer.register_channel(
                topic=key, message_encoding=MessageEncoding.MessagePack, schema_id=0
            )
            self._channels[key] = channel
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self._writer.add_message(
            channel_id=channel, log_time=log_time, publish_time=publish_time, data=data, sequence=sequence
        )
        self.messages += 1

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name=name, data=values)

    def attach(self, name: str, data: bytes, media_type: str = "application/toml") -> None:
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._writer.flush()
            self._last_flush = now

    def finish(self) -> None:
        self._writer.finish()
        self._stream.close()


def run_metadata(scenario_source: str, overrides: list[str], controller: str | None, **extra: str) -> dict[str, str]:
    """The `run` metadata record: what is needed to rebuild the scenario from the log alone."""
    return {
        "scenario_source": scenario_source,
        "overrides": json.dumps(overrides),
        "controller": controller or "",
        **extra,
    }


@dataclass
class RunLog:
    """Everything a tool needs from a log: ground truth in tick order, settings, processes, counts."""

    path: Path
    truths: list[Truth]
    run: dict[str, str]
    processes: dict[str, dict[str, Any]]
    scenario_text: str | None
    counts: dict[str, int]
    complete: bool
    invalid: int = 0
    stats: dict[str, Any] | None = None
    """The world's `world/stats` sample: clock, wall time, latency, missed ticks."""


def _records(path: Path) -> Iterator[tuple[ChannelRecord, Message] | Metadata | Attachment]:
    """Every message, metadata and attachment record of a finished log, in file order."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        if reader.get_summary() is None:
            raise McapError("no summary section")
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            del schema
            yield channel, message
        yield from reader.iter_metadata()
        yield from reader.iter_attachments()


def _stream_records(path: Path) -> Iterator[tuple[ChannelRecord, Message] | Metadata | Attachment]:
    """The records of an unfinished log (writer killed), up to the first incomplete one."""
    channels: dict[int, ChannelRecord] = {}
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, ChannelRecord):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    yield channels[record.channel_id], record
                elif isinstance(record, Metadata | Attachment):
                    yield record
        except _TRUNCATED:
            return


def read_run(path: str | Path) -> RunLog:
    """Read a run log. An unfinished log (its recorder was killed) is read up to its last complete chunk."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    complete = True
    try:
        records = list(_records(path))
    except _TRUNCATED:
        complete = False
        records = list(_stream_records(path))
    truths: dict[int, Truth] = {}
    counts: dict[str, int] = {}
    run: dict[str, str] = {}
    processes: dict[str, dict[str, Any]] = {}
    scenario_text = None
    stats = None
    invalid = 0
    for record in records:
        if isinstance(record, Metadata):
            if record.name == RUN_METADATA:
                run = dict(record.metadata)
            elif record.name == PROCESS_METADATA:
                processes = {name: json.loads(text) for name, text in record.metadata.items()}
        elif isinstance(record, Attachment):
            if record.name == SCENARIO_ATTACHMENT:
                scenario_text = record.data.decode("utf-8", errors="replace")
        else:
            channel, message = record
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic.endswith("/world/truth"):
                try:
                    truth = decode_truth(message.data)
                except ValueError:
                    invalid += 1
                    continue
                truths.setdefault(truth.tick, truth)
            elif channel.topic.endswith("/world/stats"):
                stats = _plain_map(message.data)
    ordered = [truths[k] for k in sorted(truths)]
    return RunLog(path, ordered, run, processes, scenario_text, counts, complete, invalid, stats)


def _plain_map(data: bytes) -> dict[str, Any] | None:
    try:
        doc = msgpack.unpackb(data, raw=False)
    except Exception:  # not msgpack: not the world's sample
        return None
    return doc if isinstance(doc, dict) else None
