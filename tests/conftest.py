"""Shared fixtures: a real Zenoh router on loopback (its own free port per test module), service
processes started the way users start them (``cobotguard <service>``), and a client session."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cobotguard.launch import free_port  # re-exported: tests import it from conftest

ROOT = Path(__file__).resolve().parents[1]




class Bus:
    """Endpoint and environment of one test router; starts service processes against it."""

    def __init__(self, port: int, robot: str, tmp: Path):
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.robot = robot
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.env = dict(
            os.environ,
            COBOTGUARD_ROBOT=robot,
            COBOTGUARD_ZENOH_CONNECT=self.endpoint,
            COBOTGUARD_ZENOH_LISTEN="tcp/127.0.0.1:0",
            PYTHONUNBUFFERED="1",
        )

    @property
    def keys(self):
        from cobotguard.interface.keys import Keys

        return Keys(self.robot)

    def config(self):
        from cobotguard.bus import BusConfig

        return BusConfig(robot=self.robot, connect=(self.endpoint,), listen=("tcp/127.0.0.1:0",))

    def start(self, name: str, *args: str, env: dict | None = None) -> subprocess.Popen:
        """Start ``cobotguard <name> args`` (or ``router``) as its own process, logging to tmp."""
        self.stop(name)
        e = dict(self.env, **(env or {}))
        if name == "router":
            e["COBOTGUARD_ZENOH_LISTEN"] = self.endpoint
        log = open(self.tmp / f"{name}.log", "ab")
        cmd = [sys.executable, "-m", "cobotguard.cli", name, *args]
        p = subprocess.Popen(cmd, env=e, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs[name] = p
        return p

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            os.killpg(p.pid, sig)
            p.wait(timeout=10)

    def stop(self, name: str) -> None:
        p = self.procs.pop(name, None)
        if p is not None and p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    """A running router on a free loopback port; services started through it are cleaned up."""
    tmp = tmp_path_factory.mktemp("bus")
    b = Bus(free_port(), "indy7", tmp)
    b.start("router")
    deadline = time.time() + 20
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", b.port)) == 0:
                break
        time.sleep(0.1)
    else:
        raise RuntimeError("router did not come up:\n" + b.log("router"))
    yield b
    b.close()


@pytest.fixture(scope="module")
def session(bus):
    """A Zenoh peer session for the test itself (a client of the system, like any user tool)."""
    from cobotguard.bus import open_session

    s = open_session(bus.config())
    yield s
    s.close()


def wait_until(pred, timeout_s: float = 10.0, interval_s: float = 0.05, what: str = "condition"):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def wait_alive(session, keys, names, timeout_s: float = 30.0) -> None:
    """Block until every service in ``names`` holds its liveliness token."""
    def alive():
        got = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(keys.alive_all, timeout=1.0)
               if r.ok is not None}
        return set(names) <= got

    wait_until(alive, timeout_s, 0.2, f"services {names} alive")


def put_json(session, key: str, obj) -> None:
    session.put(key, obj if isinstance(obj, (bytes, str)) else json.dumps(obj))


@pytest.fixture
def read_backs():
    """A context that records every operator that reads a tensor's value back to Python (``.item()``,
    ``bool(t.any())``, ``nonzero``: on a GPU each stalls the launch queue), as (operator, input dtype)."""
    from cobotguard_train.readbacks import ReadBacks

    return ReadBacks
