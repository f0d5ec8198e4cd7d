"""Hostile input on every key of a running system, over the bus (issue 15): payloads, batches, checks, floods.

Used by ``tests/test_fuzz_bus.py`` (seeded, bounded, in ``make test``) and ``bench/fuzz_bus.py`` (longer).

Payloads come from ``hypothesis`` strategies (it is a dev dependency: import this module only where it is
installed), per key: structured ones (the key's JSON object or protobuf message with hostile field values:
wrong types and lengths, NaN/Inf, 1e900 written out, unknown fields, counts over the limits) and raw ones (random
bytes, invalid UTF-8, deep nesting, payloads one byte over the key's size limit, mutated valid messages).

What is sent: a payload that the key's own parser (the same code the services run) *accepts* is valid input,
and valid input on these keys moves the arm or changes the state by design (a goal, a joint state, a
scenario...): it is counted as ``valid`` and not sent, except on keys where valid input cannot move the arm
(``stop`` holds, ``events``, the queries, the perception streams nobody acts on yet). So every sent payload
must be rejected, reported, and harmless, which is what :meth:`Watch.check` verifies after each batch:
every service alive (liveliness and process) and its loop ticking (ik ``ticks``, sim ``time_s``), ik's
command worker and the sim's scenario handling still answering (a probe each gets its rejection back), the
arm where it was (sim ``q`` within 1e-4 rad), and no limit exceeded (obstacles, replies' sizes).
"""

from __future__ import annotations

import functools
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hseed
from hypothesis import strategies as st

from cobotguard.bus import command_publisher
from cobotguard.interface import messages as M
from cobotguard.interface.commands import (
    CommandError,
    parse_command_state,
    parse_event,
    parse_goal,
    parse_mode,
    parse_tool,
)
from cobotguard.interface.keys import PAYLOAD_MAX_BYTES, SCENARIO_MAX_OBSTACLES, VOXEL_DIMS, Keys
from cobotguard.interface.payload import load_json
from cobotguard.record.control import parse_start
from cobotguard.scenario import ScenarioError, load_scenario, parse_scenario_payload

JSON_KEYS = ("goal", "mode", "tool", "stop", "scenario", "command_state", "events")
STREAM_KEYS = ("joint_state", "joint_command", "policy_target", "critic", "depth", "voxels", "occupancy", "latent")
QUERY_KEYS = ("status", "sim_status", "recorder_start", "recorder_status")
ALL_KEYS = JSON_KEYS + STREAM_KEYS + QUERY_KEYS

# Keys on which valid input changes what the robot does or the system state: only rejected payloads are sent.
_STREAM_CLASS = {"joint_state": M.JointState, "joint_command": M.JointCommand, "policy_target": M.PolicyTarget,
                 "critic": M.Critic, "depth": M.DepthFrame, "voxels": M.VoxelGrid, "occupancy": M.VoxelGrid,
                 "latent": M.Latent}


def _rejects(parse: Callable, error: type[Exception]) -> Callable[[bytes], bool]:
    def rejected(payload: bytes) -> bool:
        try:
            parse(payload)
        except error:
            return True
        return False

    return rejected


REJECTED: dict[str, Callable[[bytes], bool]] = {
    "goal": _rejects(parse_goal, CommandError),
    "mode": _rejects(parse_mode, CommandError),
    "tool": _rejects(parse_tool, CommandError),
    "scenario": _rejects(parse_scenario_payload, ScenarioError),
    "command_state": _rejects(parse_command_state, CommandError),
    "recorder_start": _rejects(lambda p: parse_start(p, "cobotguard/**"), CommandError),
    **{attr: _rejects(lambda p, a=attr: M.decode_stream(a, p), M.DecodeError)
       for attr in ("joint_state", "joint_command", "policy_target", "critic")},
}


# ---------------------------------------------------------------- strategies
def _floats() -> st.SearchStrategy:
    return st.one_of(st.floats(-2.0, 2.0), st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324]))


_HOSTILE_NUMBER = "1" + "0" * 900  # parses as an int; math.isfinite would raise OverflowError
_scalars = st.one_of(st.none(), st.booleans(), st.integers(), _floats(), st.text(max_size=12),
                     st.just(_HOSTILE_NUMBER))
