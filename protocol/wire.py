"""The msgpack wire format: one encoder and one validating decoder per message.

Every payload is a msgpack map with `version` and `type`. Decoders treat their input as untrusted:
bounded sizes, exact types, finite numbers, known modes; anything else raises `DecodeError`, which a
process counts and drops. A decoder never raises anything else.

A robot's state (its broadcast) travels as one positional array, `STATE_FIELDS` in order: in a pose message
its `ref` slot holds the relayed reference state (another such array, whose own `ref` is nil); in an
observation it holds an index into the observation's `refs`, where each distinct relayed state is written
once, however many neighbours relay it.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import msgpack

from formation.protocol.errors import DecodeError
from formation.protocol.messages import MODES, Broadcast, Command, Event, Observation, Truth

VERSION = 1
"""The version of every message type whose layout has not changed since the first."""
STATE_VERSION = 2
"""The version of the two messages that carry states, pose and obs (version 1 wrote each state as a map and
repeated a relayed state in every neighbour that relayed it)."""
VERSIONS = {"pose": STATE_VERSION, "obs": STATE_VERSION}
MAX_PAYLOAD = 1 << 20
MAX_NEIGHBOURS = 1024
MAX_LEADERS = 8
MAX_TEXT = 256
MAX_COORD = 1e9
MAX_TICK = 1 << 53
STATE_FIELDS = (
    "id",
    "tick",
    "t",
    "x",
    "y",
    "theta",
    "v",
    "omega",
    "priority",
    "mode",
    "leaders",
    "ref",
    "lead",
    "stuck",
)
"""The positions of a state's array: Broadcast's fields in its order, pinned here so that a change to Broadcast
cannot change the format unnoticed (a test holds the two equal)."""
_STATE_LEN = len(STATE_FIELDS)


def _state_row(b: Broadcast, ref: Any) -> list[Any]:
    """The state's array, with `ref` in the ref slot (spelt out, not read through STATE_FIELDS: the world encodes
    a hundred observations a tick; test_wire holds the two orders equal). msgpack writes the tuple as an array."""
    return [b.id, b.tick, b.t, b.x, b.y, b.theta, b.v, b.omega, b.priority, b.mode, b.leaders, ref, b.lead, b.stuck]


_FLOATS = struct.Struct("<6d")


def _exact_key(b: Broadcast) -> tuple[Any, ...]:
    """Equal only for bit-identical states: -0.0 is not 0.0 here, as it is not to atan2."""
    floats = _FLOATS.pack(b.t, b.x, b.y, b.theta, b.v, b.omega)
    return (b.id, b.tick, b.priority, b.mode, b.leaders, b.lead, b.stuck, floats)


def encode_broadcast(b: Broadcast) -> bytes:
    # A relayed state carries no relay of its own (one level deep): its `ref` is written nil.
    ref = None if b.ref is None else _state_row(b.ref, None)
    return _pack({"version": STATE_VERSION, "type": "pose", "state": _state_row(b, ref)})


def encode_command(c: Command) -> bytes:
    return _pack(
        {"version": VERSION, "type": "cmd", "id": c.id, "tick": c.tick, "v": c.v, "omega": c.omega, "mode": c.mode}
    )


def encode_observation(o: Observation) -> bytes:
    slots: dict[tuple[Any, ...], int] = {}
    refs: list[list[Any]] = []
    rows = []
    for b in o.neighbours:
        slot = None
        if b.ref is not None:
            key = _exact_key(b.ref)
            slot = slots.get(key)
            if slot is None:
                slot = slots[key] = len(refs)
                refs.append(_state_row(b.ref, None))
        rows.append(_state_row(b, slot))
    return _pack(
        {
            "version": STATE_VERSION,
            "type": "obs",
            "id": o.id,
            "tick": o.tick,
            "t": o.t,
            "x": o.x,
            "y": o.y,
            "theta": o.theta,
            "neighbours": rows,
            "refs": refs,
        }
    )


def encode_event(e: Event) -> bytes:
    return _pack({"version": VERSION, "type": "event", "kind": e.kind, "t": e.t, "robot": e.robot, "detail": e.detail})


def encode_truth(g: Truth) -> bytes:
    doc = {
        "version": VERSION,
        "type": "truth",
        "tick": g.tick,
        "t": g.t,
        "ids": list(g.ids),
        "x": [p[0] for p in g.poses],
        "y": [p[1] for p in g.poses],
        "theta": [p[2] for p in g.poses],
        "v": [c[0] for c in g.commands],
        "omega": [c[1] for c in g.commands],
        "mode": list(g.modes),
        "live": list(g.live),
    }
    if g.saturated:  # only when the motors clamped someone: unlimited runs keep the shorter record
        doc["saturated"] = list(g.saturated)
    return _pack(doc)


def encode_stamp(sim_time: float) -> bytes:
    """The Zenoh attachment of every sample we publish: simulated time in integer nanoseconds."""
    return round(sim_time * 1e9).to_bytes(8, "little", signed=True)


def decode_stamp(attachment: bytes | None) -> int | None:
    """Simulated time (ns) from an attachment, or None if it is not one of ours."""
    if attachment is None or len(attachment) != 8:
        return None
    value = int.from_bytes(attachment, "little", signed=True)
    return value if value >= 0 else None


def encode_map(kind: str, fields: dict[str, Any]) -> bytes:
    """A plain message (info, roster, stats, end): a msgpack map with version and type, read by any decoder."""
    return _pack({"version": VERSION, "type": kind, **fields})


def _pack(doc: dict[str, Any]) -> bytes:
    data: bytes = msgpack.packb(doc, use_bin_type=True)
    return data


def decode_broadcast(data: bytes) -> Broadcast:
    doc = _envelope(data, "pose")
    row = doc.get("state")
    return _plain_state(row, None, False) or _checked_state(row, "state.", None, False)


def decode_command(data: bytes) -> Command:
    doc = _envelope(data, "cmd")
    v, omega = _numbers(doc, _POSE_NUMBERS[4:])
    return Command(_text(doc, "id"), _tick(doc, "tick"), v, omega, _mode(doc))


def decode_observation(data: bytes) -> Observation:
    doc = _envelope(data, "obs")
    rows, relayed = _array(doc, "neighbours"), _array(doc, "refs")
    # The fast check first; the checked one (and its label for the error) only for a state that fails it.
    refs = tuple(
        _plain_state(row, (), True) or _checked_state(row, f"refs[{i}].", (), True) for i, row in enumerate(relayed)
    )
    neighbours = tuple(
        _plain_state(row, refs, False) or _checked_state(row, f"neighbours[{i}].", refs, False)
        for i, row in enumerate(rows)
    )
    t, x, y, theta = _numbers(doc, _POSE_NUMBERS[:4])
    return Observation(_text(doc, "id"), _tick(doc, "tick"), t, x, y, theta, neighbours)


def decode_event(data: bytes) -> Event:
    doc = _envelope(data, "event")
    return Event(
        _text(doc, "kind"), _number(doc, "t"), _text(doc, "robot", allow_empty=True), _text(doc, "detail", True)
    )


def decode_truth(data: bytes) -> Truth:
    doc = _envelope(data, "truth")
    ids = doc.get("ids")
    if not isinstance(ids, list) or not ids or len(ids) > MAX_NEIGHBOURS:
        raise DecodeError(f"ids: must be a non-empty array of at most {MAX_NEIGHBOURS}")
    n = len(ids)
    if not _all_names(ids):
        ids = [_text({"id": rid}, "id", where=f"ids[{i}].") for i, rid in enumerate(ids)]
    columns = {key: _column(doc, key, n) for key in ("x", "y", "theta", "v", "omega")}
    modes = doc.get("mode")
    if not isinstance(modes, list) or len(modes) != n:
        raise DecodeError(f"mode: must be an array of {n} modes")
    if not _all_modes(modes):
        modes = [_mode({"mode": m}, f"mode[{i}].") for i, m in enumerate(modes)]
    live = doc.get("live")
    if not isinstance(live, list) or len(live) != n or set(map(type, live)) != {bool}:
        raise DecodeError(f"live: must be an array of {n} booleans")
    saturated = doc.get("saturated", [])
    flags = isinstance(saturated, list) and set(map(type, saturated)) <= {bool}
    if not flags or len(saturated) not in (0, n):
        raise DecodeError(f"saturated: must be an array of {n} booleans")
    return Truth(
        _tick(doc, "tick"),
        _number(doc, "t"),
        tuple(ids),
        tuple(zip(columns["x"], columns["y"], columns["theta"], strict=True)),
        tuple(zip(columns["v"], columns["omega"], strict=True)),
        tuple(modes),
        tuple(live),
        tuple(saturated),
    )


_MODE_SET = frozenset(MODES)


def _all_names(values: list[Any]) -> bool:
    """Whether every item is a valid robot id (a non-empty string of at most MAX_TEXT), checked in C loops;
    on False the caller's per-item check names the bad one."""
    return set(map(type, values)) == {str} and min(map(len, values)) > 0 and max(map(len, values)) <= MAX_TEXT


