"""One exception root for the whole project; each subclass also derives from the matching builtin."""

from __future__ import annotations


class FormationError(Exception):
    """Root of every error raised on purpose by this project."""


class ScenarioError(FormationError, ValueError):
    """A scenario file or override is invalid; the message names the file, the key and the problem."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f"{source}: {key}: {problem}")


class ControlError(FormationError, ValueError):
    """A control law was asked for something it cannot do (for example FL VR tracking with l = 0)."""


class DecodeError(FormationError, ValueError):
    """Bytes off the wire do not form a valid message."""
