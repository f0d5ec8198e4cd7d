"""The compose deployment end to end on a real Docker engine (issue 6, ``docs/deploy.md``).

``docker-compose.yml`` is brought up as its own project with the router on a free host port; the test is a
Zenoh *client* on the host that talks to the containers only through that published port, like any user tool.
Then a short seeded fuzz batch on every key (issue 15), and the faults: kill ik mid-motion, restart it, kill and
restart the router, stop the sim, crash ik (restart policy). Figures (bring-up time, fuzz inputs per key, fault
timings, hold errors) are printed and written to ``out/docker_e2e_figures.json``.

Skipped, with the reason, when there is no Docker engine or no compose tool. The image is brought up to date
first with ``make docker-build`` (a no-op when no file that goes into it changed).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, free_port, put_json, wait_until

pytestmark = [pytest.mark.docker, pytest.mark.serial]

SERVICES = ("router", "sim", "ik", "dashboard", "recorder")
GOAL_A = (0.5, 0.2, 0.3)
GOAL_B = (0.5, -0.3, 0.3)
GOAL_FAR = (0.35, -0.4, 0.15)  # ~0.64 m from GOAL_A: >1 s of motion at the 0.5 m/s TCP limit
TOL_M = 3e-3  # "a few mm": the status TCP is measured through the whole stack
FIGURES: dict[str, float | str] = {}


def _run(cmd: list[str], timeout: float = 60, check: bool = True, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=check, **kw)


def _docker_skip_reason() -> str | None:
    if shutil.which("docker") is None:
        return "no `docker` client on PATH"
    try:
        r = _run(["docker", "info", "--format", "{{.ServerVersion}}"], timeout=20, check=False)
    except subprocess.TimeoutExpired:
        return "`docker info` timed out"
    if r.returncode != 0 or not r.stdout.strip():
        return f"no Docker engine reachable (`docker info`: {(r.stderr or r.stdout).strip()[:200]})"
    return None


def _compose_command() -> list[str] | None:
    """``$COMPOSE`` if set (``make docker-e2e COMPOSE=docker-compose``), else the plugin, else the tool."""
    if os.environ.get("COMPOSE", "").strip():
        return os.environ["COMPOSE"].split()
    if shutil.which("docker") and _run(["docker", "compose", "version"], check=False).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


_reason = _docker_skip_reason()
if _reason is None and _compose_command() is None:
    _reason = "neither `docker compose` nor `docker-compose` is installed"
if _reason is not None:
    pytest.skip(f"docker e2e skipped: {_reason}", allow_module_level=True)


def figure(name: str, value: float | str, unit: str = "") -> None:
    FIGURES[name] = value
    out = ROOT / "out"
    out.mkdir(exist_ok=True)
    (out / "docker_e2e_figures.json").write_text(json.dumps(FIGURES, indent=2) + "\n")
    print(f"[docker e2e] {name}: {value if isinstance(value, str) else f'{value:.3f}'} {unit}")


class Stack:
    """One compose project of ``docker-compose.yml``, with the router published on ``port``."""

    def __init__(self, project: str, port: int, dashboard_port: int, logs_dir):
        self.project, self.port, self.logs_dir = project, port, logs_dir
        self._ids: dict[str, str] = {}
        self.dashboard_url = f"http://127.0.0.1:{dashboard_port}"
        self.compose = [*_compose_command(), "-p", project, "-f", str(ROOT / "docker-compose.yml")]
        self.env = dict(os.environ, COBOTGUARD_ROUTER_PORT=str(port), COBOTGUARD_DASHBOARD_PORT=str(dashboard_port),
                        COBOTGUARD_ROBOT="indy7")

    def run(self, *args: str, timeout: float = 120) -> str:
        r = _run([*self.compose, *args], timeout=timeout, check=False, env=self.env, cwd=ROOT)
        assert r.returncode == 0, f"{' '.join(args)} failed:\n{r.stdout}\n{r.stderr}"
        return r.stdout

    def container(self, service: str) -> str:
        # Cached: `compose ps` costs 1-2 s here, and stop/start/kill keep a container's id.
        if service not in self._ids:
            cid = self.run("ps", "-q", service).strip()
            assert cid, f"no container for {service}"
            self._ids[service] = cid
        return self._ids[service]

    def inspect(self, service: str, fmt: str) -> str:
        return _run(["docker", "inspect", "-f", fmt, self.container(service)]).stdout.strip()

    def health(self, service: str) -> str:
        return self.inspect(service, "{{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}")

    def all_healthy(self) -> bool:
        return all(self.health(s) == "healthy" for s in SERVICES)

    def docker(self, verb: str, service: str) -> None:
        _run(["docker", verb, self.container(service)], timeout=60)

    def save_logs(self) -> None:
        r = _run([*self.compose, "logs", "--no-color", "-t"], timeout=60, check=False, env=self.env, cwd=ROOT)
        (self.logs_dir / "compose.log").write_text(r.stdout + r.stderr)


class Watch:
    """Every joint state (with the target the sim tracks) and joint command seen by the host client."""

    def __init__(self, session, keys):
        from cobotguard.interface import messages as M

        self.M = M
        self.lock = threading.Lock()
        self.states: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t, q_rad, q_cmd_rad the sim tracks)
        self.cmds: list[tuple[float, np.ndarray, str]] = []  # (t, q_rad, controller)
        self.subs = [
            session.declare_subscriber(keys.joint_state, self._on_state),
            session.declare_subscriber(keys.joint_command, self._on_cmd),
        ]

    def _on_state(self, s) -> None:
        try:  # the fuzz test publishes garbage on these keys too: only what the services accept is kept
            js = self.M.decode_stream("joint_state", s.payload.to_bytes())
        except self.M.DecodeError:
            return
        with self.lock:
            self.states.append((time.monotonic(), np.array(js.q_rad), np.array(js.q_cmd_rad)))

    def _on_cmd(self, s) -> None:
        try:
            c = self.M.decode_stream("joint_command", s.payload.to_bytes())
        except self.M.DecodeError:
            return
        with self.lock:
            self.cmds.append((time.monotonic(), np.array(c.q_rad), c.controller))

    def q(self) -> np.ndarray:
        with self.lock:
            return self.states[-1][1]

    def states_since(self, t: float):
        with self.lock:
            return [s for s in self.states if s[0] >= t]

    def cmds_since(self, t: float):
        with self.lock:
            return [c for c in self.cmds if c[0] >= t]

    def fresh(self, age_s: float = 0.5) -> bool:
        with self.lock:
            return bool(self.states) and self.states[-1][0] > time.monotonic() - age_s


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    t0 = time.monotonic()
    r = _run(["make", "-s", "docker-build"], timeout=1800, check=False, cwd=ROOT)
    assert r.returncode == 0, f"make docker-build failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    figure("make docker-build (no-op if up to date)", time.monotonic() - t0, "s")
    for image in ("cobotguard:core", "cobotguard:ui"):
        size = _run(["docker", "image", "inspect", "-f", "{{.Size}}", image]).stdout.strip()
        figure(f"image {image} size", int(size) / 1e6, "MB")
    st = Stack(f"cobotguard-e2e-{os.getpid()}", free_port(), free_port(), tmp_path_factory.mktemp("compose"))
    t0 = time.monotonic()
    try:
        st.run("up", "-d", timeout=300)
        wait_until(st.all_healthy, 150, 1.0, "every container healthy")
        figure("bring-up: compose up -> all healthy", time.monotonic() - t0, "s")
        yield st
    finally:
        st.save_logs()
        print(f"[docker e2e] compose logs: {st.logs_dir / 'compose.log'}")
        st.run("down", "-v", "-t", "5", timeout=180)


@pytest.fixture(scope="module")
def client(stack):
    """A Zenoh client on the host, connected only to the router's published port."""
    from cobotguard.bus import BusConfig, open_session

    cfg = BusConfig(robot="indy7", connect=(f"tcp/127.0.0.1:{stack.port}",), listen=())
    session = open_session(cfg, mode="client")
    yield session, cfg.keys
    session.close()


