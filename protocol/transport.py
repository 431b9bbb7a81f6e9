"""Zenoh plumbing shared by every process: flags, session config, presence, process info.

Multicast scouting is always off. `formation run` starts a router (`formation router`, a zenoh session in
router mode: no zenohd binary) on an explicit loopback endpoint, and every other process is its client.
"""

from __future__ import annotations

import argparse
import json
import os
import posixpath
import socket
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any

import msgpack
import zenoh

from formation.protocol.errors import ScenarioError, TransportError
from formation.protocol.keys import FleetKeys
from formation.protocol.security import PROFILES, access_control, load_identity, robots_of
from formation.protocol.stop import STOP
from formation.protocol.wire import encode_map

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")
SERVICES = ("recorder", "launcher")
"""Processes other than robots and the world that a process may wait for (`--await`)."""
BLOCKING: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": False}
"""How every process publishes what it must not lose (commands, poses, observations, truth, events): never
dropped under load (a put's default drops when the queue is busy). Not express: a put then only queues the
sample (1-2 µs instead of 20-60 µs of the caller's time for its own write) and zenoh's transmit thread sends
what has queued in one batch. An idle link sends at once. At 100 robots in lockstep the world sent 24 TCP
segments per tick instead of 184 (docs/runtime.md, "Batched puts"). Every sample goes through the same
queue, so their order is kept."""
CLIENT_CONNECT_TIMEOUT = 30.0
"""Seconds a client keeps trying to reach the process it connects to (a router) when it starts."""
ROUTER_WAIT_BEFORE_CLOSE = 1.0
"""Seconds a router waits on one client's full queue before it closes that client's transport (zenoh's default
is 5 s). While it waits it forwards nothing for anyone: one robot behind a downed link stalled the whole fleet
for 5 s, longer than the world's 2 s command timeout, so every robot was failed (docs/deployment.md)."""


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    """The flags zenoh-python's own examples take, plus the fleet name."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", choices=MODES, default="peer", help="zenoh mode (%(default)s)")
    group.add_argument("--connect", "-e", action="append", metavar="ENDPOINT", help="endpoint to connect to")
    group.add_argument("--listen", "-l", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    group.add_argument("--config", metavar="FILE", help="zenoh JSON5 config file (flags override it)")
    group.add_argument("--cfg", action="append", metavar="KEY:VALUE", help="zenoh config entry, VALUE in JSON5")
    add_fleet_flag(group)
    add_profile_flags(group)


def add_profile_flags(group: Any) -> None:
    group.add_argument(
        "--profile", choices=PROFILES, default="local", help="local (default), hosts, or secure: mutual TLS and ACL"
    )
    group.add_argument("--certs", metavar="DIR", help="certificate directory of the secure profile (formation certs)")


def add_fleet_flag(group: Any) -> None:
    group.add_argument("--fleet", default="default", help="fleet name: keys live under formation/<fleet>")


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    """How one process joins the fleet's Zenoh network: the flags of `add_zenoh_flags`, as plain data."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    entries: tuple[str, ...] = ()
    """`--cfg KEY:VALUE` settings, applied last."""
    fleet: str = "default"
    profile: str = "local"
    certs: str | None = None
    """The certificate directory (secure profile)."""
    identity: str = ""
    """Whose certificate this process presents: a robot id, world, recorder, router or launcher."""

    @classmethod
    def from_args(cls, args: argparse.Namespace, identity: str = "") -> ZenohOptions:
        return cls(
            args.mode,
            tuple(args.connect or ()),
            tuple(args.listen or ()),
            args.config,
            tuple(args.cfg or ()),
            args.fleet or "default",
            args.profile,
            args.certs,
            identity,
        )

    @property
    def secure(self) -> bool:
        return self.profile == "secure"

    @property
    def scheme(self) -> str:
        """The link protocol of this profile's endpoints."""
        return "tls" if self.secure else "tcp"

    def endpoints(self, given: Iterable[str], default: Iterable[str]) -> list[str]:
        """The endpoints given, or the defaults in this profile's scheme; a secure process speaks only tls."""
        if given:
            chosen = list(given)
            if self.secure and (bad := [e for e in chosen if not e.startswith("tls/")]):
                raise ScenarioError("--connect/--listen", bad[0], "the secure profile speaks only tls/ endpoints")
            return chosen
        return [f"{self.scheme}/{e.split('/', 1)[1]}" for e in default]

    def security_entries(self) -> list[tuple[str, str]]:
        """Mutual TLS with this process's certificate and, for a router, the fleet's access rules."""
        if not self.secure:
            return []
        if not self.certs:
            raise ScenarioError("--certs", "", "the secure profile needs --certs DIR (formation certs)")
        identity = load_identity(self.certs, self.identity)
        entries = identity.tls_entries()
        if self.mode == "router":
            rules = access_control(self.fleet, robots_of(self.certs), sorted({"router", self.identity}))
            entries.append(("access_control", json.dumps(rules)))
        return entries

    @property
    def keys(self) -> FleetKeys:
        return FleetKeys(self.fleet)

    def config(self, *, listen: Iterable[str] = (), connect: Iterable[str] = ()) -> Any:
        """A zenoh.Config; `listen`/`connect` are the defaults used when the options give none.

        The one place a session config is built: multicast scouting is always off (it fails silently here), and
        so is shared memory (`--cfg transport/shared_memory/enabled:true` turns it on): zenoh sends a payload
        above its size threshold through a /dev/shm segment that every receiver maps, which took a robot of
        grid100 from 37 to 57 MB resident, for no measured gain in rate (docs/runtime.md).
        """
        try:
            cfg = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        except Exception as exc:  # zenoh raises its own error type for unreadable or invalid files
            raise ScenarioError(self.config_file or "", "<file>", f"invalid zenoh config: {exc}") from None
        entries: list[tuple[str, str]] = [
            ("mode", json.dumps(self.mode)),
            ("scouting/multicast/enabled", "false"),
            ("transport/shared_memory/enabled", "false"),
            ("connect/endpoints", json.dumps(self.endpoints(self.connect, connect))),
            ("listen/endpoints", json.dumps(self.endpoints(self.listen, listen) if self.mode != "client" else [])),
            *self.security_entries(),
        ]
        if self.mode == "router":
            wait_us = round(ROUTER_WAIT_BEFORE_CLOSE * 1e6)
            entries.append(("transport/link/tx/queue/congestion_control/block/wait_before_close", str(wait_us)))
        if self.mode == "client":
            # A client's open() fails at once when nothing listens yet; processes start in any order.
            entries.append(("connect/timeout_ms", str(round(CLIENT_CONNECT_TIMEOUT * 1000))))
        for item in self.entries:
            key, sep, value = item.partition(":")
            if not sep or not key:
                raise ScenarioError("--cfg", item, "must be KEY:VALUE")
            entries.append((key, value))
        for key, value in entries:
            try:
                cfg.insert_json5(key, value)
            except Exception as exc:  # an unknown key or a bad value
                raise ScenarioError("--cfg", key, f"rejected by zenoh: {exc}") from None
        return cfg


