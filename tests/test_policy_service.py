"""The policy service over a real router (``cobotguard policy``), with a randomly initialised actor saved by
``save_policy`` in tmp (its last layer scaled up, so that the action clip is reached) until a trained one lands in
models/:

- fed by the test (joint state, latent, command state at 50 Hz, on a robot key prefix of their own): policy targets
  at the latent's rate, finite, within action_scale * clip of the measured joints, tracing back to the latents;
- nothing when the latent or the joint state stops; a NaN or wrong-length latent is an error event and no output;
- a missing or corrupt model file: exit 2 with the reason, never alive;
- the deployed stack (sim, ik --controller ours, policy) with a stand-in perception (latent + critic from the test):
  the arm moves with both fresh; the critic stopped, then the policy killed mid-motion, the ik holds (its joint
  commands stop changing) and the limits hold throughout."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from cobotguard.bus import query_json
from cobotguard.interface import messages as M
from cobotguard.interface.keys import Keys
from cobotguard.robot.table import INDY7
from conftest import put_json, wait_alive, wait_until

torch = pytest.importorskip("torch")
from cobotguard.learn.policy import Actor, PolicyConfig, save_policy  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.serial]
CFG = PolicyConfig()  # the deployed shape: a 128-value latent, as perception publishes
BOUND = CFG.action_scale_rad * CFG.action_clip
HOME = np.array(INDY7.q_home_rad)
FAKE = "policyfake"  # the robot prefix of the fed tests: no sim there, the test is the joint state


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    torch.manual_seed(0)
    actor = Actor(CFG)
    with torch.no_grad():
        actor.net[-1].weight.mul_(300.0)  # an untrained actor starts at u ~ 0; this one reaches the clip
        actor.net[-1].bias.copy_(torch.tensor([2.5, -2.5, 1.0, -1.0, 0.5, -0.5]))
    path = tmp_path_factory.mktemp("model") / "policy.pt"
    save_policy(path, actor, {"seed": 0})
    return path


class Feed:
    """Stands in for the sim, perception and ik: joint state, latent, critic and command state at 50 Hz from a
    thread, each switchable; records the origins of the latents it sent."""

    def __init__(self, session, keys, joints=True, latent="good", critic=None, goal=(0.5, 0.2, 0.3)):
        self.keys, self.joints, self.latent, self.critic, self.goal = keys, joints, latent, critic, goal
        self.q = HOME.copy()
        self.origins: set[int] = set()
        self.sent = 0
        self._stop = threading.Event()
        self._pubs = {n: session.declare_publisher(getattr(keys, n))
                      for n in ("joint_state", "latent", "critic", "command_state")}
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        seq = 0
        while not self._stop.is_set():
            seq += 1
            if self.joints:
                js = M.JointState()
                js.q_rad.extend(self.q.tolist())
                self._pubs["joint_state"].put(M.stamp(js, seq).SerializeToString())
            if self.latent:
                lat = M.Latent()
                n = CFG.latent_dim + (1 if self.latent == "short" else 0)
                values = np.sin(np.arange(n) + 0.1 * seq)
                if self.latent == "nan":
                    values[3] = np.nan
                lat.values.extend(values.tolist())
                msg = M.stamp(lat, seq, time.time_ns() - 30_000_000)  # a depth frame 30 ms before
                self._pubs["latent"].put(msg.SerializeToString())
                if self.latent == "good":
                    self.origins.add(msg.header.origin_stamp_ns)
                    self.sent += 1
            if self.critic is not None:
                c = M.Critic(body=self.critic[0], tool=self.critic[1])
                self._pubs["critic"].put(M.stamp(c, seq).SerializeToString())
            if self.goal is not None and seq % 25 == 1:  # the ik's 2 Hz
                cs = {"goal": {"position": list(self.goal), "rpy": [np.pi, 0.0, np.pi]}, "mode": "engage",
                      "tool": None, "stopped": False}
                self._pubs["command_state"].put(json.dumps(cs))
            time.sleep(0.02)

    def close(self):
        self._stop.set()
        self._t.join()
        for p in self._pubs.values():
            p.undeclare()


class Watch:
    """Policy targets (receive time, message), joint commands (receive time, seq, controller, q) and events."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.targets: list[tuple[float, object]] = []
        self.commands: list[tuple[float, int, str, np.ndarray]] = []
        self.events: list[dict] = []
        self.subs = [session.declare_subscriber(keys.policy_target, self._on_target),
                     session.declare_subscriber(keys.joint_command, self._on_command),
                     session.declare_subscriber(keys.events, self._on_event)]

    def _on_target(self, s):
        msg = M.decode_stream("policy_target", s.payload.to_bytes())
        with self.lock:
            self.targets.append((time.monotonic(), msg))

    def _on_command(self, s):
        c = M.decode_stream("joint_command", s.payload.to_bytes())
        with self.lock:
            self.commands.append((time.monotonic(), c.header.seq, c.controller, np.array(c.q_rad)))

    def _on_event(self, s):
        with self.lock:
            self.events.append(dict(json.loads(s.payload.to_bytes()), rx=time.monotonic()))

    def targets_since(self, t: float) -> list:
        with self.lock:
            return [m for r, m in self.targets if r >= t]

    def commands_since(self, t: float) -> list:
        with self.lock:
            return [c for c in self.commands if c[0] >= t]

    def events_since(self, t: float, kind: str) -> list[dict]:
        with self.lock:
            return [e for e in self.events if e["rx"] >= t and e.get("kind") == kind]

    def close(self):
        for s in self.subs:
            s.undeclare()