@pytest.fixture(scope="module")
def watch(client):
    session, keys = client
    w = Watch(session, keys)
    wait_until(lambda: w.states, 30, what="joint state on the host")
    yield w
    for s in w.subs:
        s.undeclare()


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = [  # docs/libraries.md: software WebGL in headless Chromium, running as root
    "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox", "--disable-gpu",
    "--disable-background-networking", "--disable-component-update", "--no-first-run",
]


@pytest.fixture(scope="module")
def dashboard_page(stack):
    """The dashboard in headless Chromium through the published localhost port, or None without a browser."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if sync_playwright is None or not Path(CHROMIUM).exists():
        print("[docker e2e] no chromium/playwright: the dashboard's health panel is not checked")
        yield None
        return
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.set_default_timeout(120_000)  # software WebGL on a shared 2-core machine can take its time
            page.goto(stack.dashboard_url)
            page.get_by_text("ik: up").wait_for(timeout=90_000)
            yield page
        finally:
            browser.close()


def http_status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=3) as r:
            return r.status
    except OSError:
        return 0


def alive(session, keys) -> set[str]:
    replies = session.liveliness().get(keys.alive_all, timeout=1.0)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


def status(session, keys, key: str = "status") -> dict | None:
    from cobotguard.bus import query_json

    try:
        return query_json(session, getattr(keys, key), timeout_s=2.0)
    except Exception:  # the router may be down mid-test
        return None


def tcp_error_m(st: dict | None, goal) -> float:
    if not st or not st.get("tcp"):
        return float("inf")
    return float(np.linalg.norm(np.asarray(st["tcp"]["position"]) - np.asarray(goal)))


def reach(session, keys, goal, timeout_s: float = 20.0) -> float:
    """Send ``goal`` and wait until ik's status TCP is within TOL_M of it; returns seconds taken."""
    t0 = time.monotonic()
    put_json(session, keys.goal, {"position": list(goal)})
    wait_until(lambda: tcp_error_m(status(session, keys), goal) < TOL_M, timeout_s, 0.1, f"TCP at {goal}")
    return time.monotonic() - t0