def _all_modes(values: list[Any]) -> bool:
    try:
        return _MODE_SET.issuperset(values)
    except TypeError:  # an unhashable item (an array or a map) is not a mode
        return False


def _column(doc: dict[str, Any], key: str, n: int) -> list[float]:
    values = doc.get(key)
    if not isinstance(values, list) or len(values) != n:
        raise DecodeError(f"{key}: must be an array of {n} numbers")
    # All floats, within bounds, and no NaN (a NaN makes the sum NaN; min and max may skip it).
    if (
        set(map(type, values)) == {float}
        and min(values) >= -MAX_COORD
        and max(values) <= MAX_COORD
        and math.isfinite(sum(values, 0.0))
    ):
        return values
    return [_number({key: v}, key, f"{key}[{i}].") for i, v in enumerate(values)]


def _envelope(data: bytes, kind: str) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_PAYLOAD:
        raise DecodeError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}")
    try:
        # msgpack bounds every container by the payload's length, and the payload is bounded above.
        doc = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types on hostile input; all mean "not a message"
        raise DecodeError(f"not msgpack: {type(exc).__name__}") from None
    doc = _as_map(doc, "payload")
    version = VERSIONS.get(kind, VERSION)
    if doc.get("version") != version or isinstance(doc.get("version"), bool):
        raise DecodeError(f"version: expected {version}, got {doc.get('version')!r:.40}")
    if doc.get("type") != kind:
        raise DecodeError(f"type: expected {kind!r}, got {doc.get('type')!r:.40}")
    return doc


