"""``cobotguard health <service>``: exit 0 iff the service's liveliness token ``alive/<service>`` is on the bus.

Used as the Docker healthcheck of every service (``docker-compose.yml``) and handy by hand. A token is declared
by the service's own session while its supervised loops meet their deadlines (``cobotguard.node``: a stalled
loop withdraws it until it ticks again), so it is present only while the service works and is connected to the
router; a crashed or killed service loses it within Zenoh's lease (~10 s at worst, usually at once on a closed
socket).

The check opens a Zenoh *client* session, not a peer: a short-lived peer would make every other peer open a
connection to it (gossip) on each healthcheck; a client talks to the router only. Bus config from the usual
environment (``COBOTGUARD_ROBOT``, ``COBOTGUARD_ZENOH_CONNECT``; see ``cobotguard.bus``).

Why argparse and a hand-made Zenoh config rather than tyro and ``BusConfig``: this runs every few seconds in
every container, on 2-core machines next to 50 Hz loops. ``cobotguard.bus`` pulls numpy in (through
``interface.commands``) and tyro costs ~0.1 s: together ~0.3 s of CPU per check against ~0.05 s without.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from cobotguard.interface.keys import DEFAULT_ROBOT, Keys

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"  # as cobotguard.bus.DEFAULT_ROUTER


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="cobotguard health", description=__doc__.split("\n")[0])
    p.add_argument("service", help="service name, as in its token cobotguard/<robot>/alive/<service>")
    p.add_argument("--timeout-s", type=float, default=2.0, help="wait for the router and the reply [s]")
    p.add_argument("--quiet", action="store_true", help="print nothing, only set the exit code")
    return p.parse_args(argv)


def client_config(connect: list[str], timeout_s: float):
    """Zenoh client to the router(s): no listening, no scouting, give up after ``timeout_s``."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    conf.insert_json5("connect/exit_on_failure", "true")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def is_alive(session, keys: Keys, service: str, timeout_s: float) -> bool:
    """True iff ``alive/<service>`` answers a liveliness query within ``timeout_s``."""
    return any(r.ok is not None for r in session.liveliness().get(keys.alive_token(service), timeout=timeout_s))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import zenoh

    keys = Keys(os.environ.get("COBOTGUARD_ROBOT", DEFAULT_ROBOT))
    connect = [e.strip() for e in os.environ.get("COBOTGUARD_ZENOH_CONNECT", DEFAULT_ROUTER).split(",") if e.strip()]
    try:
        session = zenoh.open(client_config(connect, args.timeout_s))
    except zenoh.ZError as exc:
        if not args.quiet:
            print(f"{args.service}: router unreachable at {', '.join(connect)} ({exc})", file=sys.stderr)
        return 1
    try:
        up = is_alive(session, keys, args.service, args.timeout_s)
    finally:
        session.close()
    if not args.quiet:
        print(f"{args.service}: {'alive' if up else 'no liveliness token'} ({keys.alive_token(args.service)})")
    return 0 if up else 1
