"""``cobotguard play SCENARIO``: play a scenario on the running system, as a task script would.

Sets the scenario's mode and tool (``cmd/mode``, ``cmd/tool``), drives the arm to the start of the goal
path, places the scenario's obstacles in the sim (``sim/scenario`` with ``{"obstacles": [...]}``: the
robot is not teleported), then streams the goal along ``goal_path`` at ``--rate`` Hz (``cmd/goal``) for
the scenario's duration, and prints the collisions counted by the sim during the play and the TCP error
to the final target. It is an ordinary Zenoh client: everything it does, any client can do.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from cobotguard.bus import BusConfig, command_publisher, open_session, query_json, wait_matching
from cobotguard.scenario import ScenarioError, load_scenario


def stream_goal_path(goal_pub, sc, rate_hz: float, t0_s: float = 0.0) -> tuple[int, int]:
    """Stream the scenario's goal path on ``cmd/goal`` at ``rate_hz`` in real time until its duration, starting
    at path time ``t0_s`` (e.g. the sim clock's reading at the start); (goals sent, ticks that were late)."""
    t_wall0, period, n, late = time.monotonic(), 1.0 / rate_hz, 0, 0
    while (t := t0_s + time.monotonic() - t_wall0) < sc.duration_s:
        p, rpy = sc.goal_path.target_at(t)
        goal_pub.put(json.dumps({"position": p.tolist(), "rpy": rpy.tolist()}))
        n += 1
        sleep = t_wall0 + n * period - time.monotonic()
        late += sleep < 0
        time.sleep(max(0.0, sleep))
    return n, late


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="cobotguard play", description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="packaged scenario name or a YAML/JSON file")
    ap.add_argument("--rate", type=float, default=10.0, help="goal update rate [Hz]")
    ap.add_argument("--seed", type=int, default=0, help="trial seed (scenario jitter)")
    a = ap.parse_args(argv)
    try:
        sc = load_scenario(a.scenario).randomized(a.seed)
    except ScenarioError as exc:
        print(f"cobotguard play: {exc}", file=sys.stderr)
        return 2
    cfg = BusConfig.from_env()
    k = cfg.keys
    session = open_session(cfg)
    try:
        goal_pub = command_publisher(session, k.goal)
        if not wait_matching(goal_pub, 5.0):
            print(f"cobotguard play: nobody subscribes to {k.goal}: is the system running (`make demo`)?",
                  file=sys.stderr)
            return 1
        session.put(k.mode, json.dumps({"mode": sc.mode}))
        session.put(k.tool, json.dumps({"size": list(sc.tool.size), "offset": list(sc.tool.offset)}))
        p0, rpy0 = sc.goal_path.target_at(0.0)
        goal_pub.put(json.dumps({"position": p0.tolist(), "rpy": rpy0.tolist()}))
        time.sleep(3.0)  # let the arm reach the start of the path before the obstacles appear
        before = (query_json(session, k.sim_status) or {}).get("collisions", {})
        session.put(k.scenario, json.dumps({"obstacles": [o.to_dict() for o in sc.obstacles]}))
        stream_goal_path(goal_pub, sc, a.rate)
        sim = query_json(session, k.sim_status) or {}
        st = query_json(session, k.status) or {}
    finally:
        session.close()
    p_final, _ = sc.goal_path.final_target()
    tcp = (st.get("tcp") or {}).get("position")
    err = None if tcp is None else float(np.linalg.norm(np.asarray(tcp) - p_final))
    after = sim.get("collisions", {})
    delta = {n: after.get(n, 0) - before.get(n, 0) for n in ("body_events", "tool_events", "body_steps", "tool_steps")}
    print(json.dumps({"scenario": sc.name, "mode": sc.mode, "final_error_m": err, "collisions": delta}, indent=2))
    return 0
