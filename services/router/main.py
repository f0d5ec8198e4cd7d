"""Router service: a Python Zenoh session in router mode (we have no ``zenohd`` binary).

Keys: none of its own; it routes everything and declares the liveliness token ``alive/router``.
Config (env): ``COBOTGUARD_ZENOH_LISTEN`` (default ``tcp/127.0.0.1:7447``; in compose ``tcp/0.0.0.0:7447``).
"""

from __future__ import annotations

import logging
import signal
import threading

from cobotguard.bus import BusConfig, declare_alive, open_session

log = logging.getLogger("cobotguard.router")


def run(cfg: BusConfig, stop: threading.Event) -> None:
    session = open_session(cfg, mode="router")
    token = declare_alive(session, cfg.keys, "router")
    log.info("router listening on %s (zid %s)", ", ".join(cfg.listen), session.zid())
    try:
        stop.wait()
    finally:
        token.undeclare()
        session.close()


def main(argv: list[str] | None = None) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    run(BusConfig.from_env(router=True), stop)
    return 0
