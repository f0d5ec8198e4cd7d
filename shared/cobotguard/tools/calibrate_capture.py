"""The capture loop of ``cobotguard calibrate-camera capture``, and the arm it drives over the bus.

:func:`run_capture` takes its camera (``grab() -> (image, Intrinsics, T_depth_stream)``), its arm (``latest()``
joints, ``send_goal(goal) -> error or None``), a clock and a sleep as arguments, so the tests run it with a
rendered camera and a scripted arm; :class:`BusArm` is the real arm: ``state/joints`` in, goals on ``cmd/goal``
(what ``cobotguard send goal`` does), the ik's rejections read from ``events``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cobotguard.hardware.calibration import MarkerSpec, detect_marker, marker_pose
from cobotguard.hardware.calibration_capture import Settle
from cobotguard.hardware.calibration_samples import save_sample

log = logging.getLogger("cobotguard.calibrate_camera")


class BusArm:
    """The arm as the capture sees it, over Zenoh: the newest ``state/joints`` and goals on ``cmd/goal``."""

    def __enter__(self) -> BusArm:
        from cobotguard.bus import BusConfig, command_publisher, open_session
        from cobotguard.interface import messages
        from cobotguard.interface.commands import parse_event

        self.cfg = cfg = BusConfig.from_env()
        self.session = open_session(cfg)
        self._q: np.ndarray | None = None
        self._errors: list[str] = []
        self._lock = threading.Lock()

        def on_joints(sample) -> None:
            try:
                msg = messages.decode_stream("joint_state", sample.payload.to_bytes())
            except messages.DecodeError:
                return
            with self._lock:
                self._q = np.asarray(msg.q_rad, dtype=float)

        def on_event(sample) -> None:
            try:
                ev = parse_event(sample.payload.to_bytes())
            except ValueError:
                return
            if ev.get("level") == "error" and ev.get("key") in (cfg.keys.goal, None):
                with self._lock:
                    self._errors.append(f"{ev.get('service')}: {ev.get('message')}")

        self._subs = [self.session.declare_subscriber(cfg.keys.joint_state, on_joints),
                      self.session.declare_subscriber(cfg.keys.events, on_event)]
        self._pub = command_publisher(self.session, cfg.keys.goal)
        return self

    def latest(self) -> np.ndarray | None:
        with self._lock:
            return None if self._q is None else self._q.copy()

    def send_goal(self, goal: dict) -> str | None:
        """Publish the goal; the ik's rejection (unreachable, outside the workspace) as text, or None."""
        from cobotguard.bus import wait_matching

        if not wait_matching(self._pub, 5.0):
            return f"nobody subscribes to {self.cfg.keys.goal}: is the system running (cobotguard launch --arm real)?"
        with self._lock:
            self._errors.clear()
        self._pub.put(json.dumps(goal).encode())
        time.sleep(0.7)  # a rejection comes back as an error event within a few ticks (as `cobotguard send`)
        with self._lock:
            return "; ".join(self._errors) or None

    def __exit__(self, *exc) -> None:
        for s in self._subs:
            s.undeclare()
        self._pub.undeclare()
        self.session.close()


def _next_index(directory: Path) -> int:
    nums = [int(p.stem.split("_")[1]) for p in directory.glob("pose_*.json") if p.stem.split("_")[1].isdigit()]
    return max(nums, default=-1) + 1


def run_capture(camera, arm, out_dir: str | Path, marker: MarkerSpec, goals: list[dict] | None,
                stream: str = "infrared1", settle_timeout_s: float = 30.0, clock: Callable[[], float] = time.monotonic,
                sleep: Callable[[float], None] = time.sleep, prompt: Callable[[str], str] = input,
                hold_s: float = 1.0) -> int:
    """Visit each goal (or, with ``goals`` None, wait for Enter after the user jogs the arm), wait until the arm
    has settled, grab an image and save it with the joints when the marker is in it. Returns the poses saved."""
    from cobotguard.control.kinematics import ArmKinematics

    kin = ArmKinematics()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = clock()
    while arm.latest() is None:
        if clock() - t0 > 5.0:
            raise RuntimeError("no joint state on state/joints within 5 s: is the arm (indy7_bridge) running?")
        sleep(0.05)
    index, saved = _next_index(out), 0

    def wait_still(goal_m, timeout_s: float) -> np.ndarray | None:
        settle, start = Settle(hold_s=hold_s, goal_m=goal_m), clock()
        while clock() - start <= timeout_s:
            q = arm.latest()
            if q is not None and settle.update(clock(), q, kin.fk(q)[:3, 3] if goal_m is not None else None):
                return q
            sleep(0.05)
        return None

    def take(q: np.ndarray, what: str) -> bool:
        nonlocal index
        image, intr, T_depth_stream = camera.grab()
        corners = detect_marker(image, marker)
        if corners is None:
            log.warning("%s: marker %s id %d not in the image: not saved (in view? lit? facing the camera?)",
                        what, marker.dictionary, marker.marker_id)
            return False
        save_sample(out, index, image, q, intr, marker, stream, T_depth_stream, time.time_ns())
        side = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))
        dist = float(np.linalg.norm(marker_pose(corners, marker, intr)[:3, 3]))
        print(f"pose_{index:03d} ({what}): saved, marker {side:.0f} px at {dist:.2f} m")
        index += 1
        return True

    if goals is None:
        while True:
            try:
                line = prompt(f"[{saved} saved] jog the arm to a new pose, then Enter to capture (q + Enter: done) ")
            except EOFError:  # stdin closed: done
                break
            if line.strip().lower() in ("q", "quit", "exit"):
                break
            q = wait_still(None, 5.0)
            if q is None:
                log.warning("the arm is still moving: nothing captured, try again")
                continue
            saved += take(q, "manual")
        return saved
    for i, goal in enumerate(goals):
        what = f"goal {i + 1}/{len(goals)}"
        error = arm.send_goal(goal)
        if error:
            log.warning("%s %s refused: %s; skipped", what, goal, error)
            continue
        q = wait_still(tuple(goal["position"]), settle_timeout_s)
        if q is None:
            log.warning("%s %s: the arm did not settle at it within %.0f s; skipped", what, goal, settle_timeout_s)
            continue
        saved += take(q, what)
    return saved
