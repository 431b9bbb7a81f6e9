"""`formation router`: a Zenoh router in a Python process, the hub every other process connects to.

`formation run` starts one on a free loopback port and makes the world, the robots, the recorder and its
own monitor clients of it, so that losing any one of them (the world too) leaves the others talking; on
several hosts each host runs one and they are linked (docs/deployment.md). The router only forwards: it
subscribes to nothing and decodes nothing.
"""

from __future__ import annotations

import sys
import time

from formation.protocol.stop import STOP
from formation.protocol.transport import ProcessInfo, ZenohOptions, open_session, report, serve_info

POLL = 0.1
"""Seconds between looks at the stop flag."""


def run_router(options: ZenohOptions, name: str, listen: str) -> int:
    """Route until SIGINT or SIGTERM (main() then exits 130); `listen` is the endpoint unless --listen gives one.

    In the secure profile the router holds the fleet's access rules (protocol.security.access_control):
    zenoh enforces them only on the node that has them, which is why every other process is its client.
    """
    import zenoh

    # RUST_LOG chooses what zenoh logs to stderr; the denials of the access rules are at trace (docs/deployment.md).
    zenoh.init_log_from_env_or("error")
    endpoints = options.endpoints(options.listen, [listen])
    with open_session(options.config(listen=endpoints)) as session:
        token = session.liveliness().declare_token(options.keys.service(name))
        info = serve_info(session, options.keys, ProcessInfo.here(name, "router"))
        if sys.stderr.isatty():  # by hand, say where; under `formation run`, stay quiet like the other children
            report(f"router {name}: listening on {', '.join(endpoints)}")
        try:
            while not STOP:
                time.sleep(POLL)
        finally:
            info.undeclare()
            token.undeclare()
    return 0