@contextmanager
def open_session(cfg: Any) -> Iterator[Any]:
    """A zenoh session, closed on the way out; a failure to open it is a TransportError naming the cause.

    Closing waits for the session's links to wind down; if that times out (peers already gone, a busy
    machine), the process is ending anyway and the timeout is not an error of the run.
    """
    try:
        session = zenoh.open(cfg)
    except Exception as exc:  # zenoh raises its own ZError for every kind of failure
        endpoints = cfg.get_json("connect/endpoints")
        raise TransportError(f"cannot open a zenoh session (connect {endpoints}): {exc}") from None
    try:
        yield session
    finally:
        with suppress(Exception):  # ZError "close operation timed out"
            session.close()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass(frozen=True, slots=True)
class ProcessInfo:
    """Who a process is: answered on formation/<fleet>/info/<name>, collected into the log's roster."""

    name: str
    role: str
    pid: int
    host: str

    @classmethod
    def here(cls, name: str, role: str) -> ProcessInfo:
        return cls(name, role, os.getpid(), socket.gethostname())

    def as_map(self) -> dict[str, Any]:
        return {"name": self.name, "role": self.role, "pid": self.pid, "host": self.host}


def serve_info(session: Any, keys: FleetKeys, info: ProcessInfo) -> Any:
    """Declare the queryable that tells the world who this process is."""
    payload = encode_map("info", info.as_map())
    key = keys.info(info.name)

    def reply(query: Any) -> None:
        query.reply(key, payload)

    return session.declare_queryable(key, reply)


def collect_info(session: Any, keys: FleetKeys, timeout: float = 2.0) -> dict[str, dict[str, Any]]:
    """Ask every process of the fleet who it is."""
    found: dict[str, dict[str, Any]] = {}
    for reply in session.get(f"{keys.prefix}/info/**", timeout=timeout):
        if reply.ok is None:
            continue
        try:
            doc = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            found[str(doc["name"])] = {k: doc[k] for k in ("role", "pid", "host")}
        except Exception:  # a reply from something that is not one of ours; ignore it
            continue
    return found


def await_tokens(session: Any, wanted: set[str], timeout: float, what: str) -> None:
    """Block until a liveliness token exists on every key in `wanted`."""
    if not wanted:
        return
    seen: set[str] = set()
    deadline = time.monotonic() + timeout
    sub = session.liveliness().declare_subscriber(
        # `a/b/**` also matches `a/b` itself, so one subscriber covers every wanted key.
        f"{posixpath.commonpath(list(wanted))}/**",
        history=True,
        handler=zenoh.handlers.FifoChannel(1024),
    )
    try:
        while not wanted <= seen:
            STOP.check()
            sample = sub.try_recv()
            if sample is None:
                if time.monotonic() > deadline:
                    missing = ", ".join(sorted(k.rsplit("/", 1)[-1] for k in wanted - seen))
                    raise TransportError(f"{what}: gave up after {timeout:g} s waiting for {missing}")
                time.sleep(0.005)
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(str(sample.key_expr))
            else:
                seen.discard(str(sample.key_expr))
    finally:
        sub.undeclare()


def await_departure(session: Any, keys: Iterable[str], timeout: float) -> bool:
    """Wait until no liveliness token is left on `keys` (the processes left); False if some stayed `timeout` s."""
    wanted = set(keys)
    deadline = time.monotonic() + timeout
    while wanted:
        present = set()
        for reply in session.liveliness().get(f"{posixpath.commonpath(list(wanted))}/**", timeout=0.5):
            if reply.ok is not None:
                present.add(str(reply.ok.key_expr))
        wanted &= present
        if not wanted:
            break
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def report(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