@pytest.fixture(scope="module")
def fed(bus, session, model_file):
    """The policy alone on the FAKE prefix; the test feeds it."""
    keys = Keys(FAKE)
    bus.start("policy", "--model", str(model_file), env={"COBOTGUARD_ROBOT": FAKE})
    wait_alive(session, keys, ["policy"], timeout_s=60)
    watch, feed = Watch(session, keys), Feed(session, keys)
    yield watch, feed
    feed.close()
    watch.close()


def test_targets_at_the_latent_rate_within_the_action_bound_of_the_joints(fed):
    watch, feed = fed
    wait_until(lambda: len(watch.targets_since(0)) > 10, 15, what="policy targets")
    t0, sent0 = time.monotonic(), feed.sent
    time.sleep(3.0)
    got, sent = watch.targets_since(t0), feed.sent - sent0
    print(f"\n[policy service] {len(got) / 3:.1f} targets/s for {sent / 3:.1f} latents/s")
    assert len(got) >= 0.7 * sent and len(got) <= sent + 2, (len(got), sent)
    for m in got:
        q, a = np.array(m.q_rad), np.array(m.residual_rad)
        assert np.all(np.isfinite(q)) and np.all(np.abs(q - HOME) <= BOUND + 1e-6)  # float32 actor
        np.testing.assert_allclose(q - a, HOME, atol=1e-12)  # q = q_measured + residual
        assert m.header.stamp_ns >= m.header.origin_stamp_ns
    assert max(np.abs(np.array(m.residual_rad)).max() for m in got) > 0.9 * BOUND  # the clip is reached
    assert {m.header.origin_stamp_ns for m in got} <= feed.origins  # each traces back to a latent's frame
    seqs = [m.header.seq for m in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


@pytest.mark.parametrize("stream", ["latent", "joints"])
def test_nothing_is_published_when_the_latent_or_the_joint_state_stops(fed, stream):
    watch, feed = fed
    wait_until(lambda: watch.targets_since(time.monotonic() - 0.1), 5, what="targets flowing")
    setattr(feed, stream, False if stream == "joints" else None)
    t_stop = time.monotonic()
    try:
        time.sleep(1.0)
        late = [m for m in watch.targets_since(t_stop + 0.15)]
        assert not late, f"{len(late)} targets after the {stream} stopped"
        paused = watch.events_since(t_stop, "policy_paused")
        assert paused and paused[0]["level"] == "warn"
        assert ("no latent" if stream == "latent" else "no joint state") in paused[0]["message"]
    finally:
        setattr(feed, stream, True if stream == "joints" else "good")
    t_back = time.monotonic()
    wait_until(lambda: watch.targets_since(t_back), 5, what="targets again")
    assert watch.events_since(t_stop, "policy_resumed")


@pytest.mark.parametrize("bad, reason", [("nan", "non-finite"), ("short", "the policy model takes 128")])
def test_a_bad_latent_is_an_error_event_and_no_output(fed, bad, reason):
    watch, feed = fed
    wait_until(lambda: watch.targets_since(time.monotonic() - 0.1), 5, what="targets flowing")
    feed.latent = bad
    t_bad = time.monotonic()
    try:
        time.sleep(1.0)
        assert not watch.targets_since(t_bad + 0.15)
        errors = watch.events_since(t_bad, "bad_latent")
        assert errors and all(e["level"] == "error" and e["service"] == "policy" for e in errors)
        assert reason in errors[0]["message"]
    finally:
        feed.latent = "good"
    t_back = time.monotonic()
    wait_until(lambda: watch.targets_since(t_back), 5, what="targets again")


@pytest.mark.parametrize("content", [None, b"not a torch file"], ids=["missing", "corrupt"])
def test_a_bad_model_file_is_an_error_at_start_up_and_never_alive(bus, session, tmp_path, content):
    path = tmp_path / "policy.pt"
    if content is not None:
        path.write_bytes(content)
    keys = Keys("badpolicy")  # a robot of its own: no other policy's token is this one's
    seen = []
    sub = session.liveliness().declare_subscriber(keys.alive_all, lambda s: seen.append(str(s.key_expr)))
    try:
        r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "policy", "--model", str(path)],
                           env=dict(bus.env, COBOTGUARD_ROBOT="badpolicy"), capture_output=True, text=True,
                           timeout=120)
    finally:
        sub.undeclare()
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"policy cannot start: {path}" in r.stderr
    assert ("no such checkpoint file" if content is None else "not a readable torch checkpoint") in r.stderr
    assert "policy running" not in r.stderr and not seen