def tcp_m(q: np.ndarray) -> np.ndarray:
    from cobotguard.control.kinematics import ArmKinematics

    return ArmKinematics().tcp_position(q)


# ------------------------------------------------------------------------------------------------ tests
def test_up_healthy_and_goal_from_host_reached(stack, client, watch):
    session, keys = client
    assert set(SERVICES) <= alive(session, keys)
    figure("goal A reached from the host", reach(session, keys, GOAL_A), "s")
    time.sleep(0.5)
    st = status(session, keys)
    figure("goal A TCP error", tcp_error_m(st, GOAL_A) * 1e3, "mm")
    assert tcp_error_m(st, GOAL_A) < TOL_M
    # The active controller is "ik" while the goal holds; a tick whose joint state arrived late under load is
    # reported "hold" (the stale-state guard), so one snapshot may catch it: it must be "ik" again within 3 s.
    deadline = time.monotonic() + 3.0
    while st["controller"] != "ik" and time.monotonic() < deadline:
        time.sleep(0.1)
        st = status(session, keys)
    assert st["controller"] == "ik", st
    assert all(st["services"].get(s) for s in SERVICES), st["services"]
    sim = status(session, keys, "sim_status")
    assert sim is not None, "sim/status queryable did not answer through the router"
    assert http_status(stack.dashboard_url) == 200, f"dashboard does not answer on {stack.dashboard_url}"


def test_containers_run_at_their_priority(stack):
    """cobotguard.priority in compose: each container's CPU weight at the graph's value; inside, the unprivileged
    user cannot lower its nice value, so every thread of the chain's containers stays at 0 (and says so in its
    log), and the dashboard's at 5."""
    from cobotguard.graph import by_name, cpu_shares

    # PID 1 is compose's init; the service is its child (a health check's exec is not)
    script = ("pid=$(cut -d' ' -f1 /proc/1/task/1/children); test -n \"$pid\" || exit 3; "
              "for f in /proc/$pid/task/*/stat; do sed 's/.*) //' $f | cut -d' ' -f17; done")
    for s in SERVICES:
        nice = by_name(s).nice
        got = _run(["docker", "exec", stack.container(s), "sh", "-c", script]).stdout.split()
        assert got and set(map(int, got)) == {max(nice, 0)}, (s, got)
        shares = int(stack.inspect(s, "{{.HostConfig.CpuShares}}") or 0)
        assert shares == cpu_shares(nice) or (nice == 0 and shares in (0, 1024)), (s, shares)


