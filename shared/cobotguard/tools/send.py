"""``cobotguard send ...`` / ``cobotguard status``: operate the system from a shell, like any Zenoh client.

    cobotguard send goal 0.5 0.1 0.3 [--rpy 3.1416 0 0]
    cobotguard send mode protective
    cobotguard send tool --size 0.08 0.14 0.10 --offset 0 0 0.05
    cobotguard send stop
    cobotguard send scenario crossing_0.2        # sim only: loads its obstacles (a packaged name or a file);
                                                 # `cobotguard play crossing_0.2` also drives its goal path
    cobotguard status

``send`` waits (up to 5 s) until a service subscribes to the key, then briefly for an ``events`` error
caused by the command; it exits 1 if nobody subscribes (the system is not running) or the system rejected
the command. ``status`` exits 1 if nobody answers in 3 s.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from cobotguard.bus import BusConfig, command_publisher, open_session, query_json, wait_matching
from cobotguard.interface.commands import parse_event


def _scenario_payload(arg: str) -> bytes:
    from pathlib import Path

    from cobotguard.scenario import SCENARIO_DIR

    p = Path(arg)
    if not p.exists():  # a packaged scenario name
        p = SCENARIO_DIR / f"{arg}.yaml"
    if p.exists():
        text = p.read_text()
        if p.suffix in (".yaml", ".yml"):
            import yaml

            return json.dumps(yaml.safe_load(text)).encode()
        return text.encode()
    raise SystemExit(f"cobotguard send: no scenario file or packaged scenario named {arg!r}")


def build(argv: list[str]) -> tuple[str, bytes]:
    """argv -> (key attribute, JSON payload)."""
    ap = argparse.ArgumentParser(prog="cobotguard send")
    sub = ap.add_subparsers(dest="what", required=True)
    g = sub.add_parser("goal")
    g.add_argument("xyz", type=float, nargs=3)
    g.add_argument("--rpy", type=float, nargs=3, default=None)
    m = sub.add_parser("mode")
    m.add_argument("mode")
    t = sub.add_parser("tool")
    t.add_argument("--size", type=float, nargs=3, required=True)
    t.add_argument("--offset", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    sub.add_parser("stop")
    s = sub.add_parser("scenario", help="load a scenario's scene in the sim (its goals: `cobotguard play`)")
    s.add_argument("scenario", help="packaged scenario name or a YAML/JSON file")
    r = sub.add_parser("raw", help="publish a raw payload on a key attribute (goal, mode, ...)")
    r.add_argument("key")
    r.add_argument("payload")
    a = ap.parse_args(argv)
    if a.what == "goal":
        obj = {"position": a.xyz} | ({"rpy": a.rpy} if a.rpy else {})
        return "goal", json.dumps(obj).encode()
    if a.what == "mode":
        return "mode", json.dumps({"mode": a.mode}).encode()
    if a.what == "tool":
        return "tool", json.dumps({"size": a.size, "offset": a.offset}).encode()
    if a.what == "stop":
        return "stop", b"{}"
    if a.what == "scenario":
        return "scenario", _scenario_payload(a.scenario)
    return a.key, a.payload.encode()


def main(argv: list[str]) -> int:
    attr, payload = build(argv)
    cfg = BusConfig.from_env()
    session = open_session(cfg)
    errors: list[dict] = []
    key = getattr(cfg.keys, attr)

    def on_event(sample) -> None:
        try:
            ev = parse_event(sample.payload.to_bytes())
        except ValueError:  # not a JSON object, or whatever a hostile payload raises
            return
        if ev.get("level") == "error" and ev.get("key") in (key, None):
            errors.append(ev)

    sub = session.declare_subscriber(cfg.keys.events, on_event)
    pub = command_publisher(session, key)
    try:
        if not wait_matching(pub, 5.0):
            print(f"nobody subscribes to {key}: is the system running (`make demo`)?", file=sys.stderr)
            return 1
        time.sleep(0.2)  # our events subscription reaches the services through the same router
        pub.put(payload)
        time.sleep(0.7)  # a rejection comes back as an error event within a few ticks
    finally:
        sub.undeclare()
        pub.undeclare()
        session.close()
    if errors:
        for ev in errors:
            print(f"rejected by {ev.get('service')}: {ev.get('message')}", file=sys.stderr)
        return 1
    print(f"sent {key}: {payload.decode()}")
    return 0


def status_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="cobotguard status")
    ap.add_argument("--sim", action="store_true", help="ask the sim's status instead")
    a = ap.parse_args(argv)
    cfg = BusConfig.from_env()
    session = open_session(cfg)
    try:
        st = query_json(session, cfg.keys.sim_status if a.sim else cfg.keys.status, timeout_s=3.0)
    finally:
        session.close()
    if st is None:
        print("no answer: is the system running (`make demo`)?", file=sys.stderr)
        return 1
    print(json.dumps(st, indent=2))
    return 0