def _within_limits(cmds) -> None:
    """Consecutive joint commands (seq gaps: dropped on the way) within 0.8 x the joint and 0.5 m/s TCP speed."""
    from cobotguard.control.kinematics import ArmKinematics

    kin = ArmKinematics()
    for (_, s0, _, q0), (_, s1, _, q1) in zip(cmds, cmds[1:]):
        ticks = max(1, s1 - s0)
        assert np.all(np.abs(q1 - q0) <= ticks * 0.8 * INDY7.vmax_rad_s * 0.02 + 1e-9)
        dp = np.linalg.norm(kin.tcp_position(q1) - kin.tcp_position(q0))
        assert dp <= ticks * INDY7.tcp_speed_max_m_s * 0.02 + 1e-6


def test_ours_moves_with_policy_and_critic_and_holds_when_either_goes(bus, session, model_file):
    """sim + ik --controller ours + policy, the test standing in for perception: moving with both fresh; the critic
    stopped, the ik holds; back, it moves; the policy killed mid-motion, it holds again. Limits hold throughout."""
    keys = bus.keys
    bus.start("sim", "--no-camera")  # the test stands in for perception: no depth is read
    bus.start("ik", "--controller", "ours")
    bus.start("policy", "--model", str(model_file))  # replaces the fed one
    watch = Watch(session, keys)
    feed = Feed(session, keys, joints=False, critic=(0.1, 0.1), goal=None)  # V < 0.8: the IK refines the target
    try:
        wait_alive(session, keys, ["sim", "ik", "policy"], timeout_s=60)
        put_json(session, keys.goal, {"position": [0.3, 0.45, 0.1]})  # 0.77 m away: 3 s of motion at 0.25 m/s

        def moving_since(t):
            cmds = watch.commands_since(t)
            return len(cmds) > 5 and {c[2] for c in cmds[-5:]} == {"ik"} and \
                np.abs(cmds[-1][3] - cmds[-5][3]).max() > 1e-4

        t0 = time.monotonic()
        wait_until(lambda: moving_since(t0), 15, what="the arm moving under ours")
        assert watch.targets_since(t0)
        st = query_json(session, keys.status, timeout_s=3.0)
        assert st["controller_name"] == "ours" and st["services"].get("policy") is True

        def holds_after(t_gone, what):
            time.sleep(0.8)
            cmds = watch.commands_since(t_gone + 0.2)  # 3 ticks of staleness, and the bus
            assert len(cmds) > 10, what
            assert {c[2] for c in cmds} == {"hold"}, (what, {c[2] for c in cmds})
            assert np.ptp(np.stack([c[3] for c in cmds]), axis=0).max() < 1e-12, what  # not one joint moved
            stale = watch.events_since(t_gone, "policy_stale_hold")
            with watch.lock:
                seen = [(round(e["rx"] - t_gone, 3), e["service"], e["kind"], e["message"][:80]) for e in watch.events
                        if e["rx"] >= t_gone - 2]
            assert stale and stale[0]["level"] == "warn", (what, seen)

        feed.critic = None  # perception gone: no critic
        t_gone = time.monotonic()
        holds_after(t_gone, "critic stopped")
        assert "critic" in watch.events_since(t_gone, "policy_stale_hold")[0]["message"]
        feed.critic = (0.1, 0.1)
        t_back = time.monotonic()
        wait_until(lambda: moving_since(t_back), 5, what="moving again with the critic back")
        assert watch.events_since(t_back, "policy_stale_resume")
        t_kill = time.monotonic()  # before: killing includes waiting for the process to end
        bus.kill("policy")  # mid-motion
        holds_after(t_kill, "policy killed")
        assert query_json(session, keys.status, timeout_s=3.0)["controller"] == "hold"
        _within_limits(watch.commands_since(t0))
    finally:
        feed.close()
        watch.close()
        bus.stop("ik")
        bus.stop("sim")