def test_recorder_records_into_its_volume(stack, client, watch):
    session, keys = client

    def ask(key: str) -> dict:
        replies = [r.ok for r in session.get(getattr(keys, key), payload=b"{}", timeout=5.0) if r.ok is not None]
        assert replies, f"{key} did not answer"
        return json.loads(replies[0].payload.to_bytes())

    assert ask("recorder_start")["ok"]
    time.sleep(2.0)
    out = ask("recorder_stop")
    assert out["ok"], out
    figure("recorder: messages recorded in 2 s", out["last"]["messages"], "")
    files = out["last"]["files"]
    assert out["last"]["messages"] > 50 and files and files[0].startswith("/var/lib/cobotguard/recordings/"), out
    ls = _run(["docker", "exec", stack.container("recorder"), "ls", "-l", *files], check=False)
    assert ls.returncode == 0, ls.stderr


FUZZ_PER_KEY = 30  # payloads drawn per key (tests/test_fuzz_bus.py draws as many; bench/fuzz_bus.py thousands)
FUZZ_SEED = 15


def _container_watch(stack: Stack, service: str):
    """For the fuzz harness's ``Watch``: why ``service``'s container is not the one watched from now on (not
    running, or restarted: ``restart: unless-stopped`` brings a crashed node back, so its liveliness token would
    come back too and a crash caused by the fuzz could pass unseen), or None."""
    fmt = "{{.State.Running}} {{.RestartCount}} {{.State.StartedAt}}"
    running, restarts, started = stack.inspect(service, fmt).split()
    assert running == "true", f"{service} is not running before the fuzz"

    def why() -> str | None:
        r, n, t = stack.inspect(service, fmt).split()
        if r != "true":
            return f"container not running ({stack.health(service)})"
        if (n, t) != (restarts, started):
            return f"container restarted (RestartCount {restarts} -> {n}, started {started} -> {t})"
        return None

    return why


