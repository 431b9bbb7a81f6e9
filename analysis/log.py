"""The MCAP run log: one writer for the recorder and `formation simulate --out`, one reader for the tools.

Every sample is written unchanged on a channel named by its Zenoh key, encoding msgpack, schemaless
(msgpack describes itself). log_time is the wall time the sample was received, publish_time its
simulated time. The scenario text is an attachment; the run's settings and the processes that took
part (pid and host per robot) are metadata records.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import time
from array import array
from collections.abc import Callable, Generator, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from io import BytesIO
from pathlib import Path
from typing import IO, Any

import msgpack
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Chunk, Footer, Message, MessageIndex, Metadata, Schema
from mcap.records import Channel as ChannelRecord
from mcap.stream_reader import get_chunk_data_stream
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from formation.protocol.collector import collector_paused
from formation.protocol.errors import FormationError, InputError, Interrupted
from formation.protocol.messages import Event, Truth
from formation.protocol.stop import STOP
from formation.protocol.wire import decode_event, decode_truth

PROFILE = "formation"
LIBRARY = "formation 0.1"
SCENARIO_ATTACHMENT = "scenario.toml"
RUN_METADATA = "run"
PROCESS_METADATA = "processes"
RECORDER_METADATA = "recorder"
"""Written by the recorder as it finishes: `ended`, why it stopped recording (`deploy/record.py`)."""
FLUSH_INTERVAL = 0.5
"""Seconds between flushes: a killed writer loses at most this much (plus the sample in hand)."""


_TRUNCATED = (McapError, EOFError, ValueError, KeyError, AssertionError, struct.error)
"""What mcap's record parsers (and struct) raise on a record cut short or damaged: reading stops there."""


MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of every MCAP file."""


Append = Callable[[int, int, bytes, int, int], None]
"""Writes one message record: channel id, log time, data, publish time, sequence."""
_RECORD_HEAD = struct.Struct("<BQ")
"""Every record's opcode and length (MCAP spec); its body follows."""
_MESSAGE_FIELDS = struct.Struct("<HIQQ")
"""A Message record's fixed fields: channel id, sequence, log time, publish time; its data follows."""
_MESSAGE_HEAD = struct.Struct(_RECORD_HEAD.format + _MESSAGE_FIELDS.format.lstrip("<"))
"""A Message record up to its data, as the writer packs it in one call."""


