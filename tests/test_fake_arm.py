"""The real robot's path without hardware: the MuJoCo sim behind a fake Indy7 controller (a real IndyDCP3 gRPC
server of the ``neuromeka`` package's servicers whose arm is the sim's world), the Indy7 bridge between it and the
bus, and the whole learned stack on the shipped models driving it (``cobotguard eval --realtime --arm fake``)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cobotguard.hardware.indy7 import DEG_PER_RAD
from cobotguard.robot.table import INDY7
from conftest import wait_until

pytest.importorskip("neuromeka", reason="the bridge extra (make setup) is not installed")
from cobotguard.hardware.dcp import DcpLink  # noqa: E402
from cobotguard.hardware.fake_indy7 import FakeIndy7, loopback_host  # noqa: E402
from cobotguard_services.sim.main import SimConfig, SimNode, WorldArm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HOME_DEG = np.asarray(INDY7.q_home_rad) * DEG_PER_RAD


class Recorded:
    """Stands in for the node's events (the sim core reports bad input through them)."""

    def __init__(self):
        self.items: list[tuple[str, str, str]] = []

    def error(self, kind, message):
        self.items.append(("error", kind, message))

    def info(self, kind, message):
        self.items.append(("info", kind, message))


def _step(sim: SimNode, seconds: float) -> None:
    for _ in range(int(seconds * sim.cfg.tick_hz)):
        with sim.lock:
            sim.world.step(1.0 / sim.cfg.tick_hz)


def test_the_sim_world_behind_the_fake_controller():
    """IndyDCP3 reads the world's joints in degrees; teleop targets reach its servos through the sim's own guards;
    a scenario load reboots the controller (OP_SYSTEM_RESET, no teleop, then OP_IDLE)."""
    sim = SimNode(SimConfig(camera=False, serve_indy7=True), Recorded())
    host = loopback_host()
    with FakeIndy7(host, arm=WorldArm(sim)) as fake:
        sim.on_reset = fake.reboot
        link = DcpLink(host, 0, timeout_s=0.25)
        try:
            r = link.read()
            assert r.op_state == "OP_IDLE"
            np.testing.assert_allclose(r.q_deg, HOME_DEG, atol=0.05)
            link.start_teleop()
            target = HOME_DEG + np.array([5.0, -3.0, 2.0, 0.0, 4.0, 0.0])  # 0.09 rad: within the jump guard
            link.move(target.tolist(), 0.8, 7.0)
            _step(sim, 1.0)
            r = link.read()
            assert r.op_state == "TELE_OP" and fake.methods == [10, 10]
            np.testing.assert_allclose(r.q_deg, target, atol=0.05)  # the servos tracked the streamed target
            with sim.lock:
                np.testing.assert_allclose(sim.world.q_cmd * DEG_PER_RAD, target, atol=1e-9)

            far = target.copy()
            far[0] += 20.0  # 0.35 rad from the last target: the sim's jump guard refuses it, the arm stays
            link.move(far.tolist(), 0.8, 7.0)
            past = target.copy()
            past[1] = INDY7.upper_rad[1] * DEG_PER_RAD + 0.1  # past the joint limit
            link.move(past.tolist(), 0.8, 7.0)
            assert len(fake.refused) == 2 and "jumps" in fake.refused[0] and "outside its limits" in fake.refused[1]
            _step(sim, 0.2)
            np.testing.assert_allclose(link.read().q_deg, target, atol=0.05)

            from cobotguard.scenario import load_scenario

            sim.on_scenario(json.dumps(load_scenario("free_space").to_dict()).encode())  # the arm put at the start
            assert fake.reboots == 1 and not fake.teleop and link.read().op_state == "OP_SYSTEM_RESET"
            assert "cannot start teleop in OP_SYSTEM_RESET" in link.start_teleop()
            assert not fake.teleop
            wait_until(lambda: link.read().op_state == "OP_IDLE", 2, what="the reboot ends")
            link.start_teleop()
            assert link.read().op_state == "TELE_OP"
        finally:
            link.close()


def test_the_sim_serves_its_arm_over_indydcp3_only_with_the_bridge_extra():
    from cobotguard import graph

    node = graph.by_name("fake_indy7")
    assert node.module == "cobotguard_services.sim.main" and node.command.endswith(":fake_indy7_main")
    assert SimConfig(serve_indy7=True).service == "fake_indy7" and SimConfig().service == "sim"
    assert "fake_indy7" not in graph.compose_yaml()  # a local test set-up, not a deployment
    with pytest.raises(ValueError, match="indy7_port_index"):
        SimConfig(indy7_port_index=2)


@pytest.mark.slow
@pytest.mark.serial
def test_the_learned_stack_avoids_a_crossing_obstacle_through_the_bridge():
    """Router, the sim behind the fake controller, the Indy7 bridge, perception, policy and ik --controller ours
    on the shipped models, as `cobotguard launch --arm fake` runs them; a Table II crossing trial in real time.
    Through the bridge the pair succeeds in 9 of 10 such trials (docs/benchmarks.md), and real time on two cores
    is not repeatable: a second trial runs only when the first fails, and one of the two must succeed (a 1 %
    chance of failing by that rate alone, against 10 % for one trial)."""
    for f in ("models/perception.pt", "models/policy.pt"):
        if not (ROOT / f).is_file():
            pytest.skip(f"{f} is not shipped in this checkout")
    trials = []
    for seed in (1000, 1001):
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "eval", "--realtime", "--arm", "fake",
                            "--controller", "ours", "--scenario", "crossing_0.2", "--trials", "1", "--seed",
                            str(seed), "--detail"], capture_output=True, text=True, timeout=400, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-3000:]
        report = json.loads(r.stdout)
        assert report["backend"] == "live" and report["arm"] == "fake"
        trial = report["detail"][0]
        trials.append(trial)
        print(f"fake-arm trial: {json.dumps(trial)}; {time.monotonic() - t0:.0f} s with start-up")
        if trial["success"] and not trial["body_collision"] and not trial["tool_collision"]:
            return
    pytest.fail(f"both trials failed: {trials}")
