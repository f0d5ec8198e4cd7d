"""``cobotguard launch``: run the whole system locally, one process per service (what ``make demo`` does).

The graph is data: :data:`GRAPH` lists the services in start order with their arguments. Each is
started as ``cobotguard <service>`` with the bus environment, supervised (restarted with back-off if it
dies), and stopped with SIGTERM on Ctrl-C. Logs go to ``--log-dir`` (default ``runs/launch``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Node:
    name: str
    args: tuple[str, ...] = ()
    module: str = ""  # only launched if this module is importable (a service that has landed)


GRAPH: tuple[Node, ...] = (
    Node("router"),
    Node("sim"),
    Node("ik"),
    Node("perception", module="cobotguard_services.perception.main"),
    Node("policy", module="cobotguard_services.policy.main"),
    Node("dashboard", module="cobotguard_services.dashboard.main"),
    Node("recorder", module="cobotguard_services.recorder.main"),  # idle until recorder/start
)


def available(node: Node) -> bool:
    if not node.module:
        return True
    try:
        return importlib.util.find_spec(node.module) is not None
    except ModuleNotFoundError:
        return False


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


def _wait_port(host: str, port: int, timeout_s: float) -> bool:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return True
        time.sleep(0.1)
    return False


class Launcher:
    def __init__(self, nodes: list[Node], env: dict, log_dir: Path, extra: dict[str, list[str]]):
        self.nodes, self.env, self.log_dir, self.extra = nodes, env, log_dir, extra
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, int] = {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, node: Node) -> None:
        args = [*node.args, *self.extra.get(node.name, [])]
        self.procs[node.name] = start_service(node.name, args, self.env, self.log_dir)

    def supervise(self, stop_flag: list[bool]) -> None:
        next_try: dict[str, float] = {}
        while not stop_flag[0]:
            for node in self.nodes:
                p = self.procs.get(node.name)
                if p is not None and p.poll() is not None:
                    now = time.time()
                    if node.name not in next_try:
                        n = self.restarts.get(node.name, 0)
                        delay = min(10.0, 0.5 * 2**n)
                        print(f"[launch] {node.name} exited with {p.returncode}; restarting in {delay:.1f} s "
                              f"(log: {self.log_dir / (node.name + '.log')})", flush=True)
                        next_try[node.name] = now + delay
                    elif now >= next_try.pop(node.name):
                        self.restarts[node.name] = self.restarts.get(node.name, 0) + 1
                        self.start(node)
            time.sleep(0.2)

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


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="cobotguard launch", description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="start only these services (router is always started)")
    ap.add_argument("--log-dir", default="runs/launch")
    ap.add_argument("--port", type=int, default=int(os.environ.get("COBOTGUARD_ROUTER_PORT", "7447")))
    ap.add_argument("--scenario", default=None, help="scenario the sim starts with (name or file)")
    a = ap.parse_args(argv)
    nodes = [n for n in GRAPH if available(n) and (not a.only or n.name in a.only or n.name == "router")]
    endpoint = f"tcp/127.0.0.1:{a.port}"
    env = dict(os.environ, COBOTGUARD_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    extra = {"sim": ["--scenario", a.scenario]} if a.scenario else {}
    launcher = Launcher(nodes, env, Path(a.log_dir), extra)
    stop_flag = [False]

    def on_signal(*_):
        stop_flag[0] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    router_env = dict(env, COBOTGUARD_ZENOH_LISTEN=endpoint)
    launcher.env = router_env
    launcher.start(nodes[0])
    if not _wait_port("127.0.0.1", a.port, 15.0):
        print(f"[launch] router did not open port {a.port}; see {a.log_dir}/router.log", file=sys.stderr)
        launcher.stop_all()
        return 1
    launcher.env = env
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
