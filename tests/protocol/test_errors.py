"""Every error of the project keeps its class, message and exit code across pickling: a sweep worker's error
reaches the sweep (a process pool or a Dask cluster pickles it) as it was raised."""

from __future__ import annotations

import inspect
import pickle

import formation.analysis.log
import formation.analysis.report
import formation.deploy.compiled  # noqa: F401  (each defines an error class)
from formation.protocol.errors import FormationError, ScenarioError


def _subclasses(root: type) -> list[type]:
    found = []
    for cls in root.__subclasses__():
        found += [cls, *_subclasses(cls)]
    return found


def test_every_error_class_survives_pickling_with_its_parts() -> None:
    classes = [FormationError, *_subclasses(FormationError)]
    assert ScenarioError in classes and len(classes) >= 8
    for cls in classes:
        required = [
            p.name
            for p in inspect.signature(cls.__init__).parameters.values()
            if p.name != "self" and p.default is p.empty and p.kind is p.POSITIONAL_OR_KEYWORD
        ]
        error = cls(*(f"{name} of {cls.__name__}" for name in required)) if required else cls("what went wrong")
        back = pickle.loads(pickle.dumps(error))
        assert type(back) is cls and str(back) == str(error) and back.exit_code == error.exit_code, cls
    scenario = pickle.loads(pickle.dumps(ScenarioError("column.toml", "faults[0].p", "must be <= 1, got 2")))
    assert (scenario.source, scenario.key, scenario.problem) == ("column.toml", "faults[0].p", "must be <= 1, got 2")
