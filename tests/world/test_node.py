"""The world process's account of the robots' timing, on a real zenoh session in this process."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from formation.analysis.log import LogWriter, read_run
from formation.protocol.errors import TransportError
from formation.protocol.keys import FleetKeys
from formation.protocol.messages import Command
from formation.protocol.transport import ZenohOptions
from formation.world.node import LATE_WINDOW, RECORDER_LAG, World, _Watcher
from tests.conftest import scenario


def test_a_command_after_its_tick_is_late_and_timed_from_its_own_observations(tmp_path: Path) -> None:
    sc = scenario("column")
    keys = FleetKeys("worldnodetest")
    with zenoh.open(ZenohOptions(fleet=keys.fleet).config()) as session:
        timing = session.declare_subscriber(keys.timing, zenoh.handlers.FifoChannel(16))
        world = World(sc.world_config(), session, keys, "realtime", 2.0)
        deadline = time.perf_counter() - 1.0  # both ticks' deadlines have passed: both start late
        world.begin_tick(deadline)
        first_out = world.published_at
        world.accept(keys.cmd("R"), _command("R", 0))
        world.end_tick()
        world.begin_tick(deadline + sc.run.dt)
        # Tick 0 has ended: late, not applied to tick 1, and not a missed robot-tick (F1 had no command yet).
        world.accept(keys.cmd("F1"), _command("F1", 0))
        world.accept(keys.cmd("F2"), _command("F2", 1))
        answered = time.perf_counter()
        world.end_tick()  # F1 and R are integrated under their commands of tick 0: two missed robot-ticks
        world.begin_tick(deadline + 2 * sc.run.dt)
        world.accept(keys.cmd("F1"), _command("F1", 1))  # ... answered late after all
        world.publish_timing()
        sample = timing.recv()
        timing.undeclare()

    stats = world.stats
    assert stats.missed_ticks == 2 and stats.missed_answered_late == 1  # R never answered tick 1
    assert stats.late_commands == 2 and len(stats.late_latencies) == 2
    assert 0.0 < stats.late_latencies[0] <= answered - first_out
    assert len(stats.publish_lateness) == 3 and all(0.9 < lag < 60.0 for lag in stats.publish_lateness)
    spread = stats.as_map()["late_latency"]
    assert spread["n"] == 2 and spread["max"] == max(stats.late_latencies)
    with LogWriter(tmp_path / "timing.mcap") as writer:
        writer.write(keys.timing, sample.payload.to_bytes(), 1, 0)
    log = read_run(tmp_path / "timing.mcap")
    assert log.answered == [(0, "R"), (1, "F2")] and log.late_latencies == {"F1": stats.late_latencies}


def test_a_late_command_past_the_window_is_counted_but_not_timed() -> None:
    with _column_world("worldnodetest2", "realtime") as world:
        world.begin_tick()
        for _ in range(LATE_WINDOW + 1):
            world.end_tick()
            world.begin_tick()
        world.accept(world.keys.cmd("R"), _command("R", 0))
    assert world.stats.late_commands == 1 and world.stats.late_latencies == []


def _command(rid: str, tick: int, v: float = 1.0, mode: str = "vr") -> bytes:
    from formation.protocol.wire import encode_command

    return encode_command(Command(rid, tick, v, 0.0, mode))


@contextmanager
def _column_world(fleet: str, clock: str) -> Iterator[World]:
    """The column's world process state on a real zenoh session of its own (closed on the way out)."""
    keys = FleetKeys(fleet)
    with zenoh.open(ZenohOptions(fleet=keys.fleet).config()) as session:
        yield World(scenario("column").world_config(), session, keys, clock, 2.0)


def test_a_repeated_command_for_an_answered_tick_is_timed_once_and_not_kept() -> None:
    """A robot's watchdog repeats its tick as a hold (v = 0) when the world is quiet: not a second answer."""
    with _column_world("worldnodetest3", "lockstep") as world:
        world.begin_tick()
        world.accept(world.keys.cmd("F1"), _command("F1", 0))
        world.accept(world.keys.cmd("F1"), _command("F1", 0, v=0.0, mode="hold"))
    assert len(world.stats.latencies) == 1 and world.commands["F1"].v == 1.0


