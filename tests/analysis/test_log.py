"""The MCAP run log: what is written is read back, and an unfinished file is read up to its last complete chunk."""

from __future__ import annotations

import io
import json
import os
import random
import signal
import struct
import time
import tracemalloc
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Attachment, Message, Metadata, Schema
from mcap.records import Channel as ChannelRecord
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from formation.analysis.log import (
    PROCESS_METADATA,
    RUN_METADATA,
    SCENARIO_ATTACHMENT,
    LogError,
    LogRecords,
    LogWriter,
    NotALogError,
    _fast_appender,
    _stock_appender,
    fast_path_matches,
    read_run,
    run_metadata,
)
from formation.protocol.errors import Interrupted
from formation.protocol.messages import Truth
from formation.protocol.stop import STOP
from formation.protocol.wire import encode_map, encode_truth

IDS = ("R", "F1")


def truth(k: int) -> Truth:
    return Truth(
        k, k * 0.01, IDS, ((k, 0.0, 0.0), (k - 15.0, 0.0, 0.0)), ((2.5, 0.0),) * 2, ("lead", "vr"), (True,) * 2
    )


def write_log(path: Path, ticks: int, flush_every: int = 0) -> None:
    writer = LogWriter(path, flush_interval=0.0 if flush_every else 3600.0)
    writer.attach(SCENARIO_ATTACHMENT, b"[run]\nduration = 1.0\n")
    writer.metadata(RUN_METADATA, run_metadata("column.toml", ["run.seed=3"], None, clock="lockstep"))
    for k in range(ticks):
        writer.write("formation/default/world/truth", encode_truth(truth(k)), 1000 + k, k * 10_000_000)
        writer.write("formation/default/robot/F1/cmd", b"\x80", 1000 + k, k * 10_000_000)
        if flush_every and k % flush_every == flush_every - 1:
            writer.maybe_flush()
    writer.metadata(PROCESS_METADATA, {"F1": json.dumps({"role": "agent", "pid": 42, "host": "h"})})
    writer.finish()


