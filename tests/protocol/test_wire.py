"""Every message round-trips, and hostile bytes only ever raise DecodeError."""

from __future__ import annotations

import contextlib
import math
from dataclasses import fields, replace

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.protocol.errors import DecodeError
from formation.protocol.keys import FleetKeys
from formation.protocol.messages import Broadcast, Command, Event, Observation, Truth
from formation.protocol.wire import (
    STATE_FIELDS,
    STATE_VERSION,
    VERSION,
    VERSIONS,
    _checked_state,
    _exact_key,
    _plain_state,
    decode_broadcast,
    decode_command,
    decode_event,
    decode_observation,
    decode_truth,
    encode_broadcast,
    encode_command,
    encode_event,
    encode_observation,
    encode_truth,
)

TRUTH = Truth(
    5, 0.05, ("R", "F1"), ((1.0, 2.0, 0.1), (3.0, 4.0, -0.2)), ((2.5, 0.0), (1.0, -0.5)), ("lead", "vr"), (True, False)
)
B = Broadcast("F1", 12, 0.12, 70.5, -10.0, 0.25, 2.5, -0.1, 1, "ll_follower", ("F1", "VRR"))
REF = Broadcast("R", 11, 0.11, 10.0, 0.0, 0.0, 2.5, 0.0, 0, "lead", (), None, True)
CODECS = [
    (B, encode_broadcast, decode_broadcast),
    (replace(B, ref=REF, stuck=True), encode_broadcast, decode_broadcast),
    (Command("F2", 7, 1.5, -0.3, "vr"), encode_command, decode_command),
    (Observation("F2", 13, 0.13, 50.0, -15.0, 3.0, (B, replace(B, ref=REF))), encode_observation, decode_observation),
    (Event("mode", 1.5, "F2", "vr -> ll_follower: unsafe with follower F1"), encode_event, decode_event),
    (TRUTH, encode_truth, decode_truth),
]
DECODERS = [decode_broadcast, decode_command, decode_observation, decode_event, decode_truth]


@pytest.mark.parametrize(("message", "encode", "decode"), CODECS)
def test_round_trip(message, encode, decode) -> None:  # type: ignore[no-untyped-def]
    assert decode(encode(message)) == message


def test_payloads_are_plain_msgpack_maps_and_a_state_is_an_array_of_its_fields_in_order() -> None:
    doc = msgpack.unpackb(encode_broadcast(replace(B, ref=REF)))
    assert doc["version"] == STATE_VERSION == VERSIONS["pose"] and doc["type"] == "pose"
    ref = [getattr(REF, name) for name in STATE_FIELDS]
    assert doc["state"] == [
        *(getattr(B, name) for name in STATE_FIELDS[:10]),
        ["F1", "VRR"],
        [*ref[:10], [], *ref[11:]],
        False,
        False,
    ]
    assert msgpack.unpackb(encode_command(Command("F2", 7, 1.5, -0.3, "vr")))["version"] == VERSION


def test_the_state_layout_is_broadcasts_fields_and_the_dedup_key_tells_every_field_apart() -> None:
    assert tuple(f.name for f in fields(Broadcast)) == STATE_FIELDS
    changed = {"id": "F9", "tick": 99, "priority": 7, "mode": "vr", "leaders": ("F2",), "lead": False, "stuck": True}
    for name in STATE_FIELDS:
        if name != "ref":  # a relayed state has none
            other = replace(REF, **{name: changed.get(name, 123.0)})
            assert _exact_key(other) != _exact_key(REF), name


def test_an_observation_writes_each_relayed_state_once_and_tells_minus_zero_from_zero() -> None:
    other = replace(REF, theta=-0.0)  # equal to REF, but not to atan2
    neighbours = (
        replace(B, ref=REF),
        replace(B, id="F3", ref=REF),
        replace(B, id="F4", ref=other),
        replace(B, id="F5"),
    )
    obs = Observation("F2", 13, 0.13, 50.0, -15.0, 3.0, neighbours)
    doc = msgpack.unpackb(encode_observation(obs))
    assert [row[11] for row in doc["neighbours"]] == [0, 0, 1, None] and len(doc["refs"]) == 2
    back = decode_observation(encode_observation(obs))
    assert repr(back) == repr(obs) and back.neighbours[0].ref is back.neighbours[1].ref
    for index in (2, -1, True, 0.0, "0", [0]):
        doc["neighbours"][0][11] = index
        with pytest.raises(DecodeError, match=r"neighbours\[0\]\.ref"):
            decode_observation(msgpack.packb(doc))
    doc["neighbours"][0][11] = 0
    doc["refs"][0][11] = 1  # a relayed state relaying another
    with pytest.raises(DecodeError, match=r"refs\[0\]\.ref"):
        decode_observation(msgpack.packb(doc))


