"""The robot process's world watchdog, on a real Zenoh session."""

from __future__ import annotations

import threading
import time

import zenoh

from formation.agents.node import WorldWatchdog
from formation.protocol.keys import FleetKeys
from formation.protocol.messages import Observation
from formation.protocol.transport import BLOCKING, free_port
from formation.protocol.wire import decode_command, decode_event

from ..protocol.test_transport import flags, zenoh_config


class CountedEvent(threading.Event):
    """A threading.Event that counts the watchdog's sleeps: each is one wake-up of its thread."""

    sleeps = 0

    def wait(self, timeout: float | None = None) -> bool:
        self.sleeps += 1
        return super().wait(timeout)


def test_the_watchdog_holds_the_robot_only_once_the_world_has_been_quiet_for_its_timeout() -> None:
    keys = FleetKeys("watchdogtest")
    timeout = 1.0
    with zenoh.open(zenoh_config(flags("-l", f"tcp/127.0.0.1:{free_port()}"))) as session:
        commands = session.declare_subscriber(keys.cmd("F1"), zenoh.handlers.FifoChannel(64))
        events = session.declare_subscriber(keys.event("**"), zenoh.handlers.FifoChannel(64))
        watchdog = WorldWatchdog(session, keys, "F1", session.declare_publisher(keys.cmd("F1"), **BLOCKING), timeout)
        watchdog.stopping = CountedEvent()
        watchdog.start()
        try:
            # Observations every 50 ms for 2.5 timeouts: the watchdog, asleep until the newest would be stale, is quiet.
            for tick in range(50):
                watchdog.heard(Observation("F1", tick, tick * 0.05, 0.0, 0.0, 0.0))
                time.sleep(0.05)
            assert commands.try_recv() is None and events.try_recv() is None
            # It slept until the newest observation would be stale (about once a second), not once per tick.
            assert watchdog.stopping.sleeps <= 8
            last_heard = time.monotonic()
            hold = commands.recv()
            quiet = time.monotonic() - last_heard
            command = decode_command(hold.payload.to_bytes())
            assert (command.mode, command.v, command.omega, command.tick) == ("hold", 0.0, 0.0, 49)
            assert timeout - 0.06 <= quiet <= timeout + 0.5  # not early (less the last sleep), nor late
            assert decode_event(events.recv().payload.to_bytes()).kind == "world_silent"
            watchdog.heard(Observation("F1", 50, 2.5, 0.0, 0.0, 0.0))
            assert decode_event(events.recv().payload.to_bytes()).kind == "world_back"
        finally:
            watchdog.close()
        assert not watchdog.is_alive()