def test_a_finished_log_reads_back_completely(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_log(path, 300)
    log = read_run(path)
    assert log.complete and log.invalid == 0
    assert [g.tick for g in log.truths] == list(range(300)) and log.truths[7] == truth(7)
    assert log.counts == {"formation/default/world/truth": 300, "formation/default/robot/F1/cmd": 300}
    assert log.run["overrides"] == '["run.seed=3"]' and log.run["clock"] == "lockstep"
    assert log.processes == {"F1": {"role": "agent", "pid": 42, "host": "h"}}
    assert log.scenario_text == "[run]\nduration = 1.0\n"
    with open(path, "rb") as f:
        channel = next(iter(make_reader(f).get_summary().channels.values()))  # type: ignore[union-attr]
    assert channel.message_encoding == "msgpack"


def test_reading_a_finished_log_holds_about_one_chunk_not_the_whole_log(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    with LogWriter(path) as writer:  # 24 MB of incompressible payloads: about 24 chunks of 1 MB
        for k in range(12_000):
            writer.write("formation/default/world/F1/obs", os.urandom(2048), 1000 + k, k * 10_000_000)
    records = LogRecords(path)
    tracemalloc.start()
    try:
        count = sum(1 for _ in records.messages())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert records.complete and count == 12_000
    assert peak < 8 << 20, f"{peak / 2**20:.1f} MB held while reading a 24 MB log"


def test_the_fast_message_path_writes_the_bytes_of_mcaps_own_add_message() -> None:
    assert fast_path_matches()  # with the mcap installed, logs take the fast path

    def log_bytes(appender) -> bytes:  # type: ignore[no-untyped-def]
        rng, out = random.Random(5), io.BytesIO()
        writer = Writer(out, chunk_size=LogWriter.chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="p", library="l")
        channels = [
            writer.register_channel(f"formation/x/robot/R{i}/pose", MessageEncoding.MessagePack, 0) for i in range(30)
        ]
        append, sequences = appender(writer), [0] * 30
        for k in range(20_000):  # several 1 MB chunks; receipt times out of order by up to 5 ms
            c = rng.randrange(30)
            data = rng.randbytes(rng.choice((0, 1, 60, 200, 5000)))
            append(channels[c], 10**18 + k * 10**5 - rng.randrange(5 * 10**6), data, k * 10**7, sequences[c])
            sequences[c] += 1
        writer.finish()
        return out.getvalue()

    fast = log_bytes(_fast_appender)
    assert len(fast) > 3 * LogWriter.chunk_size and fast == log_bytes(_stock_appender)


def library_records(path: Path) -> tuple[list[tuple[object, ...]], list[object]]:
    """What mcap's own StreamReader reads of a file, up to the first record it cannot: the messages of known
    channels (schema name, topic, sequence, times, data) and the metadata and attachment records."""
    channels: dict[int, ChannelRecord] = {}
    schemas: dict[int, str] = {}
    messages: list[tuple[object, ...]] = []
    others: list[object] = []
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Schema):
                    schemas[r.id] = r.name
                elif isinstance(r, ChannelRecord):
                    channels[r.id] = r
                elif isinstance(r, Message) and r.channel_id in channels:
                    channel = channels[r.channel_id]
                    messages.append(
                        (schemas.get(channel.schema_id), channel.topic, r.sequence, r.log_time, r.publish_time, r.data)
                    )
                elif isinstance(r, Metadata | Attachment):
                    others.append(r)
        except Exception:  # the library has many ways of saying "cut here"
            pass
    return messages, others


def library_finished(path: Path) -> bool:
    """mcap's own answer to "was this file finished": its seeking reader finds a summary through the footer."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # the library has many ways of saying "not a finished file"
        return False


def read_complete(path: Path) -> bool:
    records = LogRecords(path)
    for _ in records.raw():
        pass
    return records.complete


def our_records(path: Path) -> tuple[list[tuple[object, ...]], list[object]]:
    records = LogRecords(path)
    messages = [
        (None if schema is None else schema.name, channel.topic, m.sequence, m.log_time, m.publish_time, m.data)
        for schema, channel, m in records.messages()
    ]
    raw = LogRecords(path)
    assert [(c.topic, *rest) for c, *rest in raw.raw()] == [m[1:] for m in messages]
    assert records.complete == raw.complete
    return messages, records.others


def mixed_log(path: Path, compression: CompressionType, chunked: bool) -> None:
    """Several chunks, a schema, channels registered midway, metadata and an attachment between messages, empty
    and large payloads, receipt times out of order."""
    rng = random.Random(11)
    with open(path, "wb") as out:
        writer = Writer(out, chunk_size=4096, compression=compression, use_chunking=chunked)
        writer.start(profile="p", library="l")
        schema = writer.register_schema("s", "jsonschema", b'{"type": "object"}')
        channels = [writer.register_channel("a", MessageEncoding.MessagePack, 0)]
        for k in range(3000):
            if k in (400, 1700):
                channels.append(writer.register_channel(f"c{k}", MessageEncoding.JSON, schema, {"k": str(k)}))
            if k in (900, 2500):
                writer.add_metadata(f"m{k}", {"k": str(k)})
                writer.add_attachment(k, k, f"at{k}", "text/plain", rng.randbytes(300))
            data = rng.randbytes(rng.choice((0, 1, 30, 900)))
            writer.add_message(rng.choice(channels), 10**9 + k - rng.randrange(50), data, k, k % 65536)
        writer.finish()


@pytest.mark.parametrize(
    ("compression", "chunked"),
    [
        (CompressionType.ZSTD, True),
        (CompressionType.LZ4, True),
        (CompressionType.NONE, True),
        (CompressionType.NONE, False),
    ],
)
def test_the_chunk_walk_reads_what_mcaps_stream_reader_reads_whole_or_cut(
    tmp_path: Path, compression: CompressionType, chunked: bool
) -> None:
    whole = tmp_path / "whole.mcap"
    mixed_log(whole, compression, chunked)
    expected = library_records(whole)
    assert len(expected[0]) == 3000 and len(expected[1]) == 4
    assert read_complete(whole) and library_finished(whole)
    assert our_records(whole) == expected
    data, cut = whole.read_bytes(), tmp_path / "cut.mcap"
    for end in sorted({*random.Random(3).sample(range(9, len(data)), 60), len(data) - 1}):
        cut.write_bytes(data[:end])
        assert our_records(cut) == library_records(cut), f"cut at {end} of {len(data)} bytes"
        assert read_complete(cut) == library_finished(cut), f"cut at {end} of {len(data)} bytes"
    # A damaged length (the first record after the header claims 2**62 bytes) ends the read, allocating nothing.
    header_end = 8 + 9 + int.from_bytes(data[9:17], "little")
    damaged = data[: header_end + 1] + (2**62).to_bytes(8, "little") + data[header_end + 9 :]
    cut.write_bytes(damaged)
    assert our_records(cut) == library_records(cut) == ([], [])
    assert not read_complete(cut) and library_finished(cut)  # finished, but not readable to its footer: not complete


def chunk_offset(data: bytes, chunk_number: int) -> int:
    """Where the n-th chunk record of a log starts (MCAP spec: opcode, length, then the body)."""
    offset, chunks = 8, 0
    while True:
        opcode, length = struct.unpack_from("<BQ", data, offset)
        if opcode == 0x06:
            chunks += 1
            if chunks == chunk_number:
                return offset
        offset += 9 + length


def first_message_length_offset(data: bytes, chunk_number: int) -> int:
    """Where, in an uncompressed log, the length field of the first message of the n-th chunk is."""
    offset = chunk_offset(data, chunk_number)
    (compression_length,) = struct.unpack_from("<I", data, offset + 9 + 28)
    inner = offset + 9 + 32 + compression_length + 8
    while data[inner] != 0x05:
        inner += 9 + struct.unpack_from("<Q", data, inner + 1)[0]
    return inner + 1


def test_a_chunk_that_does_not_decompress_is_skipped_and_counted(tmp_path: Path) -> None:
    whole = tmp_path / "whole.mcap"
    mixed_log(whole, CompressionType.ZSTD, chunked=True)
    data = bytearray(whole.read_bytes())
    frame = chunk_offset(bytes(data), 3) + 9 + 32 + len("zstd") + 8  # its compressed records: a zstd frame
    data[frame : frame + 8] = b"\xff" * 8  # no longer a frame
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    records = LogRecords(damaged)
    ours = [(c.topic, *rest) for c, *rest in records.raw()]
    library = [m[1:] for m in library_records(whole)[0]]
    assert records.damaged == 1 and 0 < len(library) - len(ours) < 100 and ours[-1] == library[-1]


@pytest.mark.parametrize("length", [5, 10**9])
def test_a_damaged_record_inside_a_chunk_ends_that_chunk_not_the_read(tmp_path: Path, length: int) -> None:
    whole = tmp_path / "whole.mcap"
    mixed_log(whole, CompressionType.NONE, chunked=True)
    data = bytearray(whole.read_bytes())
    at = first_message_length_offset(bytes(data), 3)
    data[at : at + 8] = length.to_bytes(8, "little")
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    records = LogRecords(damaged)
    ours = [(c.topic, *rest) for c, *rest in records.raw()]
    library = [m[1:] for m in library_records(whole)[0]]
    lost = [m for m in library if m not in ours]
    assert records.damaged == 1 and records.complete
    assert ours == [m for m in library if m not in lost]  # the same order, only what the damaged chunk held
    assert 0 < len(lost) < 100 and ours[-1] == library[-1]  # one chunk's messages (4 KB chunks), then on to the end
    log = read_run(damaged)
    assert log.damaged_chunks == 1


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.77, 0.999])
def test_a_log_cut_at_any_byte_is_read_up_to_its_last_complete_chunk(tmp_path: Path, fraction: float) -> None:
    whole = tmp_path / "whole.mcap"
    write_log(whole, 1000, flush_every=50)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    log = read_run(cut)
    assert not log.complete
    ticks = [g.tick for g in log.truths]
    assert ticks == list(range(len(ticks)))
    # Chunks hold 50 ticks; everything before the cut chunk survives.
    assert len(ticks) >= int(1000 * fraction) - 100


def test_the_writer_flushes_on_its_timer(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    writer = LogWriter(path, flush_interval=0.05)
    writer.write("k", b"\x80", 1, 1)
    writer.maybe_flush()
    before = path.stat().st_size
    time.sleep(0.06)
    writer.write("k", b"\x80", 2, 2)
    writer.maybe_flush()
    assert path.stat().st_size > before
    writer.finish()


def test_the_writer_finishes_its_file_when_the_block_fails(tmp_path: Path) -> None:
    path = tmp_path / "failed.mcap"
    with pytest.raises(RuntimeError), LogWriter(path) as writer:
        writer.write("formation/default/world/truth", encode_truth(truth(0)), 1, 0)
        raise RuntimeError("the run broke")
    log = read_run(path)
    assert log.complete and [g.tick for g in log.truths] == [0]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full (Linux)")
def test_a_full_disk_is_a_log_error_naming_the_file_from_any_call() -> None:
    writer = LogWriter(Path("/dev/full"), flush_interval=0.0)
    with pytest.raises(LogError, match="/dev/full: cannot write"):  # more than the buffer: it reaches the disk
        writer.attach(SCENARIO_ATTACHMENT, b"x" * (1 << 16))
    with pytest.raises(LogError, match="/dev/full: cannot write"):
        writer.metadata(RUN_METADATA, {"big": "y" * (1 << 16)})
    with pytest.raises(LogError, match="/dev/full: cannot finish"):
        writer.finish()


def test_a_file_that_is_not_an_mcap_is_named_as_such(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("[run]\nduration = 1.0\n")
    with pytest.raises(NotALogError, match="not an MCAP file"):
        read_run(text)
    with pytest.raises(NotALogError, match="no such file"):
        read_run(tmp_path / "missing.mcap")


def test_link_latencies_come_from_the_worlds_timing_samples(tmp_path: Path) -> None:
    path = tmp_path / "timed.mcap"
    timing = {"tick": [0, 0, 1], "robot": ["R", "F1", "R"], "latency": [0.001, 0.002, 0.003]}
    with LogWriter(path) as writer:
        writer.write("formation/default/world/timing", encode_map("timing", timing), 1, 0)
        writer.write("formation/default/world/timing", b"\xc1", 2, 0)
    log = read_run(path)
    assert log.latencies == {"R": [0.001, 0.003], "F1": [0.002]}
    assert log.answered == [(0, "R"), (0, "F1"), (1, "R")] and log.invalid == 1


def test_late_answers_are_kept_apart_from_the_answers_in_time(tmp_path: Path) -> None:
    path = tmp_path / "late.mcap"
    timing = {"tick": [3], "robot": ["R"], "latency": [0.004], "late_tick": [2, 2], "late_robot": ["F1", "F2"]}
    with LogWriter(path) as writer:
        late = {**timing, "late_latency": [0.012, -1.0]}  # a negative latency is not a latency: dropped
        writer.write("formation/default/world/timing", encode_map("timing", late), 1, 0)
        ragged = {**timing, "late_latency": [0.011]}  # lists of different lengths: the whole sample is invalid
        writer.write("formation/default/world/timing", encode_map("timing", ragged), 2, 0)
    log = read_run(path)
    assert log.latencies == {"R": [0.004]} and log.answered == [(3, "R")]
    assert log.late_latencies == {"F1": [0.012]} and log.invalid == 1


def test_unanswered_observations_count_distinct_ticks_without_a_command(tmp_path: Path) -> None:
    path = tmp_path / "links.mcap"
    tick_ns = 50_000_000
    with LogWriter(path) as writer:
        for k in [*range(10), 3]:  # tick 3 observed twice
            writer.write("formation/default/robot/F1/obs", b"\x80", k, k * tick_ns)
        for k in (0, 1, 2, 5, 9, 11):  # tick 11 answered but never observed
            writer.write("formation/default/robot/F1/cmd", b"\x80", k, k * tick_ns)
        for k in range(3):
            writer.write("formation/default/robot/R/obs", b"\x80", k, k * tick_ns)
        writer.write("formation/default/robot/F2/obs", b"\x80", 0, 2**64 - 1)  # the largest MCAP time
        writer.write("formation/default/robot/F2/cmd", b"\x80", 0, 2**64 - 2)
    log = read_run(path)
    assert log.unanswered == {"F1": 5, "R": 3, "F2": 1}
    assert log.counts["formation/default/robot/F1/obs"] == 11 and log.counts["formation/default/robot/F1/cmd"] == 6


@pytest.mark.parametrize("size", [8, 9, 20, 36])
def test_a_file_shorter_than_a_footer_reads_as_an_empty_unfinished_log(tmp_path: Path, size: int) -> None:
    whole = tmp_path / "whole.mcap"
    write_log(whole, 10)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[:size])
    log = read_run(cut)
    assert not log.complete and log.truths == [] and log.counts == {}


class SignallingTopic(str):
    """A topic whose hashing, inside `LogWriter.write`, delivers SIGINT to this process once."""

    delivered = False

    def __hash__(self) -> int:
        if not SignallingTopic.delivered:
            SignallingTopic.delivered = True
            signal.raise_signal(signal.SIGINT)
        return str.__hash__(self)


@pytest.mark.usefixtures("stop_installed")
def test_a_signal_during_a_write_takes_effect_once_the_record_is_whole(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    SignallingTopic.delivered = False
    with LogWriter(path) as writer, pytest.raises(Interrupted), STOP.interruptible():
        writer.write("formation/default/world/truth", encode_truth(truth(0)), 1, 0)
        writer.write(SignallingTopic("formation/default/robot/F1/cmd"), b"\x80", 2, 0)
        writer.write("formation/default/world/truth", encode_truth(truth(1)), 3, 0)
    assert SignallingTopic.delivered and writer.messages == 2
    with open(path, "rb") as stream:
        topics = [channel.topic for _, channel, _ in make_reader(stream).iter_messages()]
    assert topics == ["formation/default/world/truth", "formation/default/robot/F1/cmd"]
    assert read_run(path).complete
