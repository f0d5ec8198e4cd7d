"""``cobotguard eval --realtime``: the scenarios on the live services over Zenoh (sim in the loop).

A router, the sim and the ik service (with ``--controller``) are launched for the run on a free loopback
port, as ``cobotguard launch`` would start them; for a controller that requires the policy (``ours``) also
perception and the policy, on the given model files (``models``). Each trial is then played as a client would:
1. the trial's scenario (jittered by its seed, so not jittered again) is sent on ``sim/scenario``: the sim
   resets the episode (robot at the scenario's start, time 0, counters cleared); mode and tool go to the ik
   on ``cmd/mode`` and ``cmd/tool``;
2. the goal path is streamed on ``cmd/goal`` at ``goal_rate_hz``, timed by the sim's clock;
3. the sim freezes the trial's outcome at the scenario's duration (``sim/status`` ``episode``: the same
   success rule as the headless backend, ``SimWorld.episode_result``).
Nothing waits for anybody: a late answer is late, so the deployed stack is measured as deployed.

``arm="fake"`` (``cobotguard eval --realtime --arm fake``) runs the real robot's path instead of the sim's bus arm:
the sim behind a fake Indy7 controller (``cobotguard fake_indy7``, IndyDCP3 over gRPC on a loopback address of
its own) and the Indy7 bridge between it and the bus, as ``cobotguard launch --arm fake`` starts them. A
scenario's reset reboots the fake controller (the arm is put at the start), so each trial begins with the bridge's
``robot_not_ready`` fault and its resume on the next goal, as after a controller reset on the real arm.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from cobotguard.bus import BusConfig, command_publisher, open_session, query_json, wait_matching
from cobotguard.control import registry
from cobotguard.graph import by_name
from cobotguard.hardware.fake_indy7 import loopback_host
from cobotguard.launch import free_port, launch_args, start_service
from cobotguard.scenario import Scenario
from cobotguard.tools.play import stream_goal_path

LIVE_SERVICES = ("router", "sim", "ik")
STACK_SERVICES = ("perception", "policy")  # beside them for a controller that requires the policy
ARM_SERVICES = {"sim": ("sim",), "fake": ("fake_indy7", "indy7_bridge")}  # in place of the sim, by arm
# The bridge beside the sim and the whole stack on one loaded machine, as `cobotguard launch --arm fake` runs it
# (the graph's NodeSpec.launch_args_with; docs/real_robot.md)
FAKE_BRIDGE_ARGS = tuple(launch_args([by_name("fake_indy7"), by_name("indy7_bridge")])["indy7_bridge"])


class LiveSystem:
    """Router + sim + ik as processes on a free loopback port; a client session to drive them. ``models``:
    (perception model, policy model) files, required by a controller that requires the policy; ``device``: theirs.
    ``perception``: a baseline's perception variant (``registry.perceptions``), read by the ik itself (ground truth
    from ``sim/obstacles``; hulls or learned fields from ``sensor/depth``, ``sdf_model``). ``policy_args``: the
    policy service's extra arguments."""

    def __init__(self, controller: str, log_dir: Path | None = None, camera: bool | None = None,
                 models: tuple[Path, Path] | None = None, device: str = "cpu", ik_args: tuple[str, ...] = (),
                 arm: str = "sim", bridge_args: tuple[str, ...] = FAKE_BRIDGE_ARGS, perception: str | None = None,
                 sdf_model: Path | None = None, policy_args: tuple[str, ...] = ()):
        if arm not in ARM_SERVICES:
            raise ValueError(f"arm must be one of {sorted(ARM_SERVICES)}, got {arm!r}")
        self.controller, self.ik_args, self.arm, self.bridge_args = controller, tuple(ik_args), arm, tuple(bridge_args)
        spec = registry.spec(controller, perception)
        if spec.requires_policy and models is None:
            raise ValueError(f"controller {controller!r} moves only on the policy's targets: give the perception and "
                             "policy model files")
        self.models, self.device, self.policy_args = models, device, tuple(policy_args)
        self.camera = bool(spec.needs - {"ground_truth"}) if camera is None else camera
        if perception is not None:  # a baseline's variant: the ik reads sim/obstacles or runs the tracked perception
            self.ik_args += ("--perception", perception, *(("--sdf-model", str(sdf_model)) if sdf_model else ()))
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="cobotguard-eval-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        endpoint = f"tcp/127.0.0.1:{self.port}"
        self.robot = f"eval{os.getpid()}"  # a key prefix of its own: never drives another running system
        self.bus = BusConfig(robot=self.robot, connect=(endpoint,))
        self.env = dict(os.environ, COBOTGUARD_ZENOH_CONNECT=endpoint, COBOTGUARD_ROBOT=self.robot,
                        COBOTGUARD_ZENOH_LISTEN="tcp/127.0.0.1:0", PYTHONUNBUFFERED="1")
        self.procs: dict = {}
        self.session = None

    def __enter__(self) -> LiveSystem:
        endpoint = self.bus.connect[0]
        self.procs["router"] = start_service("router", [], dict(self.env, COBOTGUARD_ZENOH_LISTEN=endpoint),
                                             self.log_dir, "wb")
        sim_args = [] if self.camera else ["--no-camera"]
        if self.arm == "sim":
            self.procs["sim"] = start_service("sim", sim_args, self.env, self.log_dir, "wb")
        else:
            host = loopback_host()
            self.procs["fake_indy7"] = start_service("fake_indy7", [*sim_args, "--indy7-host", host], self.env,
                                                     self.log_dir, "wb")
            self.procs["indy7_bridge"] = start_service("indy7_bridge", ["--robot-ip", host, *self.bridge_args],
                                                       self.env, self.log_dir, "wb")
        if self.models is not None:  # as `cobotguard launch` runs them beside ik --controller ours
            perception, policy = (str(p) for p in self.models)
            dev = ["--device", self.device]
            self.procs["perception"] = start_service("perception", ["--model", perception, *dev], self.env,
                                                     self.log_dir, "wb")
            self.procs["policy"] = start_service("policy", ["--model", policy, "--perception-model", perception, *dev,
                                                            *self.policy_args],
                                                 self.env, self.log_dir, "wb")
        self.procs["ik"] = start_service("ik", ["--controller", self.controller, *self.ik_args], self.env,
                                         self.log_dir, "wb")
        self.session = open_session(self.bus)
        k = self.bus.keys
        waits = (*ARM_SERVICES[self.arm], "ik", *(STACK_SERVICES if self.models is not None else ()))
        up_s = 60.0 if self.models is None else 120.0  # torch, the model files and Warp's kernels load first
        deadline = time.monotonic() + up_s
        while time.monotonic() < deadline:
            st = query_json(self.session, k.status, timeout_s=1.0) or {}
            alive = st.get("services") or {}
            if all(alive.get(n) for n in waits) and st.get("q") is not None:
                break
            self._check_procs()
        else:
            raise RuntimeError(f"live system did not come up in {up_s:.0f} s (logs: {self.log_dir})")
        self.pub = {name: command_publisher(self.session, getattr(k, name))
                    for name in ("goal", "mode", "tool", "scenario")}
        for name, pub in self.pub.items():
            if not wait_matching(pub, 10.0):
                raise RuntimeError(f"nobody subscribes to {getattr(k, name)} (logs: {self.log_dir})")
        return self

    def _check_procs(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode} (log: {self.log_dir / (name + '.log')})")

    def __exit__(self, *exc) -> None:
        if self.session is not None:
            self.session.close()
        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=5)
            except Exception:  # noqa: BLE001 - a stuck process is killed, whatever went wrong
                p.kill()

    @property
    def _sim_log(self) -> Path:
        return self.log_dir / f"{ARM_SERVICES[self.arm][0]}.log"

    def ik_status(self, timeout_s: float = 2.0) -> dict:
        return query_json(self.session, self.bus.keys.status, timeout_s=timeout_s) or {}

    def sim_status(self, timeout_s: float = 2.0) -> dict:
        return query_json(self.session, self.bus.keys.sim_status, timeout_s=timeout_s) or {}

    def run_trial(self, sc: Scenario, goal_rate_hz: float) -> dict:
        """Play one (already jittered) scenario; the sim's frozen ``episode`` result plus timing figures."""
        self._check_procs()
        self.pub["mode"].put(json.dumps({"mode": sc.mode}))
        self.pub["tool"].put(json.dumps({"size": list(sc.tool.size), "offset": list(sc.tool.offset)}))
        p0, rpy0 = sc.goal_path.target_at(0.0)
        self.pub["goal"].put(json.dumps({"position": p0.tolist(), "rpy": rpy0.tolist()}))
        self.pub["scenario"].put(json.dumps(sc.to_dict()))
        # Wait for the reset: this scenario loaded and its clock restarted.
        deadline = time.monotonic() + 10.0
        while True:
            st = self.sim_status(1.0)
            if st.get("scenario") == sc.name and st.get("episode") is None and st.get("time_s", 1e9) < 1.0:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"sim did not load scenario {sc.name!r} (log: {self._sim_log})")
            time.sleep(0.02)
        t_wall0 = time.monotonic()
        n_goals, late = stream_goal_path(self.pub["goal"], sc, goal_rate_hz, t0_s=float(st["time_s"]))
        deadline = time.monotonic() + 10.0
        while (episode := self.sim_status(1.0).get("episode")) is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"sim did not end scenario {sc.name!r} (log: {self._sim_log})")
            time.sleep(0.02)
        ik = self.ik_status()
        out = {**episode, "goals_sent": n_goals, "goals_late": late, "ik_missed_ticks": ik.get("missed_ticks"),
               "wall_s": time.monotonic() - t_wall0, **({"tracked": ik["tracked"]} if "tracked" in ik else {})}
        if self.arm == "fake":
            out["bridge"] = query_json(self.session, self.bus.keys.bridge_status, timeout_s=2.0) or {}
        return out
