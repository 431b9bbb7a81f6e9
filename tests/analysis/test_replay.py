"""Replay's fleet option moves every sample under formation/<fleet>/ and leaves other keys alone."""

from __future__ import annotations

from formation.analysis.replay import retarget


def test_a_fleet_name_retargets_every_formation_key() -> None:
    assert retarget("formation/default/world/F1/obs", "blue") == "formation/blue/world/F1/obs"
    assert retarget("formation/red/event/mode/F2", "blue") == "formation/blue/event/mode/F2"
    assert retarget("formation/default/world/truth", None) == "formation/default/world/truth"
    assert retarget("other/default/x", "blue") == "other/default/x"
