from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import Scenario, bundled, load_scenario


def scenario(name: str, *overrides: str, controller: str | None = None) -> Scenario:
    return load_scenario(bundled(name), overrides, controller)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)
