"""Hostile input on every key of a live system, longer than ``make test`` does it (issue 15).

    .venv/bin/python bench/fuzz_bus.py [--per-key 1000] [--batch 250] [--seed 0] [--flood-seconds 10]
                                       [--camera] [--dashboard] [--json out.json]
                                       [--connect tcp/127.0.0.1:7447 --robot indy7]

Starts router + sim + ik + recorder (recording everything; ``--dashboard`` adds the dashboard on a free port)
on a free loopback port, or with ``--connect`` fuzzes a system that runs already (``make docker-up``: its router
is published on the host), with the keys of ``--robot``; brings the arm to rest at a goal, then:

1. fuzz: for every key, ``--per-key`` payloads drawn by the ``hypothesis`` strategies of
   :mod:`cobotguard.bench.fuzz` in batches of ``--batch``, each batch followed by the checks of
   :meth:`~cobotguard.bench.fuzz.Watch.check` (services alive and ticking, ik's command worker and the sim
   answering a probe, the arm still within 1e-4 rad, no limit exceeded); a normal goal reached at the end;
2. floods, each ``--flood-seconds`` long, with ik's ``status`` polled every 0.5 s: a quiet baseline, then 2000
   goals in one second, then 500 Hz of garbage on every stream key together, three rounds; RSS of every
   service after each round.

Prints the inputs tried per key (sent = rejected by the key's parser; valid = accepted locally, so not sent:
they would move the arm by design), the failures, ik's tick rate and missed ticks quiet vs under flood (ratio
against the baseline of the same run), the joint command gaps, and RSS per round; ``--json`` writes the same.
With ``--connect`` the services are watched through their liveliness tokens only (no pids: no process check, no
RSS, no logs to scan; ``tests/test_docker_e2e.py`` adds the containers' restart counts).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from cobotguard.bench.fuzz import (
    ALL_KEYS,
    Counts,
    TickMonitor,
    Watch,
    flood_goals,
    flood_pools,
    flood_streams,
    rss_kb,
)
from cobotguard.bus import BusConfig, open_session
from cobotguard.interface.keys import DEFAULT_ROBOT
from cobotguard.launch import _wait_port, free_port, start_service

HOME_GOAL = (0.45, 0.0, 0.35)


def _start(cfg_port: int, args: argparse.Namespace, logs: Path) -> dict:
    endpoint = f"tcp/127.0.0.1:{cfg_port}"
    env = dict(os.environ, COBOTGUARD_ZENOH_CONNECT=endpoint, COBOTGUARD_ZENOH_LISTEN="tcp/127.0.0.1:0",
               COBOTGUARD_ROBOT=args.robot, PYTHONUNBUFFERED="1")
    procs = {"router": start_service("router", [], dict(env, COBOTGUARD_ZENOH_LISTEN=endpoint), logs, "wb")}
    if not _wait_port("127.0.0.1", cfg_port, 20.0):
        raise SystemExit("router did not come up")
    procs["sim"] = start_service("sim", [] if args.camera else ["--no-camera"], env, logs, "wb")
    procs["ik"] = start_service("ik", [], env, logs, "wb")
    procs["recorder"] = start_service("recorder", ["--autostart", "--recorder.out-dir", str(logs / "rec")], env,
                                      logs, "wb")
    if args.dashboard:
        procs["dashboard"] = start_service("dashboard", ["--port", str(free_port())], env, logs, "wb")
    return procs


def _wait_alive(watch: Watch, names, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not [f for f in watch.alive() if "token" in f]:
            return
        time.sleep(0.5)
    raise SystemExit(f"services not alive: {watch.alive()}")


def fuzz_all(watch: Watch, per_key: int, batch: int, seed: int) -> dict:
    counts, failures, t0 = Counts(), [], time.monotonic()
    rounds = max(1, per_key // batch)
    for r in range(rounds):
        for attr in ALL_KEYS:
            watch.fuzz([attr], n=batch, seed=seed + r, counts=counts)
            bad, figures = watch.check()
            failures += [f"{attr} (round {r}): {f}" for f in bad]
            print(f"  {attr:16s} round {r}: sent {counts.sent[attr]:6d} valid {counts.valid_skipped[attr]:5d} "
                  f"dq {figures.get('dq_rad', 0):.1e} ik {figures['ik_ticks_per_s']:.0f}/s {bad or 'ok'}", flush=True)
    err_mm = 1e3 * watch.reach(HOME_GOAL)
    watch.settle()
    return {"sent": counts.sent, "valid_not_sent": counts.valid_skipped, "total_sent": sum(counts.sent.values()),
            "failures": failures, "final_goal_error_mm": round(err_mm, 3), "seconds": round(time.monotonic() - t0)}


def _rss(watch: Watch) -> dict[str, int]:
    return {n: rss_kb(p) for n, p in watch.procs.items() if isinstance(p, int)}  # local processes only


def floods(watch: Watch, seconds: float, seed: int, rounds: int = 3) -> dict:
    out: dict = {"rss_kb": [_rss(watch)]}
    t0 = time.monotonic()
    with TickMonitor(watch) as mon:
        time.sleep(seconds)
    out["quiet"] = dict(mon.summary(), commands=watch.loop_stats(t0, time.monotonic()))
    t0 = time.monotonic()
    with TickMonitor(watch) as mon:
        goals = flood_goals(watch, 2000, 1.0)
        time.sleep(max(0.0, seconds - 1.0))
    out["goals_2000_in_1s"] = dict(mon.summary(), flood=goals, commands=watch.loop_stats(t0, time.monotonic()))
    watch.reach(HOME_GOAL)
    flood_pools(200, seed)  # drawn before the clock starts
    out["streams_500hz"] = []
    for r in range(rounds):
        t0 = time.monotonic()
        with TickMonitor(watch) as mon:
            flood = flood_streams(watch, hz=500, seconds=seconds, seed=seed, per_key=200)
        out["streams_500hz"].append(dict(mon.summary(), flood=flood, commands=watch.loop_stats(t0, time.monotonic())))
        out["rss_kb"].append(_rss(watch))
        print(f"  flood round {r}: {out['streams_500hz'][-1]}", flush=True)
    out["final_goal_error_mm"] = round(1e3 * watch.reach(HOME_GOAL), 3)
    q, f = out["quiet"], out["streams_500hz"]
    out["ratio_flood_vs_quiet_tick_rate"] = [round(x["tick_rate_hz"] / q["tick_rate_hz"], 3) for x in f]
    out["rss_growth_kb_after_first_round"] = {n: out["rss_kb"][-1][n] - out["rss_kb"][1][n] for n in out["rss_kb"][0]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-key", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--flood-seconds", type=float, default=10.0)
    ap.add_argument("--camera", action="store_true", help="the sim renders and publishes depth (costs ~0.4 core)")
    ap.add_argument("--dashboard", action="store_true")
    ap.add_argument("--no-fuzz", action="store_true", help="floods only")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--connect", help="router endpoint of a running system to fuzz instead of starting one")
    ap.add_argument("--robot", default=os.environ.get("COBOTGUARD_ROBOT", DEFAULT_ROBOT), help="key prefix chunk")
    ap.add_argument("--services", nargs="+", default=["router", "sim", "ik", "dashboard", "recorder"],
                    help="with --connect: the services that must stay alive")
    args = ap.parse_args(argv)
    logs = Path(tempfile.mkdtemp(prefix="cobotguard-fuzz-"))
    if args.connect:
        procs: dict = {}
        cfg = BusConfig(robot=args.robot, connect=(args.connect,), listen=())
        session = open_session(cfg, mode="client")
    else:
        port = free_port()
        procs = _start(port, args, logs)
        cfg = BusConfig(robot=args.robot, connect=(f"tcp/127.0.0.1:{port}",))
        session = open_session(cfg)
    watched = {n: p.pid for n, p in procs.items()} or {n: (lambda: None) for n in args.services}
    try:
        watch = Watch(session, cfg.keys, watched)
        _wait_alive(watch, procs)
        time.sleep(1.0)
        watch.reach(HOME_GOAL)
        watch.settle()
        report: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "logs": str(logs)}
        if not args.no_fuzz:
            print("fuzz:", flush=True)
            report["fuzz"] = fuzz_all(watch, args.per_key, args.batch, args.seed)
        print("floods:", flush=True)
        report["floods"] = floods(watch, args.flood_seconds, args.seed)
        report["tracebacks_in_logs"] = {n: (logs / f"{n}.log").read_text(errors="replace").count("Traceback")
                                        for n in procs}  # none with --connect: read the system's own logs
        report["exit_codes"] = {n: p.poll() for n, p in procs.items()}
        watch.close()
    finally:
        session.close()
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            p.wait(timeout=10)
    print(json.dumps(report, indent=1, default=str))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=str))
    fuzz_failures = report.get("fuzz", {}).get("failures", [])
    return 1 if fuzz_failures or any(report["tracebacks_in_logs"].values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
