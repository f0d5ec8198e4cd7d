"""Router service: a Python Zenoh session in router mode (we have no ``zenohd`` binary).

Keys: none of its own; it routes everything and declares the liveliness token ``alive/router``.
Config (env): ``COBOTGUARD_ZENOH_LISTEN`` (default ``tcp/127.0.0.1:7447``; in compose ``tcp/0.0.0.0:7447``).
A :class:`cobotguard.node.Node` without workers: routing runs in Zenoh's own threads.
"""

from __future__ import annotations

import logging
import threading

from cobotguard.bus import BusConfig
from cobotguard.node import Node

log = logging.getLogger("cobotguard.router")


def run(cfg: BusConfig, stop: threading.Event | None = None) -> int:
    with Node("router", cfg, mode="router", stop=stop) as node:
        log.info("router listening on %s (zid %s)", ", ".join(cfg.listen), node.session.zid())
        return node.run()


def main(argv: list[str] | None = None) -> int:
    return run(BusConfig.from_env(router=True))