def _stock_appender(writer: Writer) -> Append:
    def append(channel: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        writer.add_message(
            channel_id=channel, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence
        )

    return append


def _fast_appender(writer: Writer) -> Append:
    """mcap's `Writer.add_message` with one struct pack per record instead of a Message object and six.

    It writes into the Writer's own chunk builder and statistics, so chunking, message indexes, compression
    and the summary stay the library's; `fast_path_matches` checks that the bytes are the library's before
    any log uses it (the recorder spends most of its time here: bench/recorder.py).
    """
    chunk = getattr(writer, "_Writer__chunk_builder")  # noqa: B009 - name-mangled: the library's own state
    stats = getattr(writer, "_Writer__statistics")  # noqa: B009
    chunk_size: int = getattr(writer, "_Writer__chunk_size")  # noqa: B009
    finalize: Callable[[], None] = getattr(writer, "_Writer__finalize_chunk")  # noqa: B009
    records, indices, counts = chunk.record_writer, chunk.message_indices, stats.channel_message_counts
    pack, fields, opcode = _MESSAGE_HEAD.pack, _MESSAGE_FIELDS.size, int(Opcode.MESSAGE)

    def append(channel: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        buffer = records._buffer  # a new BytesIO after every chunk
        offset = buffer.tell()
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = indices.get(channel)
        if index is None:
            index = indices[channel] = MessageIndex(channel_id=channel, records=[])
        index.records.append((log_time, offset))
        chunk.num_messages += 1
        buffer.write(pack(opcode, fields + len(data), channel, sequence, log_time, publish_time))
        buffer.write(data)
        if buffer.tell() > chunk_size:
            finalize()

    return append


@cache
def fast_path_matches() -> bool:
    """Whether `_fast_appender` writes exactly the bytes mcap's Writer does, for the mcap installed: checked
    once per process over what a log does between messages (several chunks, out-of-order times, flushes, a
    channel registered midway, metadata and an attachment); if not, logs use the stock `add_message`."""

    def sample(make: Callable[[Writer], Append]) -> bytes:
        out = BytesIO()
        writer = Writer(out, chunk_size=256, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        channels = [writer.register_channel(f"t/{i}", MessageEncoding.MessagePack, 0) for i in range(2)]
        append = make(writer)
        for k in range(60):
            append(channels[k % len(channels)], 1000 + 10 * k - 25 * (k % 3), bytes([k]) * (k % 17), 7 * k, k // 2)
            if k == 20:
                channels.append(writer.register_channel("t/late", MessageEncoding.MessagePack, 0))
                writer.add_metadata(name="m", data={"k": str(k)})
            if k % 13 == 12:
                writer.flush()
            if k == 40:
                writer.add_attachment(create_time=k, log_time=k, name="a", media_type="text/plain", data=b"a")
        writer.finish()
        return out.getvalue()

    try:
        return sample(_fast_appender) == sample(_stock_appender)
    except Exception:  # another mcap version's internals: the stock path is always right
        return False


class LogError(FormationError, OSError):
    """A log file that cannot be written or read (an I/O failure)."""


class NotALogError(InputError):
    """The user named a file that is missing or is not an MCAP log."""


def check_log(path: Path) -> None:
    """Say exactly what is wrong with a path given as a log, before any reader sees it."""
    try:
        with open(path, "rb") as stream:
            head = stream.read(len(MAGIC))
    except FileNotFoundError:
        raise NotALogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise NotALogError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from None
    if not head:
        raise NotALogError(f"{path}: empty file, not an MCAP log (or one whose writer has not flushed yet)")
    if head != MAGIC:
        raise NotALogError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


@dataclass
class LogWriter:
    """Writes samples to an MCAP file, registering one channel per key on first use, flushing on a timer.

    A context manager: leaving the block, by an error too, finishes the file (summary and footer).
    A signal never cuts a record in half: inside `STOP.interruptible()` it raises once the record is whole.
    """

    path: Path
    chunk_size: int = 1 << 20
    flush_interval: float = FLUSH_INTERVAL
    _stream: IO[bytes] = field(init=False)
    _writer: Writer = field(init=False)
    _append: Append = field(init=False)
    _channels: dict[str, int] = field(init=False, default_factory=dict)
    _sequence: dict[int, int] = field(init=False, default_factory=dict)
    _last_flush: float = field(init=False, default=0.0)
    _finished: bool = field(init=False, default=False)
    messages: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        except OSError as exc:
            raise LogError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._append = (_fast_appender if fast_path_matches() else _stock_appender)(self._writer)
        try:
            with self._mcap():
                self._writer.start(profile=PROFILE, library=LIBRARY)
        except BaseException:
            self._stream.close()
            raise
        self._last_flush = time.monotonic()

    @contextmanager
    def _mcap(self, doing: str = "write") -> Iterator[None]:
        """A call into mcap's Writer: shielded (a signal never leaves half a record), and a failing disk a
        LogError. `write`, the recorder's once per message, does the same inline and skips the shield when no
        signal could raise."""
        try:
            with STOP.shielded():
                yield
        except OSError as exc:  # a full disk, a removed mount: the run cannot be recorded any more
            raise LogError(f"{self.path}: cannot {doing}: {exc.strerror or exc}") from None

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.finish()
            return
        with contextlib.suppress(Interrupted):  # finished all the same; the block's own error is the one to report
            self.finish()

    def write(self, key: str, data: bytes, log_time: int, publish_time: int) -> None:
        # A signal raised inside mcap's add_message would leave half a record in the chunk: shielded (the
        # recorder's loop is never interruptible, so it skips the shield's cost).
        try:
            if STOP.armed:
                with STOP.shielded():
                    self._write(key, data, log_time, publish_time)
            else:
                self._write(key, data, log_time, publish_time)
        except OSError as exc:  # a full disk, a removed mount: the run cannot be recorded any more
            raise LogError(f"{self.path}: cannot write: {exc.strerror or exc}") from None

    def _write(self, key: str, data: bytes, log_time: int, publish_time: int) -> None:
        channel = self._channels.get(key)
        if channel is None:
            channel = self._writer.register_channel(
                topic=key, message_encoding=MessageEncoding.MessagePack, schema_id=0
            )
            self._channels[key] = channel
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self._append(channel, log_time, data, publish_time, sequence)
        self.messages += 1

    def json_channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None:
        """Register a json channel with a jsonschema (what Foxglove and Lichtblick decode)."""
        with self._mcap():
            schema_id = self._writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.JSONSchema, data=json.dumps(schema).encode()
            )
        self.channel(topic, MessageEncoding.JSON, schema_id)

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        with self._mcap():
            schema_id: int = self._writer.register_schema(name=name, encoding=encoding, data=data)
        return schema_id

    def channel(self, topic: str, encoding: str, schema_id: int = 0, metadata: dict[str, str] | None = None) -> None:
        """Register a channel of any encoding (a copied log's); `write` then uses it for `topic`."""
        with self._mcap():
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=schema_id, metadata=metadata or {}
            )

    def write_record(self, topic: str, data: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        """A message copied from another log, with its own sequence number."""
        with self._mcap():
            self._append(self._channels[topic], log_time, data, publish_time, sequence)
            self.messages += 1

    def metadata(self, name: str, values: dict[str, str]) -> None:
        with self._mcap():
            self._writer.add_metadata(name=name, data=values)

    def attach(self, name: str, data: bytes, media_type: str = "application/toml", when: int | None = None) -> None:
        now = time.time_ns() if when is None else when
        with self._mcap():
            self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            with self._mcap():
                self._writer.flush()
            self._last_flush = now

    def finish(self) -> None:
        """Write the summary and footer and close the file; once, however often it is called."""
        if self._finished:
            return
        self._finished = True
        with self._mcap("finish"):
            try:
                self._writer.finish()
            finally:
                self._stream.close()  # inside the shield too: a signal must not skip the last buffered bytes


def run_metadata(
    scenario_source: str,
    overrides: Sequence[str],
    controller: str | None,
    *,
    fleet: str = "default",
    clock: str = "",
    faults: Sequence[str] = (),
) -> dict[str, str]:
    """The `run` metadata record: what is needed to rebuild the scenario from the log alone."""
    return {
        "scenario_source": scenario_source,
        "overrides": json.dumps(list(overrides)),
        "controller": controller or "",
        "fleet": fleet,
        "clock": clock,
        "faults": json.dumps(list(faults)),
    }


@dataclass
class RunLog:
    """Everything the tools need from a log, gathered in one pass: ground truth in tick order, settings,
    processes, and per channel the counts and the timing of observations and commands."""

    path: Path
    truths: list[Truth]
    run: dict[str, str]
    processes: dict[str, dict[str, Any]]
    scenario_text: str | None
    counts: dict[str, int]
    complete: bool
    invalid: int = 0
    damaged_chunks: int = 0
    """Chunks that did not decompress or held a record that did not fit in them (`LogRecords.damaged`)."""
    stats: dict[str, Any] | None = None
    """The world's `world/stats` sample: clock, wall time, latency, missed ticks."""
    events: list[Event] = field(default_factory=list)
    latencies: dict[str, list[float]] = field(default_factory=dict)
    """Per robot, seconds from the world's publishing of an observation to its receipt of the command for
    the same tick, both on the world's clock (its `world/timing` samples)."""
    answered: list[tuple[int, str]] = field(default_factory=list)
    """(tick, robot) of every command the world received during its own tick, from the same samples."""
    late_latencies: dict[str, list[float]] = field(default_factory=dict)
    """Per robot, the same latency for the commands that came after their tick had ended (realtime)."""
    unanswered: dict[str, int] = field(default_factory=dict)
    """Per robot, observations in the log with no command for their tick."""
    segments: int = 1
    ended: str = ""
    """Why the recorder stopped (RECORDER_METADATA; "" if the file does not say: a killed recorder's)."""


Message3 = tuple[Schema | None, ChannelRecord, Message]
Record = Message3 | Metadata | Attachment
RawMessage = tuple[ChannelRecord, int, int, int, bytes]
"""One message as the chunk walk yields it: its channel, sequence, log time, publish time and data."""


@dataclass
class LogRecords:
    """The records of a log file, read in one pass: `messages()` yields every message (with its schema and
    channel) and meanwhile gathers the metadata and attachment records into `others`; iterating the object
    gives both, messages first; `raw()` yields the same messages as plain tuples, for a reader that needs only
    their fields. Every log is read in file order, one chunk at a time, an unfinished one up to its first
    incomplete record. Once reading has ended, `complete` says whether the file was finished (it ends with a
    footer that points at a summary, and the closing magic), and `damaged` how many chunks did not decompress
    (skipped) or held a record that did not fit (their rest skipped)."""

    path: Path
    complete: bool = field(init=False, default=False)
    others: list[Metadata | Attachment] = field(init=False, default_factory=list)
    damaged: int = field(init=False, default=0)

    def __iter__(self) -> Iterator[Record]:
        yield from self.messages()
        yield from self.others

    def messages(self) -> Iterator[Message3]:
        schemas: dict[int, Schema] = {}
        for channel, sequence, log_time, publish_time, data in self._read(schemas):
            message = Message(
                channel_id=channel.id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence
            )
            yield schemas.get(channel.schema_id), channel, message

    def raw(self) -> Iterator[RawMessage]:
        return self._read({})

    def _read(self, schemas: dict[int, Schema]) -> Iterator[RawMessage]:
        self.others, self.damaged, self.complete = [], 0, False
        with open(self.path, "rb") as stream:
            # Not mcap's seeking reader: asked for file order, it decompresses every chunk before it yields the
            # first message, so reading held the whole log (190 MB for a 15 MB grid100 log; this, 21 MB).
            channels: dict[int, ChannelRecord] = {}
            try:
                for opcode, body in _file_records(stream):
                    if opcode == Opcode.CHUNK:
                        try:
                            chunk, size = get_chunk_data_stream(_parse(Chunk, body))  # the library's decompression
                        except _UNREADABLE_CHUNK:  # corrupt compressed data, or a compression mcap cannot read
                            self.damaged += 1
                            continue
                        records = chunk.read(size)
                    elif opcode in _OTHERS:
                        self.others.append(_parse(_OTHERS[opcode], body))
                        continue
                    elif opcode == Opcode.FOOTER:  # finished: its writer wrote the summary, the footer, the magic
                        self.complete = _parse(Footer, body).summary_start != 0
                        continue
                    else:  # a message, channel or schema outside any chunk is walked as a chunk of one
                        records = _RECORD_HEAD.pack(opcode, len(body)) + body
                    if (yield from _walk(records, channels, schemas)):
                        self.damaged += 1
            except _TRUNCATED:
                return


_UNREADABLE_CHUNK = (zstandard.ZstdError, RuntimeError, *_TRUNCATED)
"""What reading a whole chunk record raises when it is damaged: zstd's and lz4's (RuntimeError) decompression
errors, and what a damaged record raises (mcap's unsupported compression, a header that runs past the record)."""
_OTHERS: dict[int, type[Metadata | Attachment]] = {Opcode.METADATA: Metadata, Opcode.ATTACHMENT: Attachment}
_READ = {Opcode.CHUNK, Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA, *_OTHERS}
"""The top-level records a reader needs: the indexes and statistics (a tenth of the records) are skipped unread."""


def _file_records(stream: IO[bytes]) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of each top-level record in _READ after the magic, then of the footer if the file ends with it
    and the closing magic; up to the first record the file does not hold whole (an unfinished log)."""
    size = os.fstat(stream.fileno()).st_size
    position = stream.seek(len(MAGIC))
    head = _RECORD_HEAD.size
    while True:
        raw = stream.read(head)
        if len(raw) < head:
            return
        opcode, length = _RECORD_HEAD.unpack(raw)
        position += head + length
        if position > size:  # a record cut off by the end of the file (or a damaged length): never allocated
            return
        if opcode in _READ:
            yield opcode, stream.read(length)
        elif opcode == Opcode.FOOTER:
            body = stream.read(length)
            if position + len(MAGIC) == size and stream.read(len(MAGIC)) == MAGIC:
                yield opcode, body
            return
        else:
            stream.seek(length, os.SEEK_CUR)


def _parse(record: Any, body: bytes) -> Any:
    """A record other than a message, by the library's own parser for its type."""
    return record.read(ReadDataStream(BytesIO(body)))


def _walk(
    records: bytes, channels: dict[int, ChannelRecord], schemas: dict[int, Schema]
) -> Generator[RawMessage, None, bool]:
    """The messages among a chunk's records, by one struct unpack each instead of mcap's record objects read field
    by field (three quarters of analyze's time went to mcap's StreamReader); channel and schema records are
    parsed by the library. Returns whether the chunk was damaged: a record that does not fit in it ends the
    chunk, not the file. tests/analysis/test_log.py checks that this reads what the StreamReader does."""
    head, fields = _RECORD_HEAD.unpack_from, _MESSAGE_FIELDS.unpack_from
    skip, fixed = _RECORD_HEAD.size, _MESSAGE_FIELDS.size
    end = len(records)
    offset = 0
    while offset < end:
        if end - offset < skip:
            return True
        opcode, length = head(records, offset)
        body = offset + skip
        offset = body + length
        if offset > end:
            return True
        if opcode == Opcode.MESSAGE:
            if length < fixed:
                return True
            channel_id, sequence, log_time, publish_time = fields(records, body)
            channel = channels.get(channel_id)
            if channel is not None:
                yield channel, sequence, log_time, publish_time, records[body + fixed : offset]
        elif opcode == Opcode.CHANNEL:
            channel = _parse(ChannelRecord, records[body:offset])
            channels[channel.id] = channel
        elif opcode == Opcode.SCHEMA:
            schema = _parse(Schema, records[body:offset])
            schemas[schema.id] = schema
    return False


def segment_path(path: Path, n: int) -> Path:
    """The n-th extra segment of a log: run.mcap, run.1.mcap, run.2.mcap, ... (a restarted recorder's files)."""
    return path if n == 0 else path.with_name(f"{path.stem}.{n}{path.suffix}")


def segments(path: Path) -> list[Path]:
    """The files of one run: the log and the segments a restarted recorder wrote after it."""
    found = [path]
    while (more := segment_path(path, len(found))).exists():
        found.append(more)
    return found


def read_run(path: str | Path) -> RunLog:
    """Read a run log, with all its segments, as one run. An unfinished file (its recorder was killed) is read
    up to its last complete chunk."""
    path = Path(path)
    with collector_paused():
        files = segments(path)
        log = _read_run(files[0])
        for more in files[1:]:
            _merge(log, _read_run(more))
        log.segments = len(files)
        return log


def _merge(log: RunLog, more: RunLog) -> None:
    known = {g.tick for g in log.truths}
    log.truths = sorted([*log.truths, *(g for g in more.truths if g.tick not in known)], key=lambda g: g.tick)
    for topic, n in more.counts.items():
        log.counts[topic] = log.counts.get(topic, 0) + n
    log.events += more.events
    log.invalid += more.invalid
    log.damaged_chunks += more.damaged_chunks
    log.complete = log.complete and more.complete
    log.stats = more.stats or log.stats
    log.ended = more.ended
    log.processes = {**log.processes, **more.processes}
    log.run = log.run or more.run
    log.scenario_text = log.scenario_text or more.scenario_text
    for rid, values in more.latencies.items():
        log.latencies.setdefault(rid, []).extend(values)
    for rid, values in more.late_latencies.items():
        log.late_latencies.setdefault(rid, []).extend(values)
    log.answered += more.answered
    for rid, n in more.unanswered.items():
        log.unanswered[rid] = log.unanswered.get(rid, 0) + n


def _read_run(path: Path) -> RunLog:
    check_log(path)
    truths: dict[int, Truth] = {}
    source = LogRecords(path)
    log = RunLog(path, [], {}, {}, None, {}, complete=False)
    # Per channel id: its topic, its role (_role) and the publish time of each of its messages (raw uint64s,
    # so that the million observations and commands cost one append each; counts and tick sets come after).
    channels: dict[int, tuple[str, str, tuple[str, str] | None, array[int]]] = {}
    for channel, _, _, publish_time, data in source.raw():
        role = channels.get(channel.id)
        if role is None:
            role = channels[channel.id] = (channel.topic, *_role(channel.topic), array("Q"))
        role[3].append(publish_time)
        kind = role[1]
        if not kind:
            continue
        if kind == "truth":
            try:
                truth = decode_truth(data)
            except ValueError:
                log.invalid += 1
                continue
            truths.setdefault(truth.tick, truth)
        elif kind == "event":
            try:
                log.events.append(decode_event(data))
            except ValueError:
                log.invalid += 1
        elif kind == "stats":
            log.stats = _plain_map(data)
        elif kind == "timing" and not _timing(log, data):
            log.invalid += 1
    for record in source.others:
        if isinstance(record, Metadata):
            if record.name == RUN_METADATA:
                log.run = dict(record.metadata)
            elif record.name == PROCESS_METADATA:
                log.processes = {name: json.loads(text) for name, text in record.metadata.items()}
            elif record.name == RECORDER_METADATA:
                log.ended = str(record.metadata.get("ended", ""))
        elif record.name == SCENARIO_ATTACHMENT:
            log.scenario_text = record.data.decode("utf-8", errors="replace")
    log.complete = source.complete
    log.damaged_chunks = source.damaged
    log.truths = [truths[k] for k in sorted(truths)]
    observed: dict[str, list[array[int]]] = {}
    commanded: dict[str, list[array[int]]] = {}
    for topic, _, stream, times in channels.values():
        log.counts[topic] = log.counts.get(topic, 0) + len(times)
        if stream is not None:
            rid, direction = stream
            (observed if direction == "obs" else commanded).setdefault(rid, []).append(times)
    for rid, obs_times in observed.items():
        log.unanswered[rid] = _unanswered(obs_times, commanded.get(rid, []))
    return log


def _unanswered(observed: list[array[int]], commanded: list[array[int]]) -> int:
    """How many distinct observation times have no command at the same time, by numpy sorts over the raw
    uint64 arrays (a set of their million ints takes twice as long); numpy is imported here, so that the
    recorder never loads it."""
    import numpy as np

    def sorted_times(arrays: list[array[int]]) -> Any:
        return np.sort(np.concatenate([np.frombuffer(a, np.uint64) for a in arrays] or [np.zeros(0, np.uint64)]))

    ticks, answered = sorted_times(observed), sorted_times(commanded)
    ticks = ticks[np.r_[True, ticks[1:] != ticks[:-1]]] if ticks.size else ticks
    if not answered.size:
        return int(ticks.size)
    at = np.minimum(np.searchsorted(answered, ticks), answered.size - 1)
    return int((answered[at] != ticks).sum())


def _role(topic: str) -> tuple[str, tuple[str, str] | None]:
    """What a channel carries, worked out once per channel: the kind of sample reading decodes ('' for none)
    and, for a robot's observations or commands (formation/FLEET/world/ID/obs, .../robot/ID/cmd), (ID, obs|cmd)."""
    parts = topic.split("/")
    if parts[0] != "formation":
        return "", None
    if len(parts) == 5 and parts[4] in ("obs", "cmd"):
        return "", (parts[3], parts[4])
    if len(parts) >= 4 and parts[2] == "event":
        return "event", None
    if len(parts) == 4 and parts[2] == "world" and parts[3] in ("truth", "stats", "timing"):
        return parts[3], None
    return "", None


def _timing(log: RunLog, data: bytes) -> bool:
    """Add a `world/timing` sample's answers and latencies, late ones apart; False if it is not a valid one."""
    doc = _plain_map(data)
    if doc is None or doc.get("type") != "timing":
        return False
    on_time = _timing_entries(doc, "")
    late = _timing_entries(doc, "late_") if any(f"late_{k}" in doc for k in ("tick", "robot", "latency")) else []
    if on_time is None or late is None:
        return False
    for tick, rid, value in on_time:
        log.latencies.setdefault(rid, []).append(value)
        log.answered.append((tick, rid))
    for _, rid, value in late:
        log.late_latencies.setdefault(rid, []).append(value)
    return True


def _timing_entries(doc: dict[str, Any], prefix: str) -> list[tuple[int, str, float]] | None:
    """The valid (tick, robot, latency) entries under `prefix`; None if the lists themselves are malformed."""
    ticks, robots, values = doc.get(f"{prefix}tick"), doc.get(f"{prefix}robot"), doc.get(f"{prefix}latency")
    if not (isinstance(ticks, list) and isinstance(robots, list) and isinstance(values, list)):
        return None
    if not len(ticks) == len(robots) == len(values):
        return None
    return [
        (tick, rid, value)
        for tick, rid, value in zip(ticks, robots, values, strict=True)
        if isinstance(tick, int) and isinstance(rid, str) and isinstance(value, float) and 0.0 <= value < 1e6
    ]


def _plain_map(data: bytes) -> dict[str, Any] | None:
    try:
        doc = msgpack.unpackb(data, raw=False)
    except Exception:  # not msgpack: not the world's sample
        return None
    return doc if isinstance(doc, dict) else None


def repair(source: str | Path, target: str | Path) -> tuple[int, bool]:
    """Copy every readable record of `source` into a finished MCAP file `target`.

    Returns the number of messages copied and whether `source` was already complete.
    """
    source, target = Path(source), Path(target)
    check_log(source)
    if source.resolve() == target.resolve():
        raise NotALogError(f"{target}: must differ from the file being repaired")
    every = LogRecords(source)
    schemas: dict[int, int] = {}
    channels: set[int] = set()
    with LogWriter(target) as writer:
        for record in every:
            if type(record) is tuple:
                schema, channel, message = record
                if channel.id not in channels:
                    channels.add(channel.id)
                    schema_id = 0
                    if schema is not None:
                        if schema.id not in schemas:
                            schemas[schema.id] = writer.schema(schema.name, schema.encoding, schema.data)
                        schema_id = schemas[schema.id]
                    writer.channel(channel.topic, channel.message_encoding, schema_id, dict(channel.metadata))
                writer.write_record(
                    channel.topic, message.data, message.log_time, message.publish_time, message.sequence
                )
            elif isinstance(record, Metadata):
                writer.metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.attach(record.name, record.data, record.media_type, record.log_time)
        copied = writer.messages
    return copied, every.complete
