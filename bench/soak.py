"""Soak test of the whole system in sim (issue 16): `cobotguard launch` for a long run at 50 Hz with a scenario
player cycling goals and moving obstacles, watched over the bus and through /proc. Not part of `make test`.

    .venv/bin/python bench/soak.py --minutes 60 --json docs/soak.json

What it reports (one JSON object):
- ``memory_mb``: each service's resident memory (VmRSS from /proc, Linux) at the first sample after start-up
  and at the end, and the growth between them; ``memory_series_mb``: every sample (``--memory-period``), which
  tells a leak (growth to the end) from a high-water mark (growth that stops); ``restarts``: services whose
  process changed (the launcher restarts a service that exits);
- ``joint_command`` / ``joint_state``: stream rates and missed ticks (sequence gaps and arrival gaps over 1.5
  periods, as ``cobotguard bench-latency`` counts them); ``missed_tick_share`` over the run;
- ``limit_violations``: joint commands outside the joint limits, joint steps over the safety filter's cap
  (0.8 x the joint speed limit over the commands' own stamp interval, 1 % tolerance) and command-to-command TCP
  speed over 0.5 m/s (1 % tolerance), checked on every command the robot side receives;
- ``collisions``: the sim's body and tool collision counts (``sim/status``), and ``collision_log``: each new
  body or tool collision as the sim's status showed it (polled at ``--status-hz``): when, the obstacle set and how
  long it had run, the goal, the contact pairs, the obstacle and TCP positions, the latest critic and the active
  controllers over the second before;
- ``controllers``: commands per active controller (which shows whether the learned stack ran);
- ``cpu_share``: each service's CPU time over the run, in cores (1.0 = one core all the time; all its threads),
  and ``machine_busy_share``: the share of the machine's CPU time that was busy (``/proc/stat``).
The player sends a goal every ``--goal-period`` seconds (a fixed reachable cycle) and every
``--obstacle-period`` seconds a new obstacle set, in turn: a static box beside the goal cycle, a cylinder
crossing the workspace at 0.1 m/s at x = 0.65 (it sweeps into the wrist at the third goal: docs/benchmarks.md,
the one-hour soak), and one crossing through the goal cycle (``OBSTACLE_SETS``). The system runs
what `make demo` runs: with `models/perception.pt` and `models/policy.pt` present the learned stack, else the
nominal controller; ``--perception-model`` and ``--policy-model`` run the learned stack on other files (launch
then runs in a scratch folder whose ``models/`` links to them).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np
from cobotguard import priority
from cobotguard.bench.fuzz import rss_kb
from cobotguard.bench.latency import StreamStats
from cobotguard.bus import BusConfig, open_session, query_json
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.graph import by_name
from cobotguard.interface import messages as M
from cobotguard.launch import free_port
from cobotguard.robot.table import INDY7

GOALS = [[0.5, 0.25, 0.3], [0.45, -0.3, 0.25], [0.6, 0.0, 0.45], [0.4, 0.1, 0.2]]
OBSTACLE_SETS = [
    [{"shape": "box", "size": [0.1, 0.1, 0.3], "position": [0.75, 0.45, 0.15]}],
    [{"shape": "cylinder", "size": [0.05, 0.4], "position": [0.65, 0.8, 0.2], "velocity": [0.0, -0.1, 0.0]}],
    # through the goal cycle: Table II's crossing cylinder at half its speed, across x = 0.5 (the first goal lies
    # inside its path), so that the policy has to take the arm out of the way
    [{"shape": "cylinder", "size": [0.06, 0.35], "position": [0.5, 0.8, 0.175], "velocity": [0.0, -0.1, 0.0]}],
]
FILTER_SPEED_FRACTION = 0.8  # the safety filter's joint-speed cap (docs/control.md)
EE_SPEED_MAX_M_S = 0.5
TOLERANCE = 1.01


def stat_fields(pid: int) -> list[str]:
    """``/proc/<pid>/stat`` after the command name: field 3 (state) first."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, all its threads [s] (``/proc/<pid>/stat``)."""
    fields = stat_fields(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU time of the machine since boot [jiffies] (``/proc/stat``; idle and iowait not busy)."""
    v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    total = sum(v[:8])
    return total - v[3] - v[4], total


def service_processes(root_pid: int) -> dict[str, tuple[int, float]]:
    """{service: (pid, VmRSS MiB)} for the ``cobotguard <service>`` descendants of ``root_pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int(stat_fields(int(d.name))[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out: dict[str, tuple[int, float]] = {}
    todo = list(children.get(root_pid, []))
    while todo:
        pid = todo.pop()
        todo += children.get(pid, [])
        try:
            argv = (Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"))
            rss = rss_kb(pid) / 1024
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "cobotguard.cli" not in args:
            continue
        name = args[args.index("cobotguard.cli") + 1] if args.index("cobotguard.cli") + 1 < len(args) else "?"
        out[name] = (pid, round(rss, 1))
    return out


class CommandChecker:
    """Every joint command the robot side receives, against the last-stage limits."""

    def __init__(self):
        self.kin = ArmKinematics()
        self.lo, self.hi = np.asarray(INDY7.lower_rad), np.asarray(INDY7.upper_rad)
        self.vmax = np.asarray(INDY7.vmax_rad_s)
        self.prev: tuple[int, int, np.ndarray, np.ndarray] | None = None  # seq, stamp_ns, q, tcp
        self.counts = {"position": 0, "joint_speed": 0, "ee_speed": 0, "commands": 0}
        self.worst = {"joint_speed_ratio": 0.0, "ee_speed_m_s": 0.0}

    def add(self, cmd) -> None:
        q = np.asarray(cmd.q_rad, dtype=float)
        if q.shape != (6,):
            return
        self.counts["commands"] += 1
        if np.any(q < self.lo - 1e-9) or np.any(q > self.hi + 1e-9):
            self.counts["position"] += 1
        tcp = self.kin.tcp_position(q)
        seq, stamp = cmd.header.seq, cmd.header.stamp_ns
        if self.prev is not None and seq == self.prev[0] + 1 and stamp > self.prev[1]:
            dt = (stamp - self.prev[1]) / 1e9
            ratio = float(np.max(np.abs(q - self.prev[2]) / (FILTER_SPEED_FRACTION * self.vmax * max(dt, 0.02))))
            ee = float(np.linalg.norm(tcp - self.prev[3])) / max(dt, 0.02)
            self.worst["joint_speed_ratio"] = max(self.worst["joint_speed_ratio"], ratio)
            self.worst["ee_speed_m_s"] = max(self.worst["ee_speed_m_s"], ee)
            self.counts["joint_speed"] += ratio > TOLERANCE
            self.counts["ee_speed"] += ee > EE_SPEED_MAX_M_S * TOLERANCE
        self.prev = (seq, stamp, q, tcp)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--goal-period", type=float, default=4.0)
    ap.add_argument("--obstacle-period", type=float, default=30.0)
    ap.add_argument("--memory-period", type=float, default=60.0)
    ap.add_argument("--warmup", type=float, default=20.0, help="seconds after start before the first memory sample")
    ap.add_argument("--status-hz", type=float, default=5.0, help="sim/status polls for the collision log")
    ap.add_argument("--log-dir", type=Path, default=Path("runs/soak"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--perception-model", type=Path, default=None)
    ap.add_argument("--policy-model", type=Path, default=None)
    a = ap.parse_args()
    port = free_port()
    env = dict(os.environ, COBOTGUARD_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}", PYTHONUNBUFFERED="1")
    a.log_dir = a.log_dir.resolve()
    a.log_dir.mkdir(parents=True, exist_ok=True)
    cwd = None
    if a.perception_model or a.policy_model:
        if not (a.perception_model and a.policy_model):
            ap.error("--perception-model and --policy-model go together")
        cwd = Path(tempfile.mkdtemp(prefix="cobotguard-soak-"))
        (cwd / "models").mkdir()
        (cwd / "models" / "perception.pt").symlink_to(a.perception_model.resolve())
        (cwd / "models" / "policy.pt").symlink_to(a.policy_model.resolve())
    launch = subprocess.Popen([sys.executable, "-m", "cobotguard.cli", "launch", "--port", str(port), "--log-dir",
                               str(a.log_dir)], env=env, stdout=open(a.log_dir / "launch.log", "wb"),
                              stderr=subprocess.STDOUT, start_new_session=True, cwd=cwd)
    os.environ["COBOTGUARD_ZENOH_CONNECT"] = env["COBOTGUARD_ZENOH_CONNECT"]
    # the watcher stands where the robot does: at the arm side's priority (after the launch: not inherited by it)
    priority.apply("soak watcher", by_name("sim").nice)
    cfg = BusConfig.from_env()
    keys = cfg.keys
    js_stats, cmd_stats = StreamStats(0.02), StreamStats(0.02)
    checker = CommandChecker()
    controllers: dict[str, int] = {}
    lock = threading.Lock()
    report: dict = {}
    try:
        time.sleep(a.warmup)
        session = open_session(cfg)

        def on_cmd(s):
            c = M.decode(M.JointCommand, s.payload.to_bytes())
            with lock:
                cmd_stats.add(c.header.seq, time.monotonic())
                controllers[c.controller] = controllers.get(c.controller, 0) + 1
                checker.add(c)
                now = time.monotonic()
                recent.append((now, c.controller))
                while recent[0][0] < now - 1.0:
                    recent.popleft()

        def on_js(s):
            js = M.decode(M.JointState, s.payload.to_bytes())
            with lock:
                js_stats.add(js.header.seq, time.monotonic())

        def on_critic(s):
            c = M.decode(M.Critic, s.payload.to_bytes())
            with lock:
                critic[:] = [round(c.body, 3), round(c.tool, 3), bool(c.unknown)]

        critic: list = []
        recent: deque[tuple[float, str]] = deque()  # (arrival, controller) of the last second's commands
        collision_log: list[dict] = []
        subs = [session.declare_subscriber(keys.joint_command, on_cmd),
                session.declare_subscriber(keys.joint_state, on_js),
                session.declare_subscriber(keys.critic, on_critic)]
        seen = {"body": 0, "tool": 0}
        next_status = time.monotonic()
        start = service_processes(launch.pid)
        pids = {k: v[0] for k, v in start.items()}
        cpu0, busy0, t_cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}, machine_busy(), time.monotonic()
        restarts: set[str] = set()
        last = dict(start)
        series: list[dict] = []  # each memory sample: the minute and every service's VmRSS (MB)
        t0 = time.monotonic()
        t_end = t0 + 60 * a.minutes
        next_goal = next_obs = next_mem = t0
        i_goal = i_obs = 0
        while time.monotonic() < t_end and launch.poll() is None:
            now = time.monotonic()
            if now >= next_goal:
                session.put(keys.goal, json.dumps({"position": GOALS[i_goal % len(GOALS)]}))
                i_goal += 1
                next_goal += a.goal_period
            if now >= next_obs:
                session.put(keys.scenario, json.dumps({"obstacles": OBSTACLE_SETS[i_obs % len(OBSTACLE_SETS)]}))
                i_obs += 1
                next_obs += a.obstacle_period
            if now >= next_status:
                next_status += 1.0 / a.status_hz
                st = query_json(session, keys.sim_status, timeout_s=0.5) or {}
                counts = st.get("collisions") or {}
                for kind in ("body", "tool"):
                    n = counts.get(kind)
                    if n is not None and n > seen[kind]:
                        with lock:
                            active = dict(Counter(ctl for _, ctl in recent))
                            crit = list(critic)
                        collision_log.append({
                            "kind": kind, "new": n - seen[kind], "minute": round((now - t0) / 60, 3),
                            "obstacle_set": (i_obs - 1) % len(OBSTACLE_SETS),
                            "set_age_s": round(now - (next_obs - a.obstacle_period), 2),
                            "goal": GOALS[(i_goal - 1) % len(GOALS)],
                            "pairs": (st.get("contacts") or {}).get("last_body_pairs"), "tcp": st.get("tcp"),
                            "obstacles": [o.get("position") for o in st.get("obstacles", [])],
                            "critic": crit, "controllers_last_s": active})
                    if n is not None:
                        seen[kind] = n
            if now >= next_mem:
                cur = service_processes(launch.pid)
                for name, (pid, _) in cur.items():
                    if pids.get(name) not in (None, pid):
                        restarts.add(name)
                    pids[name] = pid
                last.update(cur)
                series.append({"minute": round((now - t0) / 60, 2), **{k: v[1] for k, v in cur.items()}})
                next_mem += a.memory_period
            time.sleep(0.05)
        wall = time.monotonic() - t_cpu0
        cpu_share = {}  # a restarted service's share counts from its restart, over the whole run (a lower bound)
        for k, p in pids.items():
            try:
                cpu_share[k] = round((cpu_seconds(p) - cpu0.get(k, 0.0) * (p == start[k][0])) / wall, 3)
            except (OSError, KeyError):
                cpu_share[k] = None
        busy1 = machine_busy()
        machine_share = round((busy1[0] - busy0[0]) / max(busy1[1] - busy0[1], 1), 3)
        sim = query_json(session, keys.sim_status) or {}
        status = query_json(session, keys.status) or {}
        for s in subs:
            s.undeclare()
        session.close()
        js, cmd = js_stats.summary(), cmd_stats.summary()
        missed = cmd.get("seq_missed", 0) + cmd.get("late_ticks", 0)
        report = {
            "minutes": round((time.monotonic() - t0) / 60, 2), "goals_sent": i_goal, "obstacle_sets_sent": i_obs,
            "memory_mb": {k: {"start": start[k][1], "end": last.get(k, (0, float("nan")))[1],
                              "growth": round(last.get(k, (0, float("nan")))[1] - start[k][1], 1)} for k in start},
            "memory_series_mb": series,
            "restarts": sorted(restarts), "joint_state": js, "joint_command": cmd,
            "cpu_share": cpu_share, "machine_busy_share": machine_share,
            "missed_tick_share": round(missed / max(cmd.get("n", 0), 1), 6),
            "limit_violations": checker.counts, "worst": checker.worst,
            "collisions": sim.get("collisions"), "collision_log": collision_log, "controllers": controllers,
            "ik_status": {k: status.get(k) for k in ("controller", "missed_ticks", "active") if k in status},
            "launch_exit": launch.poll(), "machine": {"cpus": os.cpu_count()},
            "priority": priority.enabled(),
            "models": None if cwd is None else {"perception": str(a.perception_model),
                                                 "policy": str(a.policy_model)},
        }
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGINT)
            try:
                launch.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(launch.pid, signal.SIGKILL)
    text = json.dumps(report, indent=1)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0 if report else 1


if __name__ == "__main__":
    sys.exit(main())
