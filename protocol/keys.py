"""Zenoh key expressions of a fleet: the public interface for other tools (see README)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import ScenarioError

NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True, slots=True)
class FleetKeys:
    """All keys live under formation/<fleet>."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        if not NAME.match(self.fleet):
            raise ScenarioError(
                "--fleet", "fleet", f"must be 1-32 characters of A-Z, a-z, 0-9, _ or -, got {self.fleet!r}"
            )

    @property
    def prefix(self) -> str:
        return f"formation/{self.fleet}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def pose(self, rid: str) -> str:
        """A robot's broadcast: what other robots may hear."""
        return f"{self.prefix}/robot/{rid}/pose"

    def cmd(self, rid: str) -> str:
        """Robot -> world: the velocity command for one tick."""
        return f"{self.prefix}/robot/{rid}/cmd"

    def obs(self, rid: str) -> str:
        """World -> robot: its observation for one tick."""
        return f"{self.prefix}/world/{rid}/obs"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/world/truth"

    def event(self, kind: str) -> str:
        return f"{self.prefix}/event/{kind}"

    def alive(self, rid: str) -> str:
        return f"{self.prefix}/alive/{rid}"
