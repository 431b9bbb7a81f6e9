"""Viewer-ready channels: ground truth as `foxglove.SceneUpdate` and events as `foxglove.Log`, in JSON.

Foxglove and Lichtblick cannot decode msgpack, so these json channels (with jsonschema, under Foxglove's
well-known schema names) sit beside the canonical msgpack record. They are derived from it by pure
functions: the recorder writes them live, `formation export --foxglove` adds them to an older log.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from formation.protocol.body import Body
from formation.protocol.errors import DecodeError
from formation.protocol.messages import MODES, Event, Truth
from formation.protocol.wire import decode_event, decode_truth

SCENE_TOPIC = "/formation/scene"
LOG_TOPIC = "/formation/events"
SCENE_PERIOD = 0.1
"""Seconds of simulated time between scene updates (10 Hz is plenty for a viewer), for up to SCENE_ROBOTS
robots; a larger fleet updates proportionally less often (1 Hz at 100 robots), to keep the JSON affordable."""
SCENE_ROBOTS = 10
TRAIL_POINTS = 100
"""Segments of each robot's trail, one per scene update: the last TRAIL_POINTS * SCENE_PERIOD seconds (10 s).
Each update sends only its new segment, an entity the viewer drops when its lifetime is over: sending the
whole trail every time made the recorder spend a fifth of its time encoding JSON."""

MODE_COLOURS: dict[str, tuple[float, float, float]] = {
    "vr": (0.20, 0.45, 0.85),
    "orientation": (0.60, 0.30, 0.80),
    "ll_reference": (0.90, 0.35, 0.10),
    "ll_follower": (0.95, 0.60, 0.10),
    "ll_rear": (0.85, 0.15, 0.45),
    "ll_safe": (0.80, 0.10, 0.10),
    "lead": (0.15, 0.60, 0.25),
    "hold": (0.50, 0.50, 0.50),
    "failed": (0.15, 0.15, 0.15),
    "approach": (0.10, 0.65, 0.75),
    "park": (0.55, 0.40, 0.15),
}
assert set(MODE_COLOURS) == set(MODES)
LOG_LEVELS = {"contact": 4, "unsafe": 3, "nonfinite_command": 4}
"""foxglove.Log levels by event kind (2 = INFO for the rest)."""


def _object(properties: dict[str, Any], title: str | None = None) -> dict[str, Any]:
    doc: dict[str, Any] = {"type": "object", "properties": properties, "required": list(properties)}
    if title:
        doc["title"] = title
    return doc


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_NUMBER, _STRING, _BOOL, _INT = {"type": "number"}, {"type": "string"}, {"type": "boolean"}, {"type": "integer"}
_TIME = _object({"sec": _INT, "nsec": _INT}, "time")
_VECTOR3 = _object({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER}, "foxglove.Vector3")
_QUATERNION = _object({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER}, "foxglove.Quaternion")
_POSE = _object({"position": _VECTOR3, "orientation": _QUATERNION}, "foxglove.Pose")
_COLOR = _object({"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER}, "foxglove.Color")
_PRIMITIVES = {
    "arrows": {
        "pose": _POSE,
        "shaft_length": _NUMBER,
        "shaft_diameter": _NUMBER,
        "head_length": _NUMBER,
        "head_diameter": _NUMBER,
        "color": _COLOR,
    },
    "cubes": {"pose": _POSE, "size": _VECTOR3, "color": _COLOR},
    "spheres": {"pose": _POSE, "size": _VECTOR3, "color": _COLOR},
    "cylinders": {"pose": _POSE, "size": _VECTOR3, "bottom_scale": _NUMBER, "top_scale": _NUMBER, "color": _COLOR},
    "lines": {
        "type": _INT,
        "pose": _POSE,
        "thickness": _NUMBER,
        "scale_invariant": _BOOL,
        "points": _array(_VECTOR3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _array(_INT),
    },
    "triangles": {
        "pose": _POSE,
        "points": _array(_VECTOR3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _array(_INT),
    },
    "texts": {
        "pose": _POSE,
        "billboard": _BOOL,
        "font_size": _NUMBER,
        "scale_invariant": _BOOL,
        "color": _COLOR,
        "text": _STRING,
    },
    "models": {
        "pose": _POSE,
        "scale": _VECTOR3,
        "color": _COLOR,
        "override_color": _BOOL,
        "url": _STRING,
        "media_type": _STRING,
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
_ENTITY = _object(
    {
        "timestamp": _TIME,
        "frame_id": _STRING,
        "id": _STRING,
        "lifetime": _object({"sec": _INT, "nsec": _INT}, "duration"),
        "frame_locked": _BOOL,
        "metadata": _array(_object({"key": _STRING, "value": _STRING}, "foxglove.KeyValuePair")),
        **{name: _array(_object(props)) for name, props in _PRIMITIVES.items()},
    },
    "foxglove.SceneEntity",
)
SCENE_SCHEMA = _object(
    {
        "deletions": _array(_object({"timestamp": _TIME, "type": _INT, "id": _STRING}, "foxglove.SceneEntityDeletion")),
        "entities": _array(_ENTITY),
    },
    "foxglove.SceneUpdate",
)
LOG_SCHEMA = _object(
    {"timestamp": _TIME, "level": _INT, "message": _STRING, "name": _STRING, "file": _STRING, "line": _INT},
    "foxglove.Log",
)
SCHEMAS = {"foxglove.SceneUpdate": SCENE_SCHEMA, "foxglove.Log": LOG_SCHEMA}


def _time(t: float) -> dict[str, int]:
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, theta: float, z: float = 0.0) -> dict[str, Any]:
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)},
    }


def _colour(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _entity(t: float, eid: str, lifetime: float = 0.0, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    """An entity; a lifetime of 0 keeps it until an entity of the same id replaces it."""
    doc: dict[str, Any] = {
        "timestamp": _time(t),
        "frame_id": "world",
        "id": eid,
        "lifetime": _time(lifetime),
        "frame_locked": False,
        "metadata": [],
    }
    for name in _PRIMITIVES:
        doc[name] = primitives.get(name, [])
    return doc


@dataclass
class SceneBuilder:
    """Turns ground truth into scene updates: bodies (radius D), safety circles (D + d), heading arrows,
    trails and labels with id and mode. Keeps each robot's last trail point between updates."""

    body: Body
    period: float = SCENE_PERIOD
    last: dict[str, tuple[float, float]] = field(default_factory=dict)
    next_time: float = 0.0

    def update(self, truth: Truth) -> bytes | None:
        """The JSON scene update for this tick, or None between updates."""
        if truth.t + 1e-9 < self.next_time:
            return None
        period = self.period * max(1.0, len(truth.ids) / SCENE_ROBOTS)
        self.next_time = truth.t + period
        t = truth.t
        entities = []
        for rid, (x, y, th), mode, live in zip(truth.ids, truth.poses, truth.modes, truth.live, strict=True):
            rgb = MODE_COLOURS[mode] if live else (0.2, 0.2, 0.2)
            body = {
                "pose": _pose(x, y, th),
                "size": {"x": 2 * self.body.D, "y": 2 * self.body.D, "z": 0.5},
                "bottom_scale": 1.0,
                "top_scale": 1.0,
                "color": _colour(rgb),
            }
            r = self.body.safety_radius
            ring = {
                "pose": _pose(x, y, 0.0),
                "size": {"x": 2 * r, "y": 2 * r, "z": 0.05},
                "bottom_scale": 1.0,
                "top_scale": 1.0,
                "color": _colour(rgb, 0.15),
            }
            arrow = {
                "pose": _pose(x, y, th, 0.6),
                "shaft_length": 1.5 * self.body.D,
                "shaft_diameter": 0.3,
                "head_length": 0.8,
                "head_diameter": 0.8,
                "color": _colour((0.1, 0.1, 0.1)),
            }
            label = {
                "pose": _pose(x, y + self.body.D + 1.5, 0.0, 1.0),
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _colour((0.0, 0.0, 0.0)),
                "text": f"{rid} {mode}" if live else f"{rid} failed",
            }
            entities.append(_entity(t, rid, cylinders=[body, ring], arrows=[arrow], texts=[label]))
            start = self.last.get(rid)
            self.last[rid] = (x, y)
            if start is not None:
                trail = {
                    "type": 0,
                    "pose": _pose(0.0, 0.0, 0.0),
                    "thickness": 2.0,
                    "scale_invariant": True,
                    "points": [{"x": start[0], "y": start[1], "z": 0.0}, {"x": x, "y": y, "z": 0.0}],
                    "color": _colour(rgb, 0.8),
                    "colors": [],
                    "indices": [],
                }
                segment = f"{rid}/trail/{truth.tick}"  # unique across a run's log segments too
                entities.append(_entity(t, segment, TRAIL_POINTS * period, lines=[trail]))
        return json.dumps({"deletions": [], "entities": entities}).encode()