def test_the_lockstep_world_stays_within_the_recorder_lag_and_gives_a_new_recorder_its_start() -> None:
    from formation.deploy.record import PROGRESS
    from formation.protocol.wire import encode_stamp

    dt = scenario("column").run.dt
    keys = FleetKeys("worldnodetest4")

    def until(condition: Callable[[], bool]) -> None:
        deadline = time.monotonic() + 30.0
        while not condition():
            assert time.monotonic() < deadline, "the watcher never saw it"
            time.sleep(0.01)

    with zenoh.open(ZenohOptions(fleet=keys.fleet).config()) as session:
        watcher = _Watcher(session, keys, None, dt)
        watcher.start()
        try:
            token = session.liveliness().declare_token(keys.service("recorder"))
            until(lambda: watcher.recorder_up)
            assert watcher.recorder_ready(0) and watcher.recorder_ready(RECORDER_LAG - 1)
            assert not watcher.recorder_ready(RECORDER_LAG)  # nothing written yet: tick -1
            session.put(keys.recorded, PROGRESS, attachment=encode_stamp(50 * dt))
            until(lambda: watcher.recorded_tick == 50)
            assert watcher.recorder_ready(50 + RECORDER_LAG) and not watcher.recorder_ready(51 + RECORDER_LAG)
            token.undeclare()
            until(lambda: not watcher.recorder_up)
            assert not watcher.recorder_ready(50)
            # A new recorder can only report once it has written ground truth: it gets the lag from here.
            token = session.liveliness().declare_token(keys.service("recorder"))
            until(lambda: watcher.recorder_up)
            assert watcher.recorder_ready(51 + RECORDER_LAG) and watcher.recorded_tick == 50 + RECORDER_LAG
            assert not watcher.recorder_ready(51 + 2 * RECORDER_LAG)
            token.undeclare()
        finally:
            watcher.close()


def _through_tick(world: World, tick: int) -> None:
    """Run the lockstep world, every robot answering, until `tick` is the current one (its observations not out)."""
    while world.tick < tick:
        world.begin_tick()
        for rid in world.ids:
            world.accept(world.keys.cmd(rid), _command(rid, world.tick))
        world.end_tick()


def test_a_lockstep_world_holds_at_a_process_fault_until_the_launcher_says_it_is_done(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from formation.protocol.messages import Event
    from formation.protocol.wire import encode_event
    from formation.world.faults import Fault

    crashes = (Fault("crash", at=0.02, robot="F1"), Fault("crash", at=0.02, robot="F2"))
    with _column_world("worldnodetest5", "lockstep") as world:
        keys = world.keys
        world.hold_for((*crashes, Fault("world-loss", at=0.01)))  # a world loss stops the world: not held for
        _through_tick(world, 1)
        assert not world.faults_due()
        _through_tick(world, 2)
        assert world.faults_due()

        def said(key_robot: str, fault: Fault) -> None:
            e = Event("fault", 0.02, fault.robot, fault.describe())
            world.session.put(keys.event("fault", key_robot), encode_event(e))

        said("F1", crashes[1])  # F1 speaking for F2 (a robot may put on its own event keys): not the launcher
        said("F1", crashes[0])
        said("F2", crashes[1])
        world.await_faults()
        assert world.lost == {"F1", "F2"} and world.stats.invalid == 1 and not world.faults_due()

        monkeypatch.setattr("formation.world.node.FAULT_PATIENCE", 0.2)
        world.told.undeclare()
        world.hold_for((Fault("freeze", at=0.05, robot="R", hold=1.0),))
        _through_tick(world, 5)
        with pytest.raises(TransportError, match=r"the launcher never said it carried out 'freeze at=0\.05"):
            world.await_faults()
        world.told.undeclare()
