"""Added latency on the control loop when the MCAP recorder records the whole bus at full rate.

    .venv/bin/python bench/recorder_overhead.py [--seconds 15] [--json out.json]

Starts router + sim (camera on: depth at 15 Hz is the bulk of the bytes) + ik on a free loopback port,
keeps the arm moving between goals, and measures the control loop with
:func:`cobotguard.bench.latency.measure` (joint state -> ik -> command hops from the message headers,
rates, late ticks) in three phases of ``--seconds`` each: A = without recorder, B = with
``cobotguard record`` on ``cobotguard/<robot>/**``, A' = without again (so drift of the shared machine
shows). Prints each phase and the ratios B / mean(A, A').
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cobotguard.bench.latency import measure
from cobotguard.bus import BusConfig, open_session, query_json

GOALS = [[0.5, 0.25, 0.3], [0.45, -0.3, 0.25], [0.6, 0.0, 0.45]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(name: str, args: list[str], env: dict, logs: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cobotguard.cli", name, *args], env=env,
                            stdout=open(logs / f"{name}.log", "wb"), stderr=subprocess.STDOUT)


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
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    port = _free_port()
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
        phases = {}
        phases["A_without"] = measure(cfg, a.seconds, GOALS)
        rec = _start("record", ["--recorder.out-dir", str(tmp / "mcap")], env, tmp)
        time.sleep(3.0)  # interpreter start, subscription
        phases["B_with_recorder"] = measure(cfg, a.seconds, GOALS)
        s = open_session(cfg)
        status = query_json(s, cfg.keys.recorder_status, 5.0) or {}
        s.close()
        rec.terminate()
        rec.wait(timeout=20)
        phases["A2_without"] = measure(cfg, a.seconds, GOALS)
        report["phases"] = {k: _figures(v) for k, v in phases.items()}
        report["recorder"] = {"messages": status.get("messages"), "bytes": status.get("bytes"),
                              "dropped": status.get("dropped"),
                              "mb_per_s": round((status.get("bytes") or 0) / 1e6 / (a.seconds + 3.0), 2),
                              "file_bytes": sum(p.stat().st_size for p in (tmp / "mcap").glob("*.mcap"))}
        base, with_ = report["phases"]["A_without"], report["phases"]["B_with_recorder"]
        base2 = report["phases"]["A2_without"]
        ratios = {}
        for k in ("e2e_p50_ms", "e2e_p99_ms", "state_ik_p50_ms", "state_ik_p99_ms", "cmd_gap_p99_ms"):
            if base.get(k) and base2.get(k) and with_.get(k) is not None:
                ratios[k] = round(with_[k] / ((base[k] + base2[k]) / 2), 2)
        report["ratio_with_vs_without"] = ratios
        report["added_ms"] = {k: round(with_[k] - (base[k] + base2[k]) / 2, 3) for k in ratios}
        report["machine"]["loadavg_end"] = os.getloadavg()
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=15)
        shutil.rmtree(tmp, ignore_errors=True)
    text = json.dumps(report, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