json_values = st.recursive(_scalars, lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=8), c,
                                                                                            max_size=5),
                           max_leaves=12)
_vec = st.one_of(st.lists(st.one_of(_floats(), _scalars), min_size=0, max_size=7), json_values)


def _dumps(obj) -> bytes:
    s = json.dumps(obj, allow_nan=True)  # NaN / Infinity literals are hostile input too
    return s.replace(f'"{_HOSTILE_NUMBER}"', _HOSTILE_NUMBER).encode()


def _raw(attr: str) -> st.SearchStrategy[bytes]:
    """Attacks that need no structure: random bytes, bad UTF-8, deep nesting, one byte over the limit."""
    limit = PAYLOAD_MAX_BYTES[attr]
    return st.one_of(
        st.binary(max_size=256),
        st.integers(1, 30000).map(lambda n: b"[" * n + b"]" * n),
        st.integers(1, 5000).map(lambda n: b'{"a":' * n + b"1" + b"}" * n),
        st.sampled_from([b"", b"\xff\xfe\xfd", b"\xc3\x28", b"NaN", b"Infinity", b"null", b"[]", b'"x"', b"1e999",
                         b"1" * 5000]),
        st.integers(1, 64).map(lambda extra: b" " * (limit - 1) + b"{}" + b" " * extra),
    )


def _json_structured(attr: str) -> st.SearchStrategy:
    obj = st.dictionaries(st.text(max_size=8), json_values, max_size=3)  # unknown fields
    if attr == "goal":
        base = st.fixed_dictionaries({"position": _vec}, optional={"rpy": _vec, "extra": json_values})
    elif attr == "mode":
        base = st.fixed_dictionaries({"mode": st.one_of(st.sampled_from(["Engage", "engage ", "warp", ""]),
                                                        json_values)})
    elif attr == "tool":
        base = st.fixed_dictionaries({"size": _vec}, optional={"offset": _vec, "mass": json_values})
    elif attr == "stop":
        base = json_values
    elif attr == "scenario":
        valid = load_scenario("clutter").to_dict()
        ob = st.fixed_dictionaries({"shape": st.one_of(st.sampled_from(["box", "cylinder", "sphere"]), json_values),
                                    "size": _vec, "position": _vec}, optional={"velocity": _vec, "yaw": _scalars})
        far = {"shape": "box", "size": [0.1, 0.1, 0.1], "position": [2.5, 2.5, 0.05]}
        base = st.one_of(
            st.fixed_dictionaries({"obstacles": st.one_of(st.lists(ob, max_size=4), json_values)}),
            st.integers(SCENARIO_MAX_OBSTACLES + 1, 400).map(lambda n: {"obstacles": [far] * n}),
            st.tuples(st.sampled_from(sorted(valid)), json_values).map(lambda kv: {**valid, kv[0]: kv[1]}),
            st.integers(257, 2000).map(lambda n: {**valid, "goal_path": {"waypoints": [[0.5, 0.0, 0.3]] * n}}),
        )
    elif attr == "command_state":
        base = st.fixed_dictionaries({}, optional={"goal": json_values, "mode": json_values, "tool": json_values,
                                                   "stopped": json_values})
    elif attr == "events":
        base = st.fixed_dictionaries({"level": st.one_of(st.sampled_from(["error", "warn", "info"]), json_values)},
                                     optional={"service": json_values, "message": json_values, "kind": json_values})
    else:  # queries' payloads
        base = st.one_of(obj, st.fixed_dictionaries({}, optional={"key_expr": json_values, "name": json_values,
                                                                  "max_bytes": json_values}))
    return st.one_of(base, json_values, obj).map(_dumps)


def _message(cls, fields: dict) -> bytes:
    m = cls()
    for name, value in fields.items():
        f = getattr(m, name)
        if isinstance(value, list):
            f.extend(value)
        else:
            setattr(m, name, value)
    return m.SerializeToString()


