"""Zenoh key expressions of a fleet: the public interface for other tools (see README)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from formation.protocol.errors import ScenarioError

ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,32}")
"""Use with fullmatch (a `$` would let a trailing newline through)."""
"""Robot ids and fleet names: one chunk of a key expression, safe in file names and on a command line."""
ID_RULE = "1-32 characters of A-Z, a-z, 0-9, _ or -"


@dataclass(frozen=True, slots=True)
class FleetKeys:
    """All keys live under formation/<fleet>."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        if not ID_PATTERN.fullmatch(self.fleet):
            raise ScenarioError("--fleet", "fleet", f"must be {ID_RULE}, got {self.fleet!r}")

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

    def event(self, kind: str, robot: str = "") -> str:
        """Events: mode switches, unsafe and contact events, faults; per robot when there is one."""
        return f"{self.prefix}/event/{kind}/{robot}" if robot else f"{self.prefix}/event/{kind}"

    @property
    def events(self) -> str:
        return f"{self.prefix}/event/**"

    @property
    def roster(self) -> str:
        """The processes taking part (pid, host, role), published by the world when the run starts."""
        return f"{self.prefix}/world/roster"

    @property
    def stats(self) -> str:
        """The world's account of the link at the end of a run: latency, missed ticks, invalid samples."""
        return f"{self.prefix}/world/stats"

    @property
    def timing(self) -> str:
        """The world's own measure of each robot's latency: observation published -> command received."""
        return f"{self.prefix}/world/timing"

    def end(self, rid: str) -> str:
        """World -> robot: the run is over."""
        return f"{self.prefix}/world/{rid}/end"

    def left(self, rid: str) -> str:
        """Robot -> recorder: the robot's last sample, put after every other one it sent, once it has its end."""
        return f"{self.prefix}/left/{rid}"

    @property
    def recorded(self) -> str:
        """Recorder -> world: how far the log has got (the stamp of the newest ground truth written)."""
        return f"{self.prefix}/record/progress"

    def service(self, name: str) -> str:
        """Liveliness of a non-robot process (world, recorder)."""
        return f"{self.prefix}/service/{name}"

    def info(self, name: str) -> str:
        """Queryable answering with a process's pid, host and role."""
        return f"{self.prefix}/info/{name}"

    def alive(self, rid: str) -> str:
        return f"{self.prefix}/alive/{rid}"