def test_fuzz_batch_from_the_host_leaves_the_stack_intact(stack, client, watch):
    """Issue 15 in compose: a short seeded batch of hostile payloads on every key (the JSON commands, the
    protobuf streams, the queries' payloads), sent from the host through the router's published port
    (``cobotguard.bench.fuzz``, the harness of ``tests/test_fuzz_bus.py``), each batch followed by its checks:
    every service's liveliness token and its container (not restarted: a restart would be the documented
    recovery from a crash, and the fuzz must cause none), ik's and the sim's loops ticking, both still answering a
    probe, no limit exceeded, the arm where it was at rest; plus every joint state the host saw during the fuzz
    within 1e-4 rad of it, ik's status naming every service up, and a normal goal reached afterwards."""
    from cobotguard.bench.fuzz import JSON_KEYS, QUERY_KEYS, STREAM_KEYS, Counts
    from cobotguard.bench.fuzz import Watch as FuzzWatch

    session, keys = client
    t0 = time.monotonic()
    fw = FuzzWatch(session, keys, {s: _container_watch(stack, s) for s in SERVICES})
    try:
        time.sleep(0.5)  # routes of the new publishers through the router
        fw.reach(GOAL_A)
        q_ref = fw.settle()
        t_fuzz = time.monotonic()
        counts, failures = Counts(), []
        for name, batch in (("json", JSON_KEYS), ("streams", STREAM_KEYS), ("queries", QUERY_KEYS)):
            fw.fuzz(batch, n=FUZZ_PER_KEY, seed=FUZZ_SEED, counts=counts)
            bad, figures = fw.check()
            print(f"[docker e2e] fuzz batch {name}: {figures} {bad or 'ok'}")
            failures += [f"{name}: {f}" for f in bad]
        t_end = time.monotonic()
        figure("fuzz: inputs sent per key", json.dumps(counts.sent))
        figure("fuzz: valid inputs drawn, not sent, per key", json.dumps(counts.valid_skipped))
        figure("fuzz: inputs sent", sum(counts.sent.values()))
        figure("fuzz: failures", len(failures))
        assert not failures, failures
        assert all(counts.sent[a] >= FUZZ_PER_KEY // 2 for a in counts.sent), counts.sent  # the keys were reached
        held = watch.states_since(t_fuzz)
        assert len(held) > 20 * (t_end - t_fuzz), "joint state did not keep flowing to the host during the fuzz"
        dq = max(float(np.abs(s[1] - q_ref).max()) for s in held)
        figure("fuzz: max |q - q at rest| over every joint state during the fuzz", dq * 1e3, "mrad")
        assert dq < 1e-4, f"the arm moved {dq:.2e} rad during the fuzz"
        st = status(session, keys)
        assert st is not None and all(st["services"].get(s) for s in SERVICES), st and st["services"]
        figure("fuzz: goal B reached afterwards", reach(session, keys, GOAL_B), "s")
        assert not fw.alive(), fw.alive()  # no container restarted, every token still there
    finally:
        fw.close()
    figure("fuzz test: total time", time.monotonic() - t0, "s")


def test_kill_ik_mid_motion_arm_holds(stack, client, watch, dashboard_page):
    session, keys = client
    reach(session, keys, GOAL_A)
    stack.container("ik")  # resolve the id before the clock starts
    p0 = tcp_m(watch.q())
    put_json(session, keys.goal, {"position": list(GOAL_FAR)})
    wait_until(lambda: np.linalg.norm(tcp_m(watch.q()) - p0) > 0.03, 10, 0.01, "arm moving towards the far goal")
    t_cli = time.monotonic()
    stack.docker("kill", "ik")
    t_kill = time.monotonic()
    figure("docker kill ik: CLI round trip", t_kill - t_cli, "s")
    wait_until(lambda: "ik" not in alive(session, keys), 15, 0.1, "ik liveliness gone")
    figure("ik killed -> liveliness gone (host)", time.monotonic() - t_kill, "s")
    if dashboard_page is not None:
        dashboard_page.get_by_text("ik: lost").wait_for(timeout=30_000)
        figure("ik killed -> dashboard shows `ik: lost`", time.monotonic() - t_kill, "s")
    at_kill = watch.states_since(t_kill)[0][1]
    figure("TCP distance to the far goal when the kill returned", np.linalg.norm(tcp_m(at_kill) - GOAL_FAR), "m")
    time.sleep(1.5)
    last_cmds = [c[1] for c in watch.cmds_since(0)[-10:]]  # ik's last commands before it died, as the host saw
    after = watch.states_since(t_kill + 0.5)
    assert len(after) > 20, "no joint state after the kill"
    # The sim keeps tracking one fixed target, ik's last command (the host, behind the router, may have missed
    # the very last one), and the arm settles on it: no motion beyond the last command.
    q_last = after[0][2]
    assert all(np.array_equal(s[2], q_last) for s in after), "the sim's target changed with ik dead"
    figure("after ik kill: sim target vs last command seen", min(np.abs(c - q_last).max() for c in last_cmds) * 1e3,
           "mrad")
    assert min(np.abs(c - q_last).max() for c in last_cmds) < 5e-3
    settle = float(np.abs(after[-1][1] - q_last).max())
    drift = float(np.abs(np.array([s[1] for s in after[-25:]]) - after[-25][1]).max())
    figure("after ik kill: |q - last command| (settled)", settle * 1e3, "mrad")
    figure("after ik kill: joint drift over the last 0.5 s", drift * 1e3, "mrad")
    left = float(np.linalg.norm(tcp_m(after[-1][1]) - GOAL_FAR))
    figure("after ik kill: TCP distance to the abandoned far goal", left, "m")
    assert settle < 2e-3 and drift < 1e-3
    moved = float(np.linalg.norm(tcp_m(after[-1][1]) - p0))
    figure("after ik kill: TCP distance travelled towards it", moved, "m")
    assert left > 0.05, "the arm finished the motion: the kill came too late to test a hold mid-motion"
    assert moved > 0.02, "the arm had not started: the kill came too early to test a hold mid-motion"
    wait_until(lambda: stack.health("ik") != "healthy" or stack.inspect("ik", "{{.State.Running}}") == "false", 5)
    assert stack.inspect("ik", "{{.State.Running}}") == "false"  # `docker kill` is a manual stop: no restart


def test_restart_ik_no_jump_and_motion_resumes(stack, client, watch):
    session, keys = client
    q_held = watch.q().copy()
    t_start = time.monotonic()
    stack.docker("start", "ik")
    wait_until(lambda: "ik" in alive(session, keys), 60, 0.2, "ik alive again")
    figure("ik restarted -> liveliness back", time.monotonic() - t_start, "s")
    wait_until(lambda: watch.cmds_since(t_start), 10, 0.05, "joint commands again")
    time.sleep(0.5)
    first = watch.cmds_since(t_start)
    jump = float(max(np.abs(c[1] - q_held).max() for c in first))
    figure("ik restart: max |command - held joints| before a new goal", jump * 1e3, "mrad")
    assert jump < 2e-3, "commanded joints jumped on ik restart"
    figure("goal B reached after ik restart", reach(session, keys, GOAL_B), "s")
    wait_until(lambda: stack.health("ik") == "healthy", 30, 0.5, "ik container healthy")


def test_router_kill_and_restart_everything_reconnects(stack, client, watch):
    session, keys = client
    stack.docker("kill", "router")
    time.sleep(1.0)
    t_start = time.monotonic()
    stack.docker("start", "router")
    wait_until(lambda: set(SERVICES) <= alive(session, keys), 60, 0.2, "every token back through the new router")
    figure("router restarted -> router, sim, ik tokens back (host)", time.monotonic() - t_start, "s")
    wait_until(lambda: watch.fresh(), 30, 0.1, "joint state flowing again")
    figure("router restarted -> joint state on the host again", time.monotonic() - t_start, "s")
    figure("goal A reached after router restart", reach(session, keys, GOAL_A, timeout_s=30), "s")
    wait_until(stack.all_healthy, 60, 1.0, "every container healthy again")
    figure("router restarted -> every container healthy", time.monotonic() - t_start, "s")


def test_stop_sim_ik_holds(stack, client, watch):
    session, keys = client
    t_stop = time.monotonic()
    stack.run("stop", "-t", "5", "sim")
    wait_until(lambda: (status(session, keys) or {}).get("controller") == "hold", 10, 0.05, "ik holds")
    figure("sim stopped -> ik status controller == hold (incl. `compose stop`)", time.monotonic() - t_stop, "s")
    wait_until(lambda: (status(session, keys) or {}).get("services", {}).get("sim") is False, 15, 0.2, "sim gone")
    time.sleep(0.5)
    # Since the sim's last joint state, ik commands only hold from some point on: how soon (host clock).
    t_last = watch.states[-1][0]
    cmds = watch.cmds_since(t_last)
    assert cmds and cmds[-1][2] == "hold", "ik is not commanding hold"
    i = len(cmds)
    while i > 0 and cmds[i - 1][2] == "hold":
        i -= 1
    t_hold = cmds[i][0]
    figure("last joint state -> ik commands only hold (host clock)", t_hold - t_last, "s")
    assert t_hold - t_last < 0.5
    t_start = time.monotonic()
    stack.run("start", "sim")
    wait_until(lambda: watch.fresh(), 60, 0.1, "joint state again")
    figure("sim restarted -> joint state again", time.monotonic() - t_start, "s")
    figure("goal B reached after sim restart", reach(session, keys, GOAL_B, timeout_s=30), "s")


def test_ik_crash_restarted_by_policy(stack, client, watch):
    """A crash (the service process killed inside its container) is restarted by ``restart: unless-stopped``."""
    session, keys = client
    before = int(stack.inspect("ik", "{{.RestartCount}}"))
    t0 = time.monotonic()
    # kill(-1) from inside: every process of the container's user except init (tini) and the caller.
    _run(["docker", "exec", stack.container("ik"), "sh", "-c", "kill -KILL -1"], check=False)
    wait_until(lambda: int(stack.inspect("ik", "{{.RestartCount}}")) > before, 30, 0.2, "ik restarted by policy")
    wait_until(lambda: "ik" in alive(session, keys), 60, 0.2, "ik alive after the crash")
    figure("ik crash -> restarted by policy, liveliness back", time.monotonic() - t0, "s")
    figure("goal A reached after the crash", reach(session, keys, GOAL_A), "s")