def _stream_structured(attr: str) -> st.SearchStrategy[bytes]:
    """The key's message with hostile field values (lengths around the valid one, NaN/Inf, huge dims...)."""
    cls = _STREAM_CLASS[attr]
    name = cls.DESCRIPTOR.name
    n = st.sampled_from([0, 1, 5, 6, 7, 64])
    vals = n.flatmap(lambda k: st.lists(_floats(), min_size=k, max_size=k))
    u32 = st.one_of(st.integers(0, 4), st.sampled_from([12, 20, 240, 424, 720, 1280, 1281, 2**31, 2**32 - 1]))
    by_type = {"double": _floats(), "float": st.floats(width=32, allow_nan=True), "uint32": u32,
               "uint64": st.integers(0, 2**64 - 1), "int64": st.integers(-(2**63), 2**63 - 1),
               "string": st.text(max_size=16), "bytes": st.binary(max_size=512), "bool": st.booleans()}
    parts = {}
    for fname, ftype, repeated in M.SCHEMAS[name]:
        if ftype == "Header":
            continue
        if fname == "dims":
            parts[fname] = st.one_of(st.just(list(VOXEL_DIMS)), st.lists(u32, max_size=4))
        elif fname == "values":  # Latent: around the limit too
            parts[fname] = st.sampled_from([0, 3, 1024, 1025]).map(lambda k: [float("nan")] + [0.5] * (k - 1)
                                                                    if k % 2 else [0.5] * k)
        elif repeated:
            parts[fname] = vals
        else:
            parts[fname] = by_type[ftype]
    msg = st.fixed_dictionaries({}, optional=parts).map(lambda d: _message(cls, d))
    mutated = st.tuples(msg, st.integers(0, 64), st.binary(min_size=1, max_size=8)).map(
        lambda t: t[0][: len(t[0]) - t[1]] + t[2])  # truncated, then garbage
    return st.one_of(msg, mutated)


def strategy(attr: str) -> st.SearchStrategy[bytes]:
    """Payloads for key ``attr`` (half structured, half raw)."""
    structured = _stream_structured(attr) if attr in STREAM_KEYS else _json_structured(attr)
    return st.one_of(structured, _raw(attr))