def test_a_policy_on_the_nominal_step_drives_the_arm_through_the_iks_composition(bus, session, tmp_path):
    """A model file with ``nominal_prior`` (``train distill --on-nominal``) whose correction is zero, behind sim +
    ik --controller ours with the critic high (V >= the threshold: the policy passes through every tick): its
    targets are corrections (no joint target), the ik composes each with its own law's target of the tick, and the
    arm, driven by the policy alone, goes to the goal as the nominal controller does, within the limits."""
    from cobotguard.control.kinematics import ArmKinematics

    actor = Actor(CFG)
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.zero_()
    path = tmp_path / "on-nominal.pt"
    save_policy(path, actor, {"nominal_prior": True, "previous_action": "commanded"})
    keys = bus.keys
    bus.start("sim", "--no-camera")
    bus.start("ik", "--controller", "ours")
    bus.start("policy", "--model", str(path), "--core.previous-action", "commanded")
    watch = Watch(session, keys)
    feed = Feed(session, keys, joints=False, critic=(0.9, 0.9), goal=None)
    kin = ArmKinematics()
    goal = np.array([0.45, -0.2, 0.25])
    try:
        wait_alive(session, keys, ["sim", "ik", "policy"], timeout_s=60)
        put_json(session, keys.goal, {"position": goal.tolist()})
        t0 = time.monotonic()

        def arrived():
            cmds = watch.commands_since(t0)
            return bool(cmds) and np.linalg.norm(kin.tcp_position(cmds[-1][3]) - goal) < 2e-3

        wait_until(arrived, 20, what="the arm at the goal under the policy's composed targets")
        cmds = watch.commands_since(t0)
        first = next(i for i, c in enumerate(cmds) if c[2] == "policy")  # held until its first target came
        assert first == 0 or np.abs(cmds[first - 1][3] - HOME).max() < 1e-9  # nothing moved before it
        on_the_way = [c for c in cmds[first:] if np.linalg.norm(kin.tcp_position(c[3]) - goal) > 0.02]
        assert len(on_the_way) > 20 and {c[2] for c in on_the_way} == {"policy"}  # the policy had the arm
        targets = watch.targets_since(t0)
        assert targets and all(len(m.q_rad) == 0 and len(m.correction_rad) == 6 for m in targets)
        assert all(m.step_limit_rad == pytest.approx(BOUND) for m in targets)
        _within_limits(cmds)
    finally:
        feed.close()
        watch.close()
        bus.stop("policy")
        bus.stop("ik")
        bus.stop("sim")