def log_entry(event: Event) -> bytes:
    """A foxglove.Log line for an event."""
    message = f"{event.kind}: {event.detail}" if event.detail else event.kind
    return json.dumps(
        {
            "timestamp": _time(event.t),
            "level": LOG_LEVELS.get(event.kind, 2),
            "message": message,
            "name": event.robot or "world",
            "file": "",
            "line": 0,
        }
    ).encode()


class ViewerTap:
    """Feeds the viewer channels of a log from the msgpack samples being written to it."""

    def __init__(self, writer: Any, body: Body) -> None:
        self.writer = writer
        self.scene = SceneBuilder(body)
        writer.json_channel(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_SCHEMA)
        writer.json_channel(LOG_TOPIC, "foxglove.Log", LOG_SCHEMA)

    def feed(self, topic: str, data: bytes, log_time: int) -> None:
        try:
            if topic.endswith("/world/truth"):
                truth = decode_truth(data)
                scene = self.scene.update(truth)
                if scene is not None:
                    self.writer.write(SCENE_TOPIC, scene, log_time, round(truth.t * 1e9))
            elif "/event/" in topic:
                event = decode_event(data)
                self.writer.write(LOG_TOPIC, log_entry(event), log_time, round(event.t * 1e9))
        except DecodeError:
            return  # not ours: the msgpack record keeps it, the viewer does not need it