@functools.lru_cache(maxsize=64)
def draw(attr: str, n: int, seed: int) -> tuple[list[bytes], int]:
    """Up to ``n`` payloads for ``attr`` that its parser rejects, and how many valid ones were drawn. The same
    (attr, n, seed) draws the same payloads (cached: batches and floods share them)."""
    sent: list[bytes] = []
    valid = [0]
    rejected = REJECTED.get(attr, lambda p: True)

    @settings(max_examples=n, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @hseed(seed * 1000 + ALL_KEYS.index(attr))
    @given(strategy(attr))
    def collect(payload: bytes) -> None:
        if rejected(payload):
            sent.append(payload)
        else:
            valid[0] += 1

    collect()
    return sent, valid[0]


# ---------------------------------------------------------------- the system under fuzz
def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux ``/proc/<pid>/stat`` fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kb(pid: int) -> int:
    """Resident set size of a process [kB] (Linux ``/proc/<pid>/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@dataclass
class Counts:
    sent: dict[str, int] = field(default_factory=dict)
    valid_skipped: dict[str, int] = field(default_factory=dict)

    def add(self, attr: str, sent: int, valid: int) -> None:
        self.sent[attr] = self.sent.get(attr, 0) + sent
        self.valid_skipped[attr] = self.valid_skipped.get(attr, 0) + valid


class Watch:
    """A client of the system under fuzz: sends payloads, and checks after each batch that nothing broke.

    ``session`` may be connected to any router and ``keys`` carry any robot prefix (the compose stack's, from
    the host: ``tests/test_docker_e2e.py``). ``procs``: service name -> its process, whose liveliness token must
    stay and which must live: a pid on this host, or a callable that returns why the process is not the one
    that was watched (gone, restarted), or None while it is (a container, through ``docker inspect``)."""

    def __init__(self, session, keys: Keys, procs: dict[str, int | Callable[[], str | None]]):
        self.session, self.keys, self.procs = session, keys, procs
        self.events: list[dict] = []
        self._lock = threading.Lock()
        self._cmds: list[tuple[float, int]] = []  # ik's joint commands (arrival, seq): the loop rate
        # reliable (BLOCK) publishers: what is counted as sent reached the router
        self.pubs = {attr: command_publisher(session, getattr(keys, attr)) for attr in JSON_KEYS + STREAM_KEYS}
        self.subs = [session.declare_subscriber(keys.events, self._on_event),
                     session.declare_subscriber(keys.joint_command, self._on_cmd)]
        self.q_ref: np.ndarray | None = None
        self.probes = 0

    def _on_event(self, sample) -> None:
        try:
            ev = parse_event(sample.payload.to_bytes())
        except CommandError:  # our own fuzz on ``events`` arrives here too
            return
        if isinstance(ev, dict) and isinstance(ev.get("service"), str) and ev.get("service") in self.procs:
            with self._lock:
                self.events.append(ev)

    def _on_cmd(self, sample) -> None:
        try:  # the fuzz publishes garbage on this key too: only ik's valid commands count
            seq = M.decode_stream("joint_command", sample.payload.to_bytes()).header.seq
        except M.DecodeError:
            return
        with self._lock:
            self._cmds.append((time.monotonic(), seq))

    def close(self) -> None:
        """Undeclare what this watch declared (the session may go on: the docker e2e's client does)."""
        for s in self.subs:
            s.undeclare()
        for p in self.pubs.values():
            p.undeclare()

    # ------------------------------------------------------------ queries
    def query(self, attr: str, payload: bytes | None = None, timeout_s: float = 2.0) -> tuple[dict | None, int]:
        """(JSON reply or None, reply size in bytes) of queryable ``attr``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for r in self.session.get(getattr(self.keys, attr), payload=payload, timeout=timeout_s):
                if r.ok is not None:
                    raw = r.ok.payload.to_bytes()
                    try:  # a reply over its key's limit counts as no answer (and within_limits says so)
                        return load_json(raw, attr, ValueError), len(raw)
                    except ValueError:
                        return None, len(raw)
            time.sleep(0.05)
        return None, 0

    def status(self) -> dict:
        st_, _ = self.query("status")
        if st_ is None:
            raise AssertionError("ik does not answer status")
        return st_

    def sim_status(self) -> dict:
        st_, _ = self.query("sim_status")
        if st_ is None:
            raise AssertionError("the sim does not answer sim/status")
        return st_

    # ------------------------------------------------------------ sending
    def send(self, attr: str, payloads: list[bytes], rate_hz: float) -> None:
        period = 1.0 / rate_hz
        t_next = time.monotonic()
        for p in payloads:
            if attr in QUERY_KEYS:
                for _ in self.session.get(getattr(self.keys, attr), payload=p, timeout=1.0):
                    pass
            else:
                self.pubs[attr].put(p)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))

    def fuzz(self, attrs, n: int, seed: int, counts: Counts, rate_hz: float = 400.0) -> None:
        for attr in attrs:
            payloads, valid = draw(attr, n, seed)
            self.send(attr, payloads, rate_hz)
            counts.add(attr, len(payloads), valid)

    # ------------------------------------------------------------ checks
    def settle(self, tol_rad: float = 1e-5, window_s: float = 0.3, timeout_s: float = 20.0) -> np.ndarray:
        """Wait until the sim's arm is at rest; keep that q as the reference of 'the arm did not move'."""
        deadline = time.monotonic() + timeout_s
        q0 = np.asarray(self.sim_status()["q"])
        while time.monotonic() < deadline:
            time.sleep(window_s)
            q1 = np.asarray(self.sim_status()["q"])
            if np.abs(q1 - q0).max() < tol_rad:
                self.q_ref = q1
                return q1
            q0 = q1
        raise AssertionError("the arm did not come to rest")

    def reach(self, position, tol_m: float = 1e-3, timeout_s: float = 20.0) -> float:
        """Send a normal goal and wait until the sim's TCP is within ``tol_m``; the final error [m]."""
        self.pubs["goal"].put(json.dumps({"position": list(position)}))
        deadline = time.monotonic() + timeout_s
        err = float("inf")
        while time.monotonic() < deadline:
            err = float(np.linalg.norm(np.asarray(self.sim_status()["tcp"]) - np.asarray(position)))
            if err < tol_m:
                return err
            time.sleep(0.1)
        raise AssertionError(f"goal {position} not reached: {err * 1e3:.1f} mm off after {timeout_s} s")

    def _wait_event(self, pred, timeout_s: float) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                for ev in reversed(self.events):
                    if pred(ev):
                        return ev
            time.sleep(0.05)
        return None

    def probe(self) -> list[str]:
        """ik's command worker and the sim's scenario handling each answer a fresh bad input with its error."""
        self.probes += 1
        x = 9.0 + self.probes / 1000.0
        shape = f"probe{self.probes}"
        time.sleep(1.1)  # let the events budget window of the batch close
        self.pubs["goal"].put(json.dumps({"position": [x, 0.0, 0.3]}))
        self.pubs["scenario"].put(json.dumps({"obstacles": [{"shape": shape, "size": [0.1], "position": [0, 0, 0]}]}))
        out = []
        if self._wait_event(lambda e: e.get("service") == "ik" and f"x={x:.3f}" in str(e.get("message")), 5.0) is None:
            out.append(f"ik did not reject the probe goal x={x:.3f}: its command worker is deaf")
        if self._wait_event(lambda e: e.get("service") == "sim" and shape in str(e.get("message")), 5.0) is None:
            out.append(f"the sim did not reject the probe scenario {shape}")
        return out

    def alive(self, timeout_s: float = 5.0) -> list[str]:
        # One liveliness get on a loaded machine may come back before every token's reply: ask until all are
        # seen or the time is up (a dead service, or one whose stalled loop dropped its token, stays missing).
        got: set[str] = set()
        deadline = time.monotonic() + timeout_s
        while not set(self.procs) <= got and time.monotonic() < deadline:
            got |= {str(r.ok.key_expr).rsplit("/", 1)[-1]
                    for r in self.session.liveliness().get(self.keys.alive_all, timeout=1.0) if r.ok is not None}
        out = [f"{name}: no liveliness token" for name in self.procs if name not in got]
        for name, proc in self.procs.items():
            if callable(proc):
                if (why := proc()) is not None:
                    out.append(f"{name}: {why}")
            elif not Path(f"/proc/{proc}").exists():
                out.append(f"{name}: process {proc} is gone")
        return out

    def ticking(self, window_s: float = 1.0) -> tuple[list[str], dict]:
        a, sa = self.status(), self.sim_status()
        time.sleep(window_s)
        b, sb = self.status(), self.sim_status()
        rate = (b["ticks"] - a["ticks"]) / window_s
        sim_rate = (sb["time_s"] - sa["time_s"]) / window_s
        out = []
        if rate < 0.5 * 50:
            out.append(f"ik loop at {rate:.1f} ticks/s")
        if sim_rate < 0.5:
            out.append(f"sim time advances at {sim_rate:.2f} s/s")
        return out, {"ik_ticks_per_s": rate, "sim_time_per_s": sim_rate, "missed_ticks": b["missed_ticks"]}

    def within_limits(self) -> list[str]:
        out = []
        sim, n_sim = self.query("sim_status")
        ik, n_ik = self.query("status")
        for attr, n in (("sim_status", n_sim), ("status", n_ik)):
            if n > PAYLOAD_MAX_BYTES[attr]:
                out.append(f"{attr} reply of {n} bytes over its limit")
        if sim is not None and len(sim.get("obstacles", [])) > SCENARIO_MAX_OBSTACLES:
            out.append(f"sim holds {len(sim['obstacles'])} obstacles")
        if ik is not None:  # ik holds nothing its own parsers would refuse
            try:
                parse_tool(json.dumps(ik["tool"]))
                if ik.get("goal") is not None:
                    parse_goal(json.dumps(ik["goal"]))
            except CommandError as exc:
                out.append(f"ik holds {exc}")
        return out

    def check(self) -> tuple[list[str], dict]:
        """Everything a batch must leave intact; (failures, figures)."""
        failures = self.alive()
        failures += self.probe()
        tick_fail, figures = self.ticking()
        failures += tick_fail + self.within_limits()
        if self.q_ref is not None:
            q = np.asarray(self.sim_status()["q"])
            dq = float(np.abs(q - self.q_ref).max())
            figures["dq_rad"] = dq
            if dq > 1e-4:
                failures.append(f"the arm moved {dq:.2e} rad")
        return failures, figures

    def loop_stats(self, t0: float, t1: float) -> dict:
        """ik's joint commands between monotonic ``t0`` and ``t1``: rate, gaps, late ticks (> 1.5 periods)."""
        with self._lock:
            t = np.array([a for a, _ in self._cmds if t0 <= a <= t1])
        if len(t) < 2:
            return {"n": int(len(t))}
        gaps = np.diff(t)
        return {"n": int(len(t)), "rate_hz": round((len(t) - 1) / (t[-1] - t[0]), 2),
                "gap_p50_ms": round(float(np.percentile(gaps, 50)) * 1e3, 2),
                "gap_p99_ms": round(float(np.percentile(gaps, 99)) * 1e3, 2),
                "gap_max_ms": round(float(gaps.max()) * 1e3, 2), "late_ticks": int(np.sum(gaps > 0.03))}


class TickMonitor:
    """Polls ik's ``status`` every ``period_s`` in its own session-side thread: ticks and missed ticks per window."""

    def __init__(self, watch: Watch, period_s: float = 0.5):
        self.watch, self.period_s = watch, period_s
        self.samples: list[tuple[float, int, int]] = []  # (monotonic, ticks, missed_ticks)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tick-monitor", daemon=True)

    def __enter__(self) -> TickMonitor:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            st_, _ = self.watch.query("status", timeout_s=1.0)
            if st_ is not None:
                self.samples.append((time.monotonic(), int(st_["ticks"]), int(st_["missed_ticks"])))
            self._stop.wait(self.period_s)

    def summary(self) -> dict:
        """ik tick rate (mean, and the slowest window), missed ticks, over the monitored time."""
        if len(self.samples) < 2:
            return {"windows": 0}
        a = np.asarray(self.samples, dtype=float)
        dt, dticks, dmissed = np.diff(a[:, 0]), np.diff(a[:, 1]), np.diff(a[:, 2])
        rate = dticks / dt
        return {"seconds": round(float(a[-1, 0] - a[0, 0]), 2), "windows": int(len(dt)),
                "ticks": int(a[-1, 1] - a[0, 1]), "tick_rate_hz": round(float(dticks.sum() / dt.sum()), 2),
                "tick_rate_min_window_hz": round(float(rate.min()), 2), "missed_ticks": int(a[-1, 2] - a[0, 2]),
                "missed_max_window": int(dmissed.max())}


# ---------------------------------------------------------------- floods
def flood_goals(watch: Watch, n: int = 2000, seconds: float = 1.0) -> dict:
    """``n`` valid, reachable goals in ``seconds`` on ``cmd/goal`` (a client gone mad)."""
    goals = [[0.5, 0.2, 0.3], [0.45, -0.2, 0.35], [0.55, 0.0, 0.25]]
    t0 = time.monotonic()
    for i in range(n):
        watch.pubs["goal"].put(json.dumps({"position": goals[i % len(goals)]}))
        time.sleep(max(0.0, t0 + (i + 1) * seconds / n - time.monotonic()))
    return {"goals": n, "seconds": round(time.monotonic() - t0, 3)}


def flood_pools(per_key: int, seed: int) -> dict[str, tuple[list[bytes], list[bytes]]]:
    """Per flooded key: (rejected payloads <= 4 KiB, larger ones); drawn once (``draw`` caches)."""
    pools = {}
    for attr in STREAM_KEYS + ("command_state",):
        payloads, _ = draw(attr, per_key, seed)
        pools[attr] = ([p for p in payloads if len(p) <= 4096] or [b"\x01"], [p for p in payloads if len(p) > 4096])
    return pools


def flood_streams(watch: Watch, hz: float, seconds: float, seed: int, per_key: int = 200) -> dict:
    """Garbage at ``hz`` on every stream key together for ``seconds`` (pools of rejected payloads, cycled;
    at most one payload over the size limit per key and second, so the flood measures the services and not
    the copying of megabytes)."""
    pools = flood_pools(per_key, seed)
    period = 1.0 / hz
    sent = dict.fromkeys(pools, 0)
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        big_now = k % int(hz) == 0
        for attr, (small, big) in pools.items():
            p = big[k % len(big)] if big_now and big else small[k % len(small)]
            watch.pubs[attr].put(p)
            sent[attr] += 1
        k += 1
        time.sleep(max(0.0, t0 + k * period - time.monotonic()))
    elapsed = time.monotonic() - t0
    return {"seconds": round(elapsed, 2), "rate_hz_per_key": round(k / elapsed, 1), "sent": sent}