def test_the_shell_decoder_and_the_perception_model_check(tmp_path, caplog):
    """The latent goes through the one decode path, then the model's length; a policy trained on another
    perception model's latent is a warning at start-up (its train info names the perception file's sha256)."""
    import hashlib

    from cobotguard_services.policy.main import PolicyServiceConfig, _check_perception, latent_decoder

    decode = latent_decoder(4)
    lat = M.Latent()
    lat.values.extend([0.1, 0.2, 0.3, 0.4])
    values, origin = decode(M.stamp(lat, 1, 123).SerializeToString())
    assert values.dtype == np.float32 and values.size == 4 and origin == 123
    for bad, why in ((b"\xff\x00garbage", "undecodable"), (M.stamp(M.Latent(), 2).SerializeToString(), "0 values")):
        with pytest.raises(M.DecodeError, match=why):
            decode(bad)
    lat.values.append(0.5)
    with pytest.raises(M.DecodeError, match="the policy model takes 4"):
        decode(lat.SerializeToString())
    perception = tmp_path / "perception.pt"
    perception.write_bytes(b"a perception model")
    cfg = PolicyServiceConfig(model=tmp_path / "policy.pt", perception_model=perception)
    with caplog.at_level("WARNING", logger="cobotguard.policy"):
        _check_perception(cfg, {"perception_sha256": hashlib.sha256(b"a perception model").hexdigest()})
        assert not caplog.records
        _check_perception(cfg, {"perception_sha256": "0" * 64})
    assert len(caplog.records) == 1 and "may mean something else" in caplog.records[0].getMessage()


def test_the_commanded_previous_action_reads_the_ik_command_and_reports_a_bad_one(bus, session, model_file):
    """``--core.previous-action commanded``: the service subscribes to the ik's joint command; a valid one keeps the
    targets flowing, a NaN one is a ``bad_joint_command`` error event and never stops or corrupts them."""
    keys = Keys("policycmd")
    bus.start("policy", "--model", str(model_file), "--core.previous-action", "commanded",
              env={"COBOTGUARD_ROBOT": "policycmd"})
    watch, feed = Watch(session, keys), Feed(session, keys)
    pub = session.declare_publisher(keys.joint_command)

    def command(q):
        jc = M.JointCommand(controller="ik")
        jc.q_rad.extend(list(q))
        return M.stamp(jc, 1).SerializeToString()

    try:
        wait_alive(session, keys, ["policy"], timeout_s=60)
        wait_until(lambda: watch.targets_since(0), 15, what="policy targets")
        for _ in range(25):
            pub.put(command(HOME + 0.05))
            time.sleep(0.02)
        t_bad = time.monotonic()
        pub.put(command([np.nan] * 6))
        wait_until(lambda: watch.events_since(t_bad, "bad_joint_command"), 5, what="a bad_joint_command event")
        e = watch.events_since(t_bad, "bad_joint_command")[0]
        assert e["level"] == "error" and e["service"] == "policy" and "JointCommand.q_rad" in e["message"]
        t_after = time.monotonic()
        wait_until(lambda: len(watch.targets_since(t_after)) > 5, 5, what="targets after the bad command")
        for m in watch.targets_since(t_after):
            assert np.all(np.isfinite(m.q_rad)) and np.all(np.abs(np.array(m.q_rad) - HOME) <= BOUND + 1e-6)
    finally:
        pub.undeclare()
        feed.close()
        watch.close()
        bus.stop("policy")
