"""One exception root for the whole project; each subclass also derives from the matching builtin.

`exit_code` is what the command line returns for an error of that class: 2 only for bad input (a
scenario, a flag, a file that is not a log), 1 for a failure of the system (transport, log I/O).
"""

from __future__ import annotations


class FormationError(Exception):
    """Root of every error raised on purpose by this project."""

    exit_code = 1


class InputError(FormationError, ValueError):
    """Bad input from the user: a scenario, an option or a file that is not what it should be."""

    exit_code = 2


class ScenarioError(InputError):
    """A scenario file or override is invalid; the message names the file, the key and the problem."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f"{source}: {key}: {problem}")

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[str, str, str]]:
        # Pickled by its three parts (not its one message): a sweep worker's error then reaches the sweep intact.
        return type(self), (self.source, self.key, self.problem)


class ControlError(FormationError, ValueError):
    """A control law was asked for something it cannot do (for example FL VR tracking with l = 0)."""


class DecodeError(FormationError, ValueError):
    """Bytes off the wire do not form a valid message."""


class TransportError(FormationError, ConnectionError):
    """Zenoh could not be configured or the peers never showed up."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived while the process was waiting: it shuts down cleanly (exit 130).

    Not an error, and on purpose not an `Exception`: no `except Exception` around a decoder may swallow it.
    """

    exit_code = 130
