"""Fault plans: what goes wrong, when, and where.

Channel faults act inside the world's channel model (`world/model.py`); process faults are carried out
on the real processes by the launcher (`deploy/launch.py`). A fault is active for at <= t < until
(simulated seconds). `robot` limits a channel fault to the links to and from that robot, `link`
("A-B") to that pair, in both directions; neither means every link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CHANNEL_KINDS = ("loss", "latency", "duplicate", "reorder", "range", "partition", "noise")
PROCESS_KINDS = ("crash", "freeze", "restart", "leader-loss", "world-loss", "recorder-loss")
KINDS = CHANNEL_KINDS + PROCESS_KINDS
KIND_KEYS: dict[str, tuple[str, ...]] = {
    "loss": ("p",),
    "latency": ("delay", "jitter"),
    "duplicate": ("p",),
    "reorder": ("p",),
    "range": ("range",),
    "partition": ("groups",),
    "noise": ("sigma",),
    "crash": (),
    "freeze": ("for",),
    "restart": (),
    "leader-loss": (),
    "world-loss": ("for",),
    "recorder-loss": (),
}
"""The keys of each kind besides kind, at, until, robot and link."""
NEEDS_ROBOT = ("crash", "freeze", "restart")
REORDER_MAX_TICKS = 3
"""A reordered broadcast is held back 1 to this many extra ticks, so that later ones overtake it."""


@dataclass(frozen=True, slots=True)
class Fault:
    kind: str
    at: float = 0.0
    until: float = math.inf
    robot: str = ""
    link: tuple[str, str] | None = None
    p: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    range: float = math.inf
    groups: tuple[tuple[str, ...], ...] = ()
    sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hold: float = 0.0
    """`for` of a freeze (simulated seconds) or of a world-loss (wall seconds: the world's clock stops with
    it): how long before the process is continued. A world-loss without it kills the world for good."""

    @property
    def is_channel(self) -> bool:
        return self.kind in CHANNEL_KINDS

    def active(self, t: float) -> bool:
        return self.at <= t < self.until

    def on_link(self, sender: str, receiver: str) -> bool:
        """Whether this fault affects what `receiver` hears from `sender`."""
        if self.link is not None and {sender, receiver} != set(self.link):
            return False
        if self.kind == "partition":
            return self._group(sender) != self._group(receiver)
        return not self.robot or self.robot in (sender, receiver)

    def _group(self, rid: str) -> int:
        for i, group in enumerate(self.groups):
            if rid in group:
                return i
        return -1

    def describe(self) -> str:
        where = f" robot={self.robot}" if self.robot else ""
        where += f" link={self.link[0]}-{self.link[1]}" if self.link else ""
        values = {
            "loss": f"p={self.p:g}",
            "latency": f"delay={self.delay:g} jitter={self.jitter:g}",
            "duplicate": f"p={self.p:g}",
            "reorder": f"p={self.p:g}",
            "range": f"range={self.range:g}",
            "partition": "groups=" + "|".join(",".join(g) for g in self.groups),
            "noise": "sigma=" + ",".join(f"{s:g}" for s in self.sigma),
            "freeze": f"for={self.hold:g}",
            "world-loss": f"for={self.hold:g}" if self.hold else "",
        }.get(self.kind, "")
        until = "" if math.isinf(self.until) else f" until={self.until:g}"
        return f"{self.kind} at={self.at:g}{until}{where} {values}".strip()
