"""Scheduling priority (cobotguard.priority): ``cobotguard <node>`` runs at its graph nice value, every thread of
it included (Zenoh's), but the sim's depth renderer, which stands in for a camera, at the camera's; off with
``COBOTGUARD_PRIORITY=off``; a process that may not lower its value runs on and says so; compose grants the
cgroup weight to match."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from cobotguard import priority
from cobotguard.graph import NODES, by_name, cpu_shares
from conftest import wait_alive, wait_until

ROOT = Path(__file__).resolve().parents[1]


def thread_nices(pid: int) -> list[int]:
    """The nice value of every thread of ``pid`` (/proc/<pid>/task/<tid>/stat, field 19)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
        out.append(int(stat.rsplit(")", 1)[1].split()[16]))
    return out


def test_the_graph_orders_the_chain_before_the_learned_stack_and_the_ui():
    nice = {n.name: n.nice for n in NODES}
    chain = ("router", "sim", "fake_indy7", "indy7_bridge", "ik")
    assert all(nice[n] < nice["perception"] for n in chain), nice
    assert nice["perception"] == nice["policy"] == nice["realsense_bridge"] < nice["dashboard"], nice
    assert all(-20 <= v <= 19 for v in nice.values())


def test_compose_weighs_the_containers_by_the_same_values():
    """Each container is its own cgroup, which the scheduler weighs by ``cpu_shares``: the kernel's weight for the
    node's value (nice 0: 1024, -10: about 9.3 times that); no rlimit that an engine might refuse to set."""
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    assert services, "no services in docker-compose.yml"
    for name, block in services.items():
        assert "ulimits" not in block and "cap_add" not in block, name
        assert block.get("cpu_shares", 1024) == cpu_shares(by_name(name).nice), (name, block.get("cpu_shares"))
    assert cpu_shares(0) == 1024 and 9000 < cpu_shares(-10) < 9600 and 320 < cpu_shares(5) < 340


def test_services_run_at_their_value_every_thread_but_the_renderer(bus, session):
    """The router (started by the fixture) and a sim with its camera: every thread at -10 but the renderer's at 0;
    with COBOTGUARD_PRIORITY=off the sim's threads all at the inherited value."""
    if os.geteuid() != 0:
        pytest.skip("lowering a nice value needs root or CAP_SYS_NICE")
    router = bus.procs["router"]
    assert set(thread_nices(router.pid)) == {by_name("router").nice}, thread_nices(router.pid)
    sim = bus.start("sim")
    try:
        wait_alive(session, bus.keys, ["sim"])
        want = {by_name("sim").nice, by_name("realsense_bridge").nice}
        wait_until(lambda: set(thread_nices(sim.pid)) == want, 10, what=f"sim threads at {want}")
        nices = thread_nices(sim.pid)
        assert nices.count(by_name("realsense_bridge").nice) == 1, nices  # the renderer alone
        assert "sim: nice 0 -> -10" in bus.log("sim")
    finally:
        bus.stop("sim")
    sim = bus.start("sim", env={priority.ENV: "off"})
    try:
        wait_alive(session, bus.keys, ["sim"])
        assert set(thread_nices(sim.pid)) == {os.getpriority(os.PRIO_PROCESS, 0)}
    finally:
        bus.stop("sim")


def test_without_the_capability_a_service_runs_on_and_says_so(bus):
    """An unprivileged user cannot lower its nice value: the router starts anyway, at the inherited value, with a
    warning (a container without CAP_SYS_NICE)."""
    setpriv = shutil.which("setpriv")
    if os.geteuid() != 0 or setpriv is None:
        pytest.skip("needs root and util-linux's setpriv to drop to an unprivileged user")
    cmd = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all", sys.executable, "-c",
           "import logging, os, sys; logging.basicConfig(level=logging.INFO, stream=sys.stdout);"
           "from cobotguard import priority; print('now', priority.apply('router', -10));"
           "print('nice', os.getpriority(os.PRIO_PROCESS, 0))"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p)))
    assert out.returncode == 0, out.stderr
    assert "cannot set nice -10" in out.stdout + out.stderr
    assert "now 0" in out.stdout and "nice 0" in out.stdout


def test_a_bad_setting_is_refused_with_a_clear_message():
    bad = subprocess.run([sys.executable, "-m", "cobotguard.cli", "router"], capture_output=True, text=True,
                         timeout=60, env=dict(os.environ, **{priority.ENV: "fast"}))
    assert bad.returncode == 2
    assert "COBOTGUARD_PRIORITY='fast': expected on or off" in bad.stderr
    with pytest.raises(ValueError, match="outside -20..19"):
        priority.apply("x", -21)
