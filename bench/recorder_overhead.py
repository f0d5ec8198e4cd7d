"""Added latency on the control loop when the MCAP recorder records the whole bus at full rate.

    .venv/bin/python bench/recorder_overhead.py [--seconds 15] [--json out.json]

Starts router + sim (camera on: depth at 15 Hz is the bulk of the bytes) + ik on a free loopback port,
keeps the arm moving between goals, and measures the control loop with
:func:`cobotguard.bench.latency.measure` (joint state -> ik -> command hops from the message headers,
rates, late ticks) in alternating phases of ``--seconds`` each, A B A B A (``--cycles 2``): A = without
recorder, B = with ``cobotguard record`` on ``cobotguard/<robot>/**``; alternation spreads the drift of
a shared machine over both. Prints each phase, the recorder's own CPU and throughput, and the ratios
mean(B) / mean(A).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from cobotguard.bench.fuzz import cpu_s
from cobotguard.bench.latency import GOALS, measure
from cobotguard.bus import BusConfig, open_session, query_json
from cobotguard.launch import free_port, start_service, stop_services
from cobotguard.record.writer import has_summary


def _start(name: str, args: list[str], env: dict, logs: Path) -> subprocess.Popen:
    return start_service(name, args, env, logs, log_mode="wb")


def _status(cfg: BusConfig) -> dict:
    s = open_session(cfg)
    try:
        for _ in range(5):  # a fresh session needs a moment for its routes through the router
            time.sleep(0.5)
            out = query_json(s, cfg.keys.recorder_status, 2.0)
            if out:
                return out
        return {}
    finally:
        s.close()


def _figures(r: dict) -> dict:
    h = r["hops_ms"]
    return {"e2e_p50_ms": h["end_to_end"].get("p50"), "e2e_p99_ms": h["end_to_end"].get("p99"),
            "state_ik_p50_ms": h["state->ik"].get("p50"), "state_ik_p99_ms": h["state->ik"].get("p99"),
            "cmd_rate_hz": r["joint_command"].get("rate_hz"), "cmd_gap_p99_ms": r["joint_command"].get("gap_p99_ms"),
            "cmd_late_ticks": r["joint_command"].get("late_ticks"), "js_rate_hz": r["joint_state"].get("rate_hz"),
            "depth_rate_hz": r["depth"].get("rate_hz")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each phase")
    ap.add_argument("--cycles", type=int, default=2, help="A B pairs; the run is A B A B ... A")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, COBOTGUARD_ZENOH_CONNECT=endpoint, COBOTGUARD_ZENOH_LISTEN="tcp/127.0.0.1:0",
               PYTHONUNBUFFERED="1")
    tmp = Path(tempfile.mkdtemp(prefix="recbench-"))
    procs: list[subprocess.Popen] = []
    cfg = BusConfig(robot=env.get("COBOTGUARD_ROBOT", "indy7"), connect=(endpoint,))
    report: dict = {"seconds_per_phase": a.seconds, "machine": {"cpus": os.cpu_count(),
                                                                "loadavg_start": os.getloadavg()}}
    try:
        procs.append(_start("router", [], dict(env, COBOTGUARD_ZENOH_LISTEN=endpoint), tmp))
        time.sleep(1.0)
        procs += [_start("sim", [], env, tmp), _start("ik", [], env, tmp)]
        time.sleep(5.0)
        phases: dict[str, list[dict]] = {"without": [], "with_recorder": []}
        rec_figures: list[dict] = []
        for cycle in range(a.cycles):
            phases["without"].append(_figures(measure(cfg, a.seconds, GOALS)))
            out_dir = tmp / f"mcap{cycle}"
            rec = _start("record", ["--recorder.out-dir", str(out_dir)], env, tmp)
            time.sleep(3.0)  # interpreter start, subscription
            cpu0, t0 = cpu_s(rec.pid), time.monotonic()
            phases["with_recorder"].append(_figures(measure(cfg, a.seconds, GOALS)))
            cpu1, t1 = cpu_s(rec.pid), time.monotonic()
            status = _status(cfg)
            rec.terminate()
            rec.wait(timeout=20)
            files = sorted(out_dir.glob("*.mcap"))
            rec_figures.append({
                "messages": status.get("messages"), "dropped": status.get("dropped"),
                "payload_mb_per_s": round((status.get("bytes") or 0) / 1e6 / (a.seconds + 3.0), 2),
                "file_mb": round(sum(p.stat().st_size for p in files) / 1e6, 2),
                "recorder_cpu_of_one_core": round((cpu1 - cpu0) / (t1 - t0), 3),
                "finished_with_summary": all(has_summary(p) for p in files)})
        phases["without"].append(_figures(measure(cfg, a.seconds, GOALS)))  # A ... A: drift shows
        report["phases"] = phases
        report["recorder"] = rec_figures
        mean = {c: {k: float(np.mean([ph[k] for ph in phases[c] if ph.get(k) is not None]))
                    for k in phases[c][0]} for c in phases}
        report["mean"] = {c: {k: round(v, 3) for k, v in m.items()} for c, m in mean.items()}
        ratios, added = {}, {}
        for k in ("e2e_p50_ms", "e2e_p99_ms", "state_ik_p50_ms", "state_ik_p99_ms", "cmd_gap_p99_ms", "cmd_rate_hz"):
            b, w = mean["without"][k], mean["with_recorder"][k]
            ratios[k], added[k] = round(w / b, 2), round(w - b, 3)
        report["ratio_with_vs_without"] = ratios
        report["added"] = added
        report["machine"]["loadavg_end"] = os.getloadavg()
    finally:
        stop_services(procs, timeout_s=15)
        shutil.rmtree(tmp, ignore_errors=True)
    text = json.dumps(report, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
