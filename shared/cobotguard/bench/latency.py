"""Bus latency benchmark of the running system: per hop and end to end, from the message headers.

    cobotguard bench-latency [--launch] [--seconds 20] [--json out.json]

Measured on every JointCommand (the ik output) that a subscriber sees:
- ``state->ik``: ``cmd.stamp - cmd.origin_stamp`` (joint state published -> command published: bus
  transit to ik + ik compute);
- ``ik->robot``: receipt time here - ``cmd.stamp`` (command transit to a robot-side subscriber);
- ``end-to-end``: receipt time here - ``cmd.origin_stamp`` (sensor frame -> command at the robot).
Rates and missed ticks (sequence gaps and arrival gaps > 1.5 periods) for joint state and commands.
With the learned stack running (perception and policy), the chain from each depth frame (its stamp, the origin
stamp the latent and the policy target carry) to the robot: ``frame->received`` (the frame's own receipt here:
render or exposure, encoding and transit; the stamp is taken when the frame is captured), ``frame->latent`` and
``frame->target`` (first receipt here of a latent / target of that origin), ``frame->command`` (the first joint
command received after that target), ``received->command`` (the same from the frame's receipt: what the learned
stack and the ik add) and ``target->command`` (from the target to the command that carries it: the ik's tick
waits for the target of its own joint state, ``--policy-wait-s``, else the target waits for the next tick);
``state->target``: from a joint state's receipt here to the next policy target's (what perception and the policy
take from the state that ticks them), and the ik's own count of those waits (met / timed out).
Baseline in the same run: a raw Zenoh ping-pong through the same router with a payload of the same size,
so the report also gives our pipeline's one-way latency as a ratio of the bus's own one-way floor.
With ``--launch`` it starts router + sim + ik itself on a free port (and perception + policy with
``--perception-model`` and ``--policy-model``, the ik then ``--controller ours``), with a goal sequence that keeps
the arm moving; otherwise it attaches to a running system (``make demo``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from cobotguard import priority
from cobotguard.bus import BusConfig, Health, open_session, query_json, stream_publisher
from cobotguard.graph import by_name
from cobotguard.interface import messages as M
from cobotguard.launch import free_port, start_service, stop_services

# Goals sent every 2 s while measuring, so the arm keeps moving (all reachable, tool down).
GOALS = [[0.5, 0.25, 0.3], [0.45, -0.3, 0.25], [0.6, 0.0, 0.45]]


def _stats_ms(values_ns: list[int]) -> dict:
    if not values_ns:
        return {"n": 0}
    a = np.asarray(values_ns, dtype=float) / 1e6
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


class StreamStats:
    def __init__(self, period_s: float):
        self.period_s = period_s
        self.arrivals: list[float] = []
        self.seqs: list[int] = []

    def add(self, seq: int, t: float) -> None:
        self.arrivals.append(t)
        self.seqs.append(seq)

    def summary(self) -> dict:
        if len(self.arrivals) < 2:
            return {"n": len(self.arrivals)}
        t = np.asarray(self.arrivals)
        gaps = np.diff(t)
        seq = np.asarray(self.seqs)
        seq_missed = int(np.sum(np.clip(np.diff(seq) - 1, 0, None)))
        late = int(np.sum(gaps > 1.5 * self.period_s))
        return {"n": len(t), "rate_hz": round((len(t) - 1) / (t[-1] - t[0]), 2),
                "gap_p99_ms": round(float(np.percentile(gaps, 99)) * 1e3, 2),
                "gap_max_ms": round(float(gaps.max()) * 1e3, 2), "seq_missed": seq_missed, "late_ticks": late}


def wait_alive(cfg: BusConfig, names: tuple[str, ...], timeout_s: float) -> None:
    """Wait until every service in ``names`` holds its liveliness token (working); RuntimeError past the timeout."""
    session = open_session(cfg)
    health = Health(cfg.keys).attach(session)
    try:
        deadline = time.monotonic() + timeout_s
        while not all(health.snapshot().get(n) for n in names):
            if time.monotonic() > deadline:
                raise RuntimeError(f"not alive after {timeout_s:.0f} s: "
                                   f"{[n for n in names if not health.snapshot().get(n)]} (logs: runs/bench)")
            time.sleep(0.2)
    finally:
        session.close()


def ping_pong_baseline(cfg: BusConfig, payload_size: int, n: int = 500) -> dict:
    """Round trips of ``payload_size`` bytes between two peer sessions through the router; one-way = rtt/2."""
    a, b = open_session(cfg), open_session(cfg)
    ka, kb = f"{cfg.keys.prefix}/bench/ping", f"{cfg.keys.prefix}/bench/pong"
    pong_pub = stream_publisher(b, kb)
    b.declare_subscriber(ka, lambda s: pong_pub.put(s.payload.to_bytes()))
    got = threading.Event()
    a.declare_subscriber(kb, lambda s: got.set())
    ping_pub = stream_publisher(a, ka)
    time.sleep(0.5)
    payload = bytes(payload_size)
    rtts = []
    for i in range(n + 20):
        got.clear()
        t0 = time.perf_counter_ns()
        ping_pub.put(payload)
        if got.wait(1.0) and i >= 20:  # the first puts on a new publisher are slow: warm up
            rtts.append(time.perf_counter_ns() - t0)
        time.sleep(0.002)
    a.close()
    b.close()
    one_way = [r // 2 for r in rtts]
    return {"payload_bytes": payload_size, "round_trip_ms": _stats_ms(rtts), "one_way_ms": _stats_ms(one_way)}


def measure(cfg: BusConfig, seconds: float, goals: list[list[float]] | None) -> dict:
    session = open_session(cfg)
    keys = cfg.keys
    hop_ik, hop_robot, e2e = [], [], []
    js_stats, cmd_stats = StreamStats(0.02), StreamStats(0.02)
    depth_stats = StreamStats(1 / 15)
    controllers: dict[str, int] = {}
    cmd_size = [0]
    lock = threading.Lock()
    latent_at: dict[int, int] = {}  # frame origin -> first receipt here [ns] of a latent / target of that origin
    target_at: dict[int, int] = {}
    pending: list[int] = []  # origins whose target came and whose first command after it has not
    received_at: dict[int, int] = {}  # frame stamp -> its receipt here [ns]
    chain: dict[str, list[int]] = {"frame->received": [], "frame->latent": [], "frame->target": [],
                                   "frame->command": [], "received->command": [], "target->command": [],
                                   "state->target": []}
    last_js = [0]  # receipt here [ns] of the last joint state whose first policy target has not come

    def first(store: dict[int, int], key: str, s) -> int | None:
        now = time.time_ns()
        try:
            o = M.decode_stream(key, s.payload.to_bytes()).header.origin_stamp_ns
        except M.DecodeError:
            return None
        with lock:
            if not o or o in store:
                return None
            store[o] = now
        return o

    def on_latent(s):
        o = first(latent_at, "latent", s)
        if o is not None:
            chain["frame->latent"].append(latent_at[o] - o)

    def on_target(s):
        now = time.time_ns()
        with lock:
            t_js, last_js[0] = last_js[0], 0
        if t_js:
            chain["state->target"].append(now - t_js)
        o = first(target_at, "policy_target", s)
        if o is not None:
            chain["frame->target"].append(target_at[o] - o)
            with lock:
                pending.append(o)

    def on_cmd(s):
        now = time.time_ns()
        raw = s.payload.to_bytes()
        c = M.decode(M.JointCommand, raw)
        cmd_size[0] = len(raw)
        h = c.header
        cmd_stats.add(h.seq, time.monotonic())
        controllers[c.controller] = controllers.get(c.controller, 0) + 1
        if h.origin_stamp_ns and h.origin_stamp_ns != h.stamp_ns:
            hop_ik.append(h.stamp_ns - h.origin_stamp_ns)
            e2e.append(now - h.origin_stamp_ns)
        hop_robot.append(now - h.stamp_ns)
        with lock:
            done, pending[:] = list(pending), []
        for o in done:
            chain["frame->command"].append(now - o)
            chain["target->command"].append(now - target_at[o])
            if o in received_at:
                chain["received->command"].append(now - received_at[o])

    def on_js(s):
        js = M.decode(M.JointState, s.payload.to_bytes())
        js_stats.add(js.header.seq, time.monotonic())
        with lock:
            last_js[0] = time.time_ns()

    def on_depth(s):
        now = time.time_ns()
        f = M.decode(M.DepthFrame, s.payload.to_bytes())
        depth_stats.add(f.header.seq, time.monotonic())
        with lock:
            received_at[f.header.stamp_ns] = now
        chain["frame->received"].append(now - f.header.stamp_ns)

    subs = [session.declare_subscriber(keys.joint_command, on_cmd), session.declare_subscriber(keys.joint_state, on_js),
            session.declare_subscriber(keys.depth, on_depth), session.declare_subscriber(keys.latent, on_latent),
            session.declare_subscriber(keys.policy_target, on_target)]
    time.sleep(1.0)
    t_end = time.time() + seconds
    i = 0
    while time.time() < t_end:
        if goals:
            session.put(keys.goal, json.dumps({"position": goals[i % len(goals)]}))
            i += 1
        time.sleep(min(2.0, max(0.0, t_end - time.time())))
    for s in subs:
        s.undeclare()
    ik_status = query_json(session, keys.status, timeout_s=3.0) or {}
    session.close()
    return {
        "ik": {k: ik_status.get(k) for k in ("ticks", "missed_ticks", "policy_waits")},
        "seconds": seconds,
        "hops_ms": {"state->ik": _stats_ms(hop_ik), "ik->robot": _stats_ms(hop_robot), "end_to_end": _stats_ms(e2e)},
        "learned_chain_ms": {k: _stats_ms(v) for k, v in chain.items()},
        "joint_state": js_stats.summary(),
        "joint_command": cmd_stats.summary(),
        "depth": depth_stats.summary(),
        "controllers": controllers,
        "command_bytes": cmd_size[0],
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="cobotguard bench-latency", description=__doc__.splitlines()[0])
    ap.add_argument("--launch", action="store_true", help="start router + sim + ik on a free port first")
    ap.add_argument("--perception-model", type=Path, default=None,
                    help="with --launch: also start perception on this model (and --policy-model)")
    ap.add_argument("--policy-model", type=Path, default=None, help="with --launch: also start the policy on it")
    ap.add_argument("--ik-arg", action="append", default=[], metavar="ARG",
                    help="with --launch: one more argument of the ik (repeat), e.g. --ik-arg=--policy-wait-s=0 "
                         "for the ik that ticks at once on the last policy target (the baseline of its wait)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the report here")
    a = ap.parse_args(argv)
    if (a.perception_model is None) != (a.policy_model is None) or (a.perception_model and not a.launch):
        ap.error("--perception-model and --policy-model go together, with --launch")
    learned = a.perception_model is not None
    args = {"perception": ["--model", str(a.perception_model)],
            "policy": ["--model", str(a.policy_model), "--perception-model", str(a.perception_model)],
            "ik": ["--controller", "ours"]} if learned else {}
    args["ik"] = args.get("ik", []) + list(a.ik_arg)
    procs = []
    if a.launch:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        os.environ["COBOTGUARD_ZENOH_CONNECT"] = endpoint
        logs = Path("runs/bench")
        logs.mkdir(parents=True, exist_ok=True)
        for name in ("router", "sim", "ik") + (("perception", "policy") if learned else ()):
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            if name == "router":
                env["COBOTGUARD_ZENOH_LISTEN"] = endpoint
            procs.append(start_service(name, args.get(name, []), env, logs, log_mode="wb"))
            time.sleep(1.0 if name == "router" else 0.2)
        if learned:  # torch, Warp's kernels and the models load: wait for every token, then a moment more
            wait_alive(BusConfig.from_env(), ("sim", "ik", "perception", "policy"), 60.0)
        time.sleep(4.0 if not learned else 1.0)
        # the watcher stands where the robot does: at the arm side's priority (after the launch: not inherited)
        priority.apply("bench-latency watcher", by_name("sim").nice)
    cfg = BusConfig.from_env()
    try:
        report = measure(cfg, a.seconds, GOALS)
        report["baseline_ping_pong"] = ping_pong_baseline(cfg, max(report["command_bytes"], 64))
        base = report["baseline_ping_pong"]["one_way_ms"]
        e2e = report["hops_ms"]["end_to_end"]
        if base.get("n") and e2e.get("n"):
            report["ratio_end_to_end_vs_two_bus_hops_p50"] = round(e2e["p50"] / (2 * base["p50"]), 2)
        report["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0]}
        report["priority"] = priority.enabled()
        if learned:
            report["models"] = {"perception": str(a.perception_model), "policy": str(a.policy_model)}
        if a.ik_arg:
            report["ik_args"] = list(a.ik_arg)
    finally:
        stop_services(procs)
    text = json.dumps(report, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0
