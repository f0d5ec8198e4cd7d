"""``cobotguard health <service>``: exit 0 iff the service's liveliness token ``alive/<service>`` is on the bus.

Used as the Docker healthcheck of every service (``docker-compose.yml``) and handy by hand. A token is declared
by the service's own session, so it is present exactly while that session is up and connected to the router;
a crashed or killed service loses it within Zenoh's lease (~10 s at worst, usually at once on a closed socket).

The check opens a Zenoh *client* session, not a peer: a short-lived peer would make every other peer open a
connection to it (gossip) on each healthcheck; a client talks to the router only. Bus config from the usual
environment (``COBOTGUARD_ROBOT``, ``COBOTGUARD_ZENOH_CONNECT``; see ``cobotguard.bus``).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

import tyro


@dataclass(frozen=True)
class HealthArgs:
    service: tyro.conf.Positional[str]
    """service name, as in its token ``cobotguard/<robot>/alive/<service>`` (router, sim, ik, ...)"""
    timeout_s: float = 2.0
    """how long to wait for the router and the liveliness reply [s]"""
    quiet: bool = False
    """print nothing, only set the exit code"""


def is_alive(session, keys, service: str, timeout_s: float) -> bool:
    """True iff ``alive/<service>`` answers a liveliness query within ``timeout_s``."""
    key = keys.alive_token(service)
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=timeout_s))


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(HealthArgs, args=sys.argv[1:] if argv is None else argv, description=__doc__.split("\n")[0])
    # Import Zenoh only now: `--help` stays fast.
    import zenoh

    from cobotguard.bus import BusConfig

    cfg = dataclasses.replace(BusConfig.from_env(), listen=())
    conf = cfg.zenoh_config(mode="client")
    # A client that cannot reach the router must fail the check, not retry forever.
    conf.insert_json5("connect/timeout_ms", str(int(args.timeout_s * 1000)))
    conf.insert_json5("connect/exit_on_failure", "true")
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        if not args.quiet:
            print(f"{args.service}: router unreachable at {', '.join(cfg.connect)} ({exc})", file=sys.stderr)
        return 1
    try:
        up = is_alive(session, cfg.keys, args.service, args.timeout_s)
    finally:
        session.close()
    if not args.quiet:
        print(f"{args.service}: {'alive' if up else 'no liveliness token'} ({cfg.keys.alive_token(args.service)})")
    return 0 if up else 1