def _array(doc: dict[str, Any], key: str) -> list[Any]:
    value = doc.get(key)
    if not isinstance(value, list) or len(value) > MAX_NEIGHBOURS:
        raise DecodeError(f"{key}: must be an array of at most {MAX_NEIGHBOURS}")
    return value


def _as_map(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DecodeError(f"{where}: must be a map")
    return value


_POSE_NUMBERS = ("t", "x", "y", "theta", "v", "omega")


def _plain_state(row: Any, refs: tuple[Broadcast, ...] | None, relayed: bool) -> Broadcast | None:
    """The state, when every field has exactly the type and range `_checked_state` accepts without conversion
    (what the encoder writes); None otherwise, and `_checked_state` then checks field by field and names the fault."""
    if type(row) is not list or len(row) != _STATE_LEN:
        return None
    rid, tick, t, x, y, theta, v, omega, priority, mode, leaders, ref, lead, stuck = row
    top = MAX_COORD
    if not (
        type(rid) is str and 0 < len(rid) <= MAX_TEXT and type(tick) is int and 0 <= tick < MAX_TICK
        and type(t) is float and -top <= t <= top and type(x) is float and -top <= x <= top
        and type(y) is float and -top <= y <= top and type(theta) is float and -top <= theta <= top
        and type(v) is float and -top <= v <= top and type(omega) is float and -top <= omega <= top
        and type(priority) is int and 0 <= priority < MAX_TICK and type(mode) is str and mode in _MODE_SET
        and type(leaders) is list and len(leaders) <= MAX_LEADERS and type(lead) is bool and type(stuck) is bool
    ):  # fmt: skip
        return None
    for leader in leaders:
        if type(leader) is not str or len(leader) > MAX_TEXT:
            return None
    if ref is not None:
        if relayed:
            return None  # a relayed state relaying another
        if refs is None:
            if (ref := _plain_state(ref, None, True)) is None:
                return None
        elif type(ref) is int and 0 <= ref < len(refs):
            ref = refs[ref]
        else:
            return None
    return Broadcast(rid, tick, t, x, y, theta, v, omega, priority, mode, tuple(leaders), ref, lead, stuck)


def _checked_state(row: Any, where: str, refs: tuple[Broadcast, ...] | None, relayed: bool) -> Broadcast:
    """A state array checked field by field, naming the first at fault: its `ref` slot holds a nested state when
    `refs` is None (a pose message), else an index into `refs` (an observation); a `relayed` state has none."""
    if not isinstance(row, list) or len(row) != _STATE_LEN:
        raise DecodeError(f"{where[:-1]}: must be an array of the {_STATE_LEN} fields {', '.join(STATE_FIELDS)}")
    doc = dict(zip(STATE_FIELDS, row, strict=True))
    leaders = doc["leaders"]
    if not isinstance(leaders, list) or len(leaders) > MAX_LEADERS or not all(isinstance(s, str) for s in leaders):
        raise DecodeError(f"{where}leaders: must be an array of at most {MAX_LEADERS} strings")
    t, x, y, theta, v, omega = _numbers(doc, _POSE_NUMBERS, where)
    ref = doc["ref"]
    if ref is not None:
        if relayed:  # a relayed state carries no relay of its own: one level, bounded size
            raise DecodeError(f"{where}ref: a relayed reference state cannot relay another")
        if refs is None:
            ref = _checked_state(ref, f"{where}ref.", None, relayed=True)
        elif isinstance(ref, bool) or not isinstance(ref, int) or not 0 <= ref < len(refs):
            raise DecodeError(f"{where}ref: must be nil or an index into the {len(refs)} refs")
        else:
            ref = refs[ref]
    lead, stuck = doc["lead"], doc["stuck"]
    if not isinstance(lead, bool) or not isinstance(stuck, bool):
        raise DecodeError(f"{where}lead, stuck: must be booleans")
    return Broadcast(
        _text(doc, "id", where=where),
        _tick(doc, "tick", where),
        t,
        x,
        y,
        theta,
        v,
        omega,
        _tick(doc, "priority", where),
        _mode(doc, where),
        tuple(s[:MAX_TEXT] for s in leaders),
        ref,
        lead,
        stuck,
    )


def _numbers(doc: dict[str, Any], keys: tuple[str, ...], where: str = "") -> list[float]:
    """Several numeric fields at once; the common case (all finite floats in range) takes one pass."""
    values = [doc.get(key) for key in keys]
    for value in values:
        if type(value) is not float or not -MAX_COORD <= value <= MAX_COORD:  # NaN fails the comparison too
            return [_number(doc, key, where) for key in keys]
    return values  # type: ignore[return-value]


def _number(doc: dict[str, Any], key: str, where: str = "") -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DecodeError(f"{where}{key}: must be a number")
    value = float(value)
    if not math.isfinite(value) or abs(value) > MAX_COORD:
        raise DecodeError(f"{where}{key}: must be finite and within {MAX_COORD:g}")
    return value


def _tick(doc: dict[str, Any], key: str, where: str = "") -> int:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < MAX_TICK:
        raise DecodeError(f"{where}{key}: must be an integer in [0, 2^53)")
    return value


def _text(doc: dict[str, Any], key: str, allow_empty: bool = False, where: str = "") -> str:
    value = doc.get(key)
    if not isinstance(value, str) or len(value) > MAX_TEXT or (not value and not allow_empty):
        raise DecodeError(f"{where}{key}: must be a {'' if allow_empty else 'non-empty '}string of at most {MAX_TEXT}")
    return value


def _mode(doc: dict[str, Any], where: str = "") -> str:
    value = doc.get("mode")
    if value not in MODES:
        raise DecodeError(f"{where}mode: must be one of {', '.join(MODES)}")
    return str(value)
