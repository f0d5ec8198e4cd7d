"""``cobotguard launch``: run the whole system locally, one process per service (what ``make demo`` does).

The graph is data (:data:`cobotguard.graph.NODES`): every node of it that exists is started, in its order,
as ``cobotguard <node>`` with its bus environment (:func:`cobotguard.graph.environment`), supervised
(restarted with back-off when it exits: a crash, or exit 70 from a node whose supervised loop crashed), and
stopped with SIGTERM on Ctrl-C. A node whose required files are missing (perception before
``models/perception.pt`` exists, the policy before ``models/policy.pt``: ``NodeSpec.requires``) is skipped with a
line that names the file, so ``make demo`` runs without a trained model; ``--arm real`` starts the Indy7 bridge
in place of the sim, ``--arm fake`` the bridge and the sim behind a fake Indy7 controller (``NodeSpec.arms``;
docs/real_robot.md); the ik runs ``--controller ours`` only when
perception and policy both start (``NodeSpec.launch_args_with``), the nominal controller otherwise;
``--controller`` / ``--perception`` choose another (a baseline: ``--controller apf --perception hull``, which the ik
runs on ``sensor/depth`` itself; perception and the policy are then not started). Logs go to ``--log-dir``
(default ``runs/launch``).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from cobotguard.graph import ARMS, NODES, NodeSpec, environment, for_arm


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (for a router of our own)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(name: str, args: list[str] | tuple[str, ...], env: dict, log_dir: Path,
                  log_mode: str = "ab") -> subprocess.Popen:
    """Start ``cobotguard <name> args`` as its own process, stdout and stderr to ``log_dir/<name>.log``."""
    log = open(log_dir / f"{name}.log", log_mode)
    return subprocess.Popen([sys.executable, "-m", "cobotguard.cli", name, *args], env=env, stdout=log,
                            stderr=subprocess.STDOUT)


def stop_services(procs: list[subprocess.Popen], timeout_s: float = 10.0) -> None:
    """Terminate ``procs`` (the last started first), then wait for each (``subprocess.TimeoutExpired`` if one
    outlives ``timeout_s``): the teardown of the benchmarks that start services with :func:`start_service`."""
    for p in reversed(procs):
        p.terminate()
    for p in procs:
        p.wait(timeout=timeout_s)


def _wait_port(host: str, port: int, timeout_s: float) -> bool:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return True
        time.sleep(0.1)
    return False


class Launcher:
    """Starts the nodes and restarts any that exits: after 0.5 s, doubling per restart up to 10 s; a node
    that had run for ``healthy_s`` before it exited starts again from the shortest delay."""

    def __init__(self, nodes: list[NodeSpec], node_env: dict[str, dict], log_dir: Path, extra: dict[str, list[str]],
                 healthy_s: float = 60.0):
        self.nodes, self.node_env, self.log_dir, self.extra = nodes, node_env, log_dir, extra
        self.healthy_s = healthy_s
        self.procs: dict[str, subprocess.Popen] = {}
        self.started: dict[str, float] = {}
        self.restarts: dict[str, int] = {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, node: NodeSpec) -> None:
        self.procs[node.name] = start_service(node.name, self.extra.get(node.name, []), self.node_env[node.name],
                                              self.log_dir)
        self.started[node.name] = time.monotonic()

    def restart_delay(self, name: str, now: float) -> float:
        if now - self.started.get(name, now) >= self.healthy_s:
            self.restarts[name] = 0
        return min(10.0, 0.5 * 2 ** self.restarts.get(name, 0))

    def supervise(self, stop_flag: list[bool], poll_s: float = 0.2) -> None:
        due: dict[str, float] = {}  # node -> when to start it again (it has exited and was reported)
        while not stop_flag[0]:
            for node in self.nodes:
                p = self.procs.get(node.name)
                if p is None or p.poll() is None:
                    continue
                now = time.monotonic()
                if node.name not in due:
                    delay = self.restart_delay(node.name, now)
                    print(f"[launch] {node.name} exited with {p.returncode}; restarting in {delay:.1f} s "
                          f"(log: {self.log_dir / (node.name + '.log')})", flush=True)
                    due[node.name] = now + delay
                elif now >= due[node.name]:
                    del due[node.name]
                    self.restarts[node.name] = self.restarts.get(node.name, 0) + 1
                    self.start(node)
                    print(f"[launch] {node.name} restarted (restart {self.restarts[node.name]})", flush=True)
            time.sleep(poll_s)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()


def nodes_to_start(only: list[str] | None = None, arm: str = "sim") -> tuple[list[NodeSpec], list[str]]:
    """The nodes to start, in order (those that exist and run with ``arm``; with ``only``, those and the router),
    and a line for each node left out because a file it requires is missing."""
    nodes = [n for n in for_arm(NODES, arm) if n.available() and (not only or n.name in only or n.router)]
    skipped = [f"[launch] {n.name} skipped: {', '.join(n.missing())} does not exist (train one with `cobotguard "
               f"train {n.name}`; `cobotguard {n.name} --help` for its options)" for n in nodes if n.missing()]
    return [n for n in nodes if not n.missing()], skipped


def choose_controller(nodes: list[NodeSpec], controller: str | None, perception: str | None,
                      only: list[str] | None = None) -> tuple[list[NodeSpec], list[str]]:
    """``--controller`` / ``--perception``: the nodes (a controller that needs no policy runs without perception and
    the policy, unless ``only`` names them) and the ik's arguments (none: the graph's default, ``--controller ours``
    once perception and the policy start). ValueError names an unknown controller or variant."""
    from cobotguard.control import registry

    if controller is None:
        if perception is not None:
            raise ValueError("--perception needs --controller (a baseline: apf or mppi)")
        return nodes, []
    spec = registry.spec(controller, perception)
    if not spec.requires_policy:
        nodes = [n for n in nodes if n.name not in ("perception", "policy") or (only and n.name in only)]
    return nodes, ["--controller", controller, *(["--perception", perception] if perception else [])]


def launch_args(nodes: list[NodeSpec]) -> dict[str, list[str]]:
    """Arguments of the nodes that start beside others (``NodeSpec.launch_args_with``): ``--controller ours`` for
    the ik once perception and policy both start."""
    names = {n.name for n in nodes}
    out: dict[str, list[str]] = {}
    for n in nodes:
        for needs, args in n.launch_args_with:
            if set(needs) <= names:
                out.setdefault(n.name, []).extend(args)
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="cobotguard launch", description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="start only these services (router is always started)")
    ap.add_argument("--log-dir", default="runs/launch")
    ap.add_argument("--port", type=int, default=int(os.environ.get("COBOTGUARD_ROUTER_PORT", "7447")))
    ap.add_argument("--scenario", default=None, help="scenario the sim starts with (name or file)")
    ap.add_argument("--arm", choices=ARMS, default=os.environ.get("COBOTGUARD_ARM", "sim"),
                    help="sim: the MuJoCo sim; real: the Indy7 bridge in its place (docs/real_robot.md); fake: the "
                         "bridge to the sim behind a fake Indy7 controller (no hardware); default $COBOTGUARD_ARM "
                         "or sim")
    ap.add_argument("--robot-ip", default=None, help="with --arm real: the robot controller's address")
    ap.add_argument("--controller", default=None,
                    help="the ik's controller (the registry: nominal, apf, mppi, ours); default: ours when perception "
                         "and the policy start, else nominal")
    ap.add_argument("--perception", default=None,
                    help="the controller's perception variant (apf, mppi: ground_truth, hull, sdf; docs/baselines.md)")
    a = ap.parse_args(argv)
    if a.robot_ip and a.arm != "real":
        ap.error("--robot-ip needs --arm real")
    nodes, skipped = nodes_to_start(a.only, a.arm)
    try:
        nodes, ik_args = choose_controller(nodes, a.controller, a.perception, a.only)
    except ValueError as exc:
        ap.error(str(exc))
    for line in skipped:
        print(line, flush=True)
    endpoint = f"tcp/127.0.0.1:{a.port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    node_env = {n.name: dict(env, **environment(n, endpoint, listen="tcp/127.0.0.1:0")) for n in nodes}
    extra = launch_args(nodes)
    if ik_args:
        extra["ik"] = ik_args
    for name, args in extra.items():
        print(f"[launch] {name} runs with {' '.join(args)}", flush=True)
    if a.scenario:
        for name in {"sim", "fake_indy7"} & {n.name for n in nodes}:
            extra.setdefault(name, []).extend(["--scenario", a.scenario])
    if a.robot_ip:
        extra.setdefault("indy7_bridge", []).extend(["--robot-ip", a.robot_ip])
    launcher = Launcher(nodes, node_env, Path(a.log_dir), extra)
    stop_flag = [False]

    def on_signal(*_):
        stop_flag[0] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    launcher.start(nodes[0])
    if not _wait_port("127.0.0.1", a.port, 15.0):
        print(f"[launch] router did not open port {a.port}; see {a.log_dir}/router.log", file=sys.stderr)
        launcher.stop_all()
        return 1
    for node in nodes[1:]:
        launcher.start(node)
    names = ", ".join(n.name for n in nodes)
    print(
        f"""
cobotguard is running ({names}); logs in {a.log_dir}/
  router   {endpoint}   (robot key prefix cobotguard/{env.get('COBOTGUARD_ROBOT', 'indy7')}/)
  status   .venv/bin/cobotguard status
  goal     .venv/bin/cobotguard send goal 0.5 0.2 0.3
  mode     .venv/bin/cobotguard send mode protective
  scenario .venv/bin/cobotguard send scenario crossing_0.2
  stop     .venv/bin/cobotguard send stop""",
        flush=True,
    )
    if any(n.name == "dashboard" for n in nodes):
        print("  dashboard http://127.0.0.1:8080", flush=True)
    print("Ctrl-C stops everything.\n", flush=True)
    try:
        launcher.supervise(stop_flag)
    finally:
        launcher.stop_all()
    return 0