def tamper(**changes: object) -> bytes:
    doc = msgpack.unpackb(encode_command(Command("F2", 7, 1.5, -0.3, "vr")))
    doc.update(changes)
    return msgpack.packb(doc)


@pytest.mark.parametrize(
    "changes",
    [
        {"v": math.nan},
        {"v": math.inf},
        {"omega": "fast"},
        {"tick": -1},
        {"tick": True},
        {"mode": "dance"},
        {"version": 2},
        {"version": True},
        {"type": "pose"},
        {"id": ""},
        {"id": 5},
        {"v": 1e300},
    ],
)
def test_invalid_fields_are_rejected(changes: dict[str, object]) -> None:
    with pytest.raises(DecodeError):
        decode_command(tamper(**changes))


@pytest.mark.parametrize("key", ["neighbours", "refs"])
def test_huge_arrays_are_rejected(key: str) -> None:
    doc = msgpack.unpackb(encode_observation(Observation("F2", 1, 0.0, 0.0, 0.0, 0.0)))
    doc[key] = [0] * 100_000
    with pytest.raises(DecodeError, match=key):
        decode_observation(msgpack.packb(doc))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_never_escape_as_anything_but_decode_error(data: bytes) -> None:
    for decode in DECODERS:
        with contextlib.suppress(DecodeError):
            decode(data)


values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(
            [
                "version",
                "type",
                "id",
                "tick",
                "t",
                "x",
                "v",
                "mode",
                "neighbours",
                "refs",
                "state",
                "leaders",
                "priority",
                "omega",
                "theta",
                "y",
                "kind",
                "robot",
                "detail",
                "ids",
                "live",
            ]
        ),
        values,
        max_size=14,
    )
)
def test_wrong_types_never_escape(doc: dict[str, object]) -> None:
    kinds = {
        decode_broadcast: "pose",
        decode_command: "cmd",
        decode_observation: "obs",
        decode_event: "event",
        decode_truth: "truth",
    }
    for decode, kind in kinds.items():
        # With a valid envelope too, so that the field checks themselves are exercised.
        for candidate in (doc, {**doc, "version": VERSIONS.get(kind, VERSION), "type": kind}):
            try:
                message = decode(msgpack.packb(candidate, use_bin_type=True))
            except DecodeError:
                continue
            for field in ("v", "omega", "x", "y", "t"):
                assert math.isfinite(getattr(message, field, 0.0))


EDGE_VALUES = [
    0.0, -0.0, 2.5, 1e9, -1e9, 1e9 + 1e3, math.nan, math.inf, 0, 1, -1, 2**53 - 1, 2**53, 2**64 - 1, True, False,
    None, "", "vr", "lead", "F1", "x" * 256, "x" * 257, b"F1", [], ["F1"], ["x" * 257], [1], ["a"] * 9, {}, {"id": "R"},
]  # fmt: skip
REF_SLOT = STATE_FIELDS.index("ref")


def _both_checks(row: object, refs: tuple[Broadcast, ...] | None, relayed: bool) -> None:
    row = msgpack.unpackb(msgpack.packb(row, use_bin_type=True))  # what a decoder sees: msgpack's own types
    fast = _plain_state(row, refs, relayed)
    try:
        checked = _checked_state(row, "state.", refs, relayed)
    except DecodeError:
        assert fast is None, row  # whatever the field-by-field check refuses, the fast one never accepts
        return
    assert fast is None or repr(fast) == repr(checked), row  # repr: 1 is not 1.0, nor -0.0 0.0


