"""The perception core without Zenoh (``cobotguard.perception.core``): outputs, the recurrence against the network
unrolled by hand, unknown critic on stale depth or joints, rejected frames, the proprioception it builds."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from cobotguard.control.observation import CommandState, Stamped, command_from_state  # noqa: E402
from cobotguard.geometry import rpy_to_matrix  # noqa: E402
from cobotguard.interface import messages as M  # noqa: E402
from cobotguard.interface.commands import Goal, Tool  # noqa: E402
from cobotguard.learn.perception import PerceptionNet, load_model, proprio_vector, save_model  # noqa: E402
from cobotguard.perception import grid, reference  # noqa: E402
from cobotguard.perception.core import (  # noqa: E402
    UNKNOWN_CRITIC,
    PerceptionCore,
    PerceptionCoreConfig,
    PerceptionInputs,
    deploy_stride,
)
from cobotguard.perception.frame import CameraFrame  # noqa: E402
from cobotguard.robot.kinematics import tcp_pose  # noqa: E402
from cobotguard.robot.table import INDY7  # noqa: E402
from cobotguard.scenario import load_scenario  # noqa: E402
from cobotguard.sim.camera import DepthCamera  # noqa: E402
from cobotguard.sim.world import SimWorld  # noqa: E402

DT = 0.02
PERIOD = 1 / 15
Q = np.array(INDY7.q_home_rad)
GOAL = CommandState(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, np.pi)), "protective", Tool((0.08, 0.14, 0.1), (0, 0, 0.05)))


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "perception.pt"
    save_model(path, PerceptionNet(), {"camera_stride": 4, "iterations": 0})
    return path


@pytest.fixture(scope="module")
def frames():
    """Two depth frames of the static_center cell from the sim camera (424 x 240), as the bus delivers them."""
    world = SimWorld(load_scenario("static_center"))
    cam = DepthCamera.with_resolution(424, 240)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(2):
        model, data = world.snapshot()
        msg = cam.to_message(cam.render_data(model, data, rng), 0, time.time_ns())
        out.append(CameraFrame.from_message(M.decode_stream("depth", msg.SerializeToString())))
        world.step(0.1)
    return out


def make_core(model_file, **cfg) -> PerceptionCore:
    torch.set_num_threads(1)
    model, info = load_model(model_file)
    return PerceptionCore(model, reference.voxelize, PerceptionCoreConfig(**cfg), info)


def at(frame: CameraFrame, wall_ns: int) -> CameraFrame:
    return replace(frame, origin_stamp_ns=wall_ns)


class Clock:
    """Drives a core like the shell: a tick every 20 ms, a frame every 3rd tick (16.7 Hz), joint state each tick."""

    def __init__(self, core: PerceptionCore, frames, command: CommandState = GOAL):
        self.core, self.frames, self.command = core, frames, command
        self.t, self.wall0, self.k = 0.0, time.time_ns(), 0
        self.depth: Stamped | None = None

    def tick(self, frame: bool | None = None, q=Q, joints: bool = True):
        wall = self.wall0 + int(self.t * 1e9)
        if frame if frame is not None else self.k % 3 == 0:
            self.depth = Stamped(at(self.frames[self.k // 3 % len(self.frames)], wall - 5_000_000), self.t)
        out = self.core.step(PerceptionInputs(self.t, wall, self.depth, Stamped(q, self.t) if joints else None,
                                              self.command))
        self.t += DT
        self.k += 1
        return out


def test_outputs_shapes_ranges_and_origin(model_file, frames):
    clock = Clock(make_core(model_file), frames)
    out = clock.tick()
    assert not out.unknown and out.new_frame and out.reason == ""
    assert out.origin_stamp_ns == clock.depth.value.origin_stamp_ns
    assert out.voxels.shape == INDY7.workspace.dims and out.voxels.dtype == np.uint8
    assert set(np.unique(out.voxels)) <= set(grid.STATES) and (out.voxels == grid.OCCUPIED).any()
    np.testing.assert_array_equal(out.voxels, reference.voxelize(frames[0].strided(4)))  # the training stride
    assert out.occupancy.shape == INDY7.workspace.dims and out.occupancy.dtype == np.float32
    assert np.all((out.occupancy >= 0) & (out.occupancy <= 1))
    assert out.latent.shape == (128,) and np.isfinite(out.latent).all()
    assert all(0.0 <= v <= 1.0 for v in out.critic)
    assert [e[1] for e in out.events] == ["critic_known"]
    assert not clock.tick().new_frame


def _manual(model, vox_seq, prop):
    """The network unrolled by hand as the training loop feeds it: the prediction fed back every tick."""
    prev = torch.zeros((1, *INDY7.workspace.dims))
    out = []
    with torch.inference_mode():
        for vox in vox_seq:
            latent, logits, critic = model(vox, prev, prop)
            prev = torch.sigmoid(logits)
            out.append((critic[0].numpy(), prev[0].numpy()))
    return out


def test_tick_recurrence_is_the_training_loop(model_file, frames):
    core = make_core(model_file)
    assert core.recurrence == "tick"  # the model file names none: the trainer's own way
    with torch.no_grad():  # an untrained network barely reads its memory: make it count, so feeding it back shows
        core.model.encoder[0].weight[:, 1] *= 30.0
    clock = Clock(core, frames)
    outs = [clock.tick() for _ in range(7)]
    vox = [torch.from_numpy(grid.occupied(o.voxels)).float()[None] for o in outs]
    expected = _manual(core.model, vox, core.proprio(GOAL))
    for o, (critic, occ) in zip(outs, expected):
        np.testing.assert_allclose(o.critic, critic, atol=1e-6)
        np.testing.assert_allclose(o.occupancy, occ, atol=1e-6)
    # the memory advances every tick: tick 1 has tick 0's frame and proprioception, but tick 0's prediction to read
    assert not outs[1].new_frame and np.abs(outs[0].occupancy - outs[1].occupancy).max() > 1e-3


def test_frame_recurrence_encodes_once_per_frame(model_file, frames):
    core = make_core(model_file, recurrence="frame")
    with torch.no_grad():
        core.model.encoder[0].weight[:, 1] *= 30.0
    calls = []
    encode = core.model.encode
    core.model.encode = lambda *a, **k: calls.append(1) or encode(*a, **k)
    clock = Clock(core, frames)
    outs = [clock.tick() for _ in range(7)]  # frames at ticks 0, 3, 6
    assert len(calls) == 3 and [o.new_frame for o in outs] == [True, False, False] * 2 + [True]
    # between frames only the proprioception changes: the same q and command give the same outputs
    np.testing.assert_array_equal(outs[1].occupancy, outs[2].occupancy)
    assert outs[1].critic == outs[2].critic
    # with the memory read at the frame: frame 2 sees tick 2's prediction, not zeros
    m, prop = core.model, core.proprio(GOAL)
    with torch.inference_mode():
        v0 = torch.from_numpy(grid.occupied(outs[0].voxels)).float()[None]
        _, logits, _ = m.head(m.encode(v0, torch.zeros_like(v0)), prop)
        v3 = torch.from_numpy(grid.occupied(outs[3].voxels)).float()[None]
        _, logits, critic = m.head(m.encode(v3, torch.sigmoid(logits)), prop)
    np.testing.assert_allclose(outs[3].critic, critic[0].numpy(), atol=1e-6)
    # a moving arm changes the outputs between frames (the head runs every tick)
    assert clock.tick(q=Q + 0.3).critic != outs[6].critic
    # the split network is the whole network
    with torch.inference_mode():
        a, b = m(v0, v0 * 0.5, prop), m.head(m.encode(v0, v0 * 0.5), prop)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y)


def test_no_depth_for_two_periods_makes_the_critic_unknown(model_file, frames):
    core = make_core(model_file)
    clock = Clock(core, frames)
    first = core.step(PerceptionInputs(0.0, time.time_ns(), None, Stamped(Q, 0.0), GOAL))
    assert first.unknown and first.critic == UNKNOWN_CRITIC and first.reason == "no depth frame yet"
    assert first.voxels is first.occupancy is first.latent is None and not first.events
    clock.tick(frame=True)
    outs = [clock.tick(frame=False) for _ in range(10)]  # 20 .. 200 ms after the frame
    ages = [DT * (k + 1) for k in range(10)]
    for age, o in zip(ages, outs):
        assert o.unknown == (age > 2 * PERIOD + 1e-9), age
    lost = [o for o in outs if o.events]
    assert len(lost) == 1 and lost[0].events[0][:2] == ("warn", "critic_unknown") and "no depth frame" in \
        lost[0].reason
    assert outs[-1].critic == UNKNOWN_CRITIC and outs[-1].latent is None
    back = clock.tick(frame=True)
    assert not back.unknown and back.events[0][1] == "critic_known"
    # stale joint state is unknown too
    assert clock.tick(frame=False, joints=False).unknown is False  # 20 ms: within joint_timeout_s
    for _ in range(5):
        out = clock.tick(joints=False)
    assert out.unknown and "no joint state" in out.reason


def test_stale_and_out_of_order_frames_are_rejected_once(model_file, frames):
    core = make_core(model_file)
    wall = time.time_ns()
    old = Stamped(at(frames[0], wall - int(0.2e9)), 0.0)  # 200 ms old > 2 periods (133 ms)
    out = core.step(PerceptionInputs(0.0, wall, old, Stamped(Q, 0.0), GOAL))
    assert out.unknown and [e[:2] for e in out.events] == [("error", "stale_depth")] and "200 ms old" in \
        out.events[0][2]
    out = core.step(PerceptionInputs(0.02, wall + int(0.02e9), old, Stamped(Q, 0.02), GOAL))
    assert out.unknown and not out.events  # the same frame is judged once
    good = Stamped(at(frames[0], wall), 0.03)
    assert not core.step(PerceptionInputs(0.04, wall + int(0.04e9), good, Stamped(Q, 0.04), GOAL)).unknown
    earlier = Stamped(at(frames[1], wall - 1000), 0.05)
    out = core.step(PerceptionInputs(0.06, wall + int(0.06e9), earlier, Stamped(Q, 0.06), GOAL))
    assert [e[1] for e in out.events] == ["stale_depth"] and "not after" in out.events[0][2]
    assert out.origin_stamp_ns == wall and core.frames == 1 and core.rejected == 2


def test_proprioception_goal_history_and_command(model_file, frames):
    core = make_core(model_file)
    clock = Clock(core, frames, CommandState())  # no goal
    for k in range(2):
        clock.tick(q=Q + 0.01 * k)
    # newest first, the first state repeated until there are three (as an episode starts in training)
    np.testing.assert_allclose(np.stack(core._q_hist), np.stack([Q + 0.01, Q, Q]))
    T = tcp_pose(Q + 0.01)

    def expected(goal_p, goal_R, protective, tool):
        t = lambda a: torch.as_tensor(np.asarray(a, np.float32))[None]  # noqa: E731
        return proprio_vector(t(np.stack([Q + 0.01, Q, Q])), t(goal_p), t(goal_R), torch.tensor([protective]),
                              t(tool.size), t(tool.offset))

    torch.testing.assert_close(core.proprio(CommandState()), expected(T[:3, 3], T[:3, :3], False, Tool()))
    stopped = replace(GOAL, stopped=True)  # stopped: the arm holds where it is, as without a goal
    torch.testing.assert_close(core.proprio(stopped), expected(T[:3, 3], T[:3, :3], True, GOAL.tool))
    torch.testing.assert_close(core.proprio(GOAL), expected(GOAL.goal.position, rpy_to_matrix(GOAL.goal.rpy), True,
                                                            GOAL.tool))


def test_command_from_state():
    assert command_from_state(None) == CommandState()
    cs = {"goal": {"position": [0.5, 0.2, 0.3], "rpy": [3.0, 0.0, 0.0]}, "mode": "protective",
          "tool": {"size": [0.1, 0.14, 0.1], "offset": [0, 0, 0.05]}, "stopped": False}
    c = command_from_state(cs)
    assert c.goal == Goal((0.5, 0.2, 0.3), (3.0, 0.0, 0.0)) and c.mode == "protective" and c.tool.size[0] == 0.1
    c = command_from_state({"goal": None, "mode": None, "tool": None, "stopped": True})
    assert c == CommandState(stopped=True)


def test_a_broken_model_reports_unknown_never_safe(model_file, frames):
    core = make_core(model_file)
    with torch.no_grad():
        core.model.critic[-1].bias.fill_(float("nan"))
    out = Clock(core, frames).tick()
    assert out.unknown and out.critic == UNKNOWN_CRITIC and "bad_model_output" in [e[1] for e in out.events]


def test_config_validation_and_model_stride(model_file):
    with pytest.raises(ValueError, match="recurrence"):
        PerceptionCoreConfig(recurrence="sometimes")
    with pytest.raises(ValueError):
        PerceptionCoreConfig(unknown_after_periods=0)
    assert make_core(model_file).stride == 4 and make_core(model_file, camera_stride=2).stride == 2
    # the trainer's fractional stride is no pixel subset: it was tuned to full frames, so every pixel
    assert [deploy_stride(s) for s in (None, 1, 1.5, 2.0, 3, 4)] == [1, 1, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="camera_stride"):
        deploy_stride(0.5)
    model, _ = load_model(model_file)
    assert PerceptionCore(model, reference.voxelize, train_info={"recurrence": "frame"}).recurrence == "frame"
    with pytest.raises(ValueError, match="recurrence"):
        PerceptionCore(model, reference.voxelize, train_info={"recurrence": "never"})


def test_one_tick_latency_figure(model_file, frames, capsys):
    """A figure, not a limit (bench/perception_service.py measures it properly): the compute of one tick."""
    core = make_core(model_file)
    clock = Clock(core, frames)
    for _ in range(6):
        clock.tick()
    ts = {True: [], False: []}
    for _ in range(60):
        t0 = time.perf_counter()
        out = clock.tick()
        ts[out.new_frame].append(1e3 * (time.perf_counter() - t0))
    with capsys.disabled():
        print(f"\n[perception core] one tick on this CPU, 1 torch thread: p50 {np.median(ts[False]):.2f} ms between "
              f"frames, {np.median(ts[True]):.2f} ms with a frame (numpy reference voxelizer)")
