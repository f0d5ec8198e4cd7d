"""CPU share of the sim service with its depth camera (issue 11: 15 Hz at <= 0.3 core), culled ray casting
against every ray, measured in the same run.

    .venv/bin/python bench/sim_cpu.py --seconds 30 [--depth-hz 15] [--json docs/bench/sim-cpu.json]

For each variant it starts a router and ``cobotguard sim`` (424x240 camera; ``--no-camera-cull`` for the
baseline) on a free port, holds the arm on a goal cycle with the ik so that the robot moves through the image,
lets the crossing_0.2 obstacle set run, and reads the sim process's CPU time from /proc (Linux) over
``--seconds`` after a warm-up, and the depth rate and last frame time from ``sim/status``. Variants alternate
(``--rounds``) so that other load on the machine falls on both.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from cobotguard.bench.fuzz import cpu_s
from cobotguard.bus import BusConfig, open_session, query_json
from cobotguard.launch import free_port, start_service, stop_services
from cobotguard.scenario import load_scenario

GOALS = [[0.5, 0.25, 0.3], [0.45, -0.3, 0.25], [0.6, 0.0, 0.45], [0.4, 0.1, 0.2]]


def run_variant(cull: bool, seconds: float, depth_hz: float, warmup_s: float, log_dir: Path) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, COBOTGUARD_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    procs = [start_service("router", [], dict(env, COBOTGUARD_ZENOH_LISTEN=endpoint), log_dir, log_mode="wb")]
    time.sleep(1.0)
    sim_args = ["--depth-hz", str(depth_hz)] + ([] if cull else ["--no-camera-cull"])
    sim = start_service("sim", sim_args, env, log_dir, log_mode="wb")
    procs += [sim, start_service("ik", [], env, log_dir, log_mode="wb")]
    os.environ["COBOTGUARD_ZENOH_CONNECT"] = endpoint
    cfg = BusConfig.from_env()
    session = open_session(cfg)
    try:
        time.sleep(3.0)
        scenario = load_scenario("crossing_0.2")
        session.put(cfg.keys.scenario, json.dumps({"obstacles": [o.to_dict() for o in scenario.obstacles]}))
        t_end, i = time.monotonic() + warmup_s + seconds, 0
        c0 = t0 = None
        while time.monotonic() < t_end:
            session.put(cfg.keys.goal, json.dumps({"position": GOALS[i % len(GOALS)]}))
            i += 1
            if c0 is None and time.monotonic() >= t_end - seconds:
                c0, t0 = cpu_s(sim.pid), time.monotonic()
            time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
        share = (cpu_s(sim.pid) - c0) / (time.monotonic() - t0)
        st = query_json(session, cfg.keys.sim_status) or {}
    finally:
        session.close()
        stop_services(procs)
    rates = st.get("rates", {})
    return {"cull": cull, "sim_cpu_cores": round(share, 3), "depth_hz": round(rates.get("depth_hz", 0.0), 2),
            "last_frame_ms": round(rates.get("depth_frame_ms", 0.0), 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--warmup", type=float, default=5.0)
    ap.add_argument("--depth-hz", type=float, default=15.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--log-dir", type=Path, default=Path("runs/bench"))
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    a.log_dir.mkdir(parents=True, exist_ok=True)
    rows = [run_variant(cull, a.seconds, a.depth_hz, a.warmup, a.log_dir)
            for _ in range(a.rounds) for cull in (False, True)]
    for r in rows:
        print(json.dumps(r))
    mean = {c: sum(r["sim_cpu_cores"] for r in rows if r["cull"] == c) / a.rounds for c in (False, True)}
    report = {"seconds": a.seconds, "depth_hz_set": a.depth_hz, "rows": rows,
              "sim_cpu_cores_every_ray": round(mean[False], 3), "sim_cpu_cores_culled": round(mean[True], 3),
              "ratio": round(mean[False] / mean[True], 2) if mean[True] else None,
              "machine": {"cpus": os.cpu_count(), "load_average": os.getloadavg()}}
    print(json.dumps(report, indent=1))
    if a.json:
        a.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