def _forms(with_ref: bool) -> list[tuple[list[object], tuple[Broadcast, ...] | None]]:
    """A state array as a pose message holds it (its ref nested) and as an observation does (an index into refs)."""
    b = replace(B, ref=REF if with_ref else None)
    pose = msgpack.unpackb(encode_broadcast(b))["state"]
    seen = msgpack.unpackb(encode_observation(Observation("F2", 13, 0.13, 0.0, 0.0, 0.0, (b,))))["neighbours"][0]
    return [(pose, None), (seen, (REF,))]


@pytest.mark.parametrize("position", range(len(STATE_FIELDS)))
def test_the_fast_state_check_agrees_with_the_field_by_field_one_on_every_edge(position: int) -> None:
    for value in EDGE_VALUES:
        for relayed, with_ref in ((False, False), (False, True), (True, False), (True, True)):
            for row, refs in _forms(with_ref):
                _both_checks([*row[:position], value, *row[position + 1 :]], refs, relayed)
                nested = row[REF_SLOT]
                if isinstance(nested, list):
                    inner = [*nested[:position], value, *nested[position + 1 :]]
                    _both_checks([*row[:REF_SLOT], inner, *row[REF_SLOT + 1 :]], refs, relayed)
                _both_checks([*row[:position], *row[position + 1 :]], refs, relayed)  # one field short
                _both_checks([*row[: position + 1], value, *row[position + 1 :]], refs, relayed)  # one too many


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(st.integers(0, len(STATE_FIELDS) - 1), st.sampled_from(EDGE_VALUES) | values, max_size=4),
    st.booleans(),
    st.booleans(),
)
def test_the_fast_state_check_agrees_with_the_field_by_field_one_on_anything(
    changes: dict[int, object], relayed: bool, observed: bool
) -> None:
    row, refs = _forms(True)[observed]
    _both_checks([changes.get(i, value) for i, value in enumerate(row)], refs, relayed)


def test_what_the_encoder_writes_takes_the_fast_check() -> None:
    for b in (B, replace(B, ref=REF, stuck=True), REF):
        assert _plain_state(msgpack.unpackb(encode_broadcast(b))["state"], None, False) == b
        obs = msgpack.unpackb(encode_observation(Observation("F2", 13, 0.13, 0.0, 0.0, 0.0, (b,))))
        refs = tuple(_plain_state(row, (), True) for row in obs["refs"])
        assert None not in refs and _plain_state(obs["neighbours"][0], refs, False) == b  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "changes",
    [
        {"x": [1.0]},
        {"v": [1.0, math.nan]},
        {"y": [math.nan, 1.0]},
        {"theta": [0.0, -math.inf]},
        {"omega": [2e9, 0.0]},
        {"x": [1.0, True]},
        {"mode": ["lead", "flying"]},
        {"mode": ["lead", ["vr"]]},
        {"mode": ["lead", b"vr"]},
        {"live": [1, 0]},
        {"live": [True, None]},
        {"saturated": [True, 0]},
        {"ids": []},
        {"ids": ["R", ""]},
        {"ids": ["R", 7]},
        {"ids": ["R", "F" * 300]},
    ],
)
def test_invalid_truth_is_rejected(changes: dict[str, object]) -> None:
    doc = msgpack.unpackb(encode_truth(TRUTH))
    doc.update(changes)
    with pytest.raises(DecodeError):
        decode_truth(msgpack.packb(doc))


def test_truth_accepts_integers_as_numbers() -> None:
    """The fast all-floats check falls back to the per-item one, which takes an integer coordinate."""
    doc = msgpack.unpackb(encode_truth(TRUTH))
    doc["x"] = [1, 3]
    assert decode_truth(msgpack.packb(doc)).poses == ((1.0, 2.0, 0.1), (3.0, 4.0, -0.2))


def test_keys() -> None:
    keys = FleetKeys()
    assert keys.pose("F1") == "formation/default/robot/F1/pose"
    assert keys.cmd("F1") == "formation/default/robot/F1/cmd"
    assert keys.obs("F1") == "formation/default/world/F1/obs"
    assert keys.truth == "formation/default/world/truth"
    assert keys.event("mode") == "formation/default/event/mode"
    assert keys.alive("F1") == "formation/default/alive/F1"
    assert FleetKeys("lab2").everything == "formation/lab2/**"
    with pytest.raises(ValueError):
        FleetKeys("bad/fleet")
