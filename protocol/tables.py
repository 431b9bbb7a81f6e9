"""Typed, validating access to TOML tables, for the scenario model and the fault plans.

Every problem becomes one `ScenarioError` naming the file, the dotted key and what is wrong. Keys
that were never read are reported as unknown, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Sequence
from typing import Any

from formation.protocol.errors import ScenarioError


def parse_value(text: str) -> Any:
    """A --set or --fault value: any TOML value (number, bool, array, quoted string), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def describe_value(value: Any) -> str:
    """How a value reads in an error message: its kind and, for scalars, the value."""
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, list):
        return f"array of {len(value)}"
    if isinstance(value, dict):
        return "table"
    return f"{type(value).__name__} {value!r}"


class Table:
    """Typed access to one TOML table that remembers which keys were read, to reject unknown ones."""

    def __init__(self, source: str, prefix: str, data: Any) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(source, prefix, f"must be a table, got {describe_value(data)}")
        self.source, self.prefix, self.data = source, prefix, data
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, problem: str) -> ScenarioError:
        return ScenarioError(self.source, self.key(name), problem)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = None, required: bool = False) -> Any:
        self.used.add(name)
        if name not in self.data:
            if required:
                raise self.fail(name, "is required")
            return default
        return self.data[name]

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        low: float | None = None,
        high: float | None = None,
        strict_low: bool = False,
        finite: bool = True,
    ) -> float:
        value = self.raw(name, default, required=default is None)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"must be a number, got {describe_value(value)}")
        return self._check(name, float(value), low, high, strict_low, finite)

    def integer(self, name: str, default: int | None = None, *, low: int | None = None) -> int:
        value = self.raw(name, default, required=default is None)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"must be an integer, got {describe_value(value)}")
        if low is not None and value < low:
            raise self.fail(name, f"must be >= {low}, got {value}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.fail(name, f"must be true or false, got {describe_value(value)}")
        return value

    def string(self, name: str, default: str | None = None, choices: Iterable[str] | None = None) -> str:
        value = self.raw(name, default, required=default is None)
        if not isinstance(value, str):
            raise self.fail(name, f"must be a string, got {describe_value(value)}")
        if choices is not None and value not in tuple(choices):
            raise self.fail(name, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
        return value

    def vector(
        self,
        name: str,
        size: int,
        default: Sequence[float] | None = None,
        *,
        low: float | None = None,
        finite: bool = True,
    ) -> tuple[float, ...]:
        value = self.raw(name, None if default is None else list(default), required=default is None)
        if not isinstance(value, list) or len(value) != size:
            raise self.fail(name, f"must be an array of {size} numbers, got {describe_value(value)}")
        out = []
        for index, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise self.fail(name, f"element {index} must be a number, got {describe_value(item)}")
            out.append(self._check(name, float(item), low, None, False, finite))
        return tuple(out)

    def table(self, name: str) -> Table:
        return Table(self.source, self.key(name), self.raw(name, {}))

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")

    def _check(
        self, name: str, value: float, low: float | None, high: float | None, strict_low: bool, finite: bool
    ) -> float:
        if math.isnan(value) or (finite and math.isinf(value)):
            raise self.fail(name, f"must be finite, got {value}")
        if low is not None and (value <= low if strict_low else value < low):
            raise self.fail(name, f"must be {'>' if strict_low else '>='} {low:g}, got {value:g}")
        if high is not None and value > high:
            raise self.fail(name, f"must be <= {high:g}, got {value:g}")
        return value
