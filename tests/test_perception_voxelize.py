"""The deploy voxelizer (Warp, ``cobotguard.perception``): hand-computed grids, cell-for-cell equality with the
numpy reference on random and hand-built frames, and agreement with the training sim's torch voxelizer on the
same frames (``training/cobotguard_train/sim/camera.py`` ``voxelize``, ``labels.py`` ``occluded``)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from cobotguard.interface import messages as M
from cobotguard.perception import reference
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.grid import FREE, OCCUPIED, UNKNOWN
from cobotguard.robot.table import INDY7
from cobotguard.sim.camera import fill_depth_frame

pytest.importorskip("warp")
from cobotguard.perception.voxelize import Voxelizer, VoxelizerConfig, blank_frame, workspace_window  # noqa: E402

WS = INDY7.workspace
DIMS = WS.dims
# A camera 2 m above the workspace centre looking straight down: optical x = base x, y = -base y, z = -base z.
# 100 x 100 px, fx = fy = 100: a pixel covers <= 2 cm of the workspace, every column of cells gets points.
DOWN_R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
DOWN_P = np.array([0.5, 0.0, 2.0])


def down_frame(depth_mm: np.ndarray, min_range_m: float = 0.3, max_range_m: float = 3.0) -> CameraFrame:
    return CameraFrame(np.asarray(depth_mm, dtype=np.uint16), 100.0, 100.0, 49.5, 49.5, 0.001, min_range_m,
                       max_range_m, DOWN_R, DOWN_P)


def plane(depth_mm: int) -> np.ndarray:
    return np.full((100, 100), depth_mm, dtype=np.uint16)


def layers(**k_states) -> np.ndarray:
    """Expected grid from per-layer states: ``layers(default=UNKNOWN, k6=OCCUPIED, ...)``."""
    g = np.full(DIMS, k_states.pop("default"), dtype=np.uint8)
    for name, s in k_states.items():
        g[:, :, int(name[1:])] = s
    return g


@pytest.fixture(scope="module")
def vox() -> Voxelizer:
    v = Voxelizer(VoxelizerConfig(device="cpu"))
    v.warmup((100, 100))
    return v


@pytest.fixture(scope="module", params=["cpu", "cuda"])
def vox_dev(request, vox) -> Voxelizer:
    """The voxelizer on each device: the kernels' maths is checked on CUDA too where there is one."""
    import warp as wp

    if request.param == "cpu":
        return vox
    if not wp.is_cuda_available():
        pytest.skip("no CUDA device here: the CUDA kernels are checked where one is")
    v = Voxelizer(VoxelizerConfig(device=request.param))
    v.warmup((100, 100))
    return v


def both(vox: Voxelizer, frame: CameraFrame) -> np.ndarray:
    """Both implementations on ``frame``; they must agree exactly, whichever way the kernel splits the rows."""
    ref = reference.voxelize(frame)
    for cols in (0, 1, 7):  # auto (a whole row per thread on the CPU), a thread per pixel (as on CUDA), spans
        out = Voxelizer(replace(vox.cfg, cols_per_thread=cols)).voxelize(frame) if cols else vox.voxelize(frame)
        assert out.dtype == np.uint8 and out.shape == DIMS
        np.testing.assert_array_equal(out, ref, err_msg=f"warp (cols_per_thread={cols}) != numpy reference")
    return ref


# ------------------------------------------------------------------ hand-built frames, hand-computed grids
# The plane z_base = 0.325 (the middle of layer k = 6) is at depth 2.0 - 0.325 = 1.675 m.
HAND = {
    # layer 6 holds the points, the cells above it are seen through, the ones below it are hidden
    "plane": (down_frame(plane(1675)), layers(default=UNKNOWN, k6=OCCUPIED, k7=FREE, k8=FREE, k9=FREE, k10=FREE,
                                             k11=FREE)),
    "no returns": (down_frame(plane(0)), layers(default=UNKNOWN)),
    # the table plane 0.2 m below the workspace: nothing inside, every cell seen through
    "points below the workspace": (down_frame(plane(2200)), layers(default=FREE)),
    # a plane above the workspace (z_base = 0.8): nothing inside, every cell hidden behind it
    "points above the workspace": (down_frame(plane(1200)), layers(default=UNKNOWN)),
    # returns beyond max_range are no returns
    "max range": (down_frame(plane(1675), max_range_m=1.6), layers(default=UNKNOWN)),
    # cell centres nearer than min_range (k = 10: 1.475 m, k = 11: 1.425 m) are not seen
    "min range": (down_frame(plane(1675), min_range_m=1.5),
                  layers(default=UNKNOWN, k6=OCCUPIED, k7=FREE, k8=FREE, k9=FREE)),
}


def single_point() -> tuple[CameraFrame, np.ndarray]:
    """One return, pixel (row 48, column 51) at 1.675 m: the point (0.5 + 1.675 * 0.015, 1.675 * 0.015, 0.325)
    = (0.5251, 0.0251, 0.325) is in cell (6, 10, 6), centre (0.525, 0.025, 0.325). The centres of (6, 10, k > 6)
    are in front of it and project to the same pixel (column 49.5 + 2.5 / depth in [51.04, 51.25], row
    49.5 - 2.5 / depth in [47.75, 47.96] for depths 1.425 .. 1.625 m): seen. All else: no return, unknown."""
    depth = plane(0)
    depth[48, 51] = 1675
    g = np.full(DIMS, UNKNOWN, dtype=np.uint8)
    g[6, 10, 6] = OCCUPIED
    g[6, 10, 7:] = FREE
    return down_frame(depth), g


@pytest.mark.parametrize("name", [*HAND, "single point"])
def test_hand_built_frames(vox_dev, name):
    frame, expected = single_point() if name == "single point" else HAND[name]
    np.testing.assert_array_equal(both(vox_dev, frame), expected)


def test_points_hand_computed():
    frame, _ = single_point()
    np.testing.assert_allclose(reference.points(frame), [[0.5 + 1.675 * 0.015, 1.675 * 0.015, 0.325]], atol=1e-6)


def test_a_point_on_a_cell_face_lands_in_the_same_cell_in_both(vox_dev):
    # z_base = 2.0 - 1.7 = 0.3 is the face between layers 5 and 6: float32 rounding decides, identically in both
    g = both(vox_dev, down_frame(plane(1700)))
    assert (g == OCCUPIED).any()


# ------------------------------------------------------------------ random frames
def random_frame(rng: np.random.Generator, h: int, w: int, zero_fraction: float) -> CameraFrame:
    """A camera somewhere around the workspace looking at its centre (random roll), random intrinsics, depths
    uniform over [0.1, 4] m with some pixels 0 (no return)."""
    target = np.asarray(WS.lower_m) + rng.uniform(0.2, 0.8, 3) * (np.asarray(WS.upper_m) - np.asarray(WS.lower_m))
    p = target + rng.normal(size=3) / 1.5 * rng.uniform(0.8, 2.0)
    z = (target - p) / np.linalg.norm(target - p)
    x = np.cross(z, rng.normal(size=3))
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    f = rng.uniform(0.5, 1.2) * w
    depth = rng.uniform(100, 4000, (h, w)).astype(np.uint16)
    depth[rng.random((h, w)) < zero_fraction] = 0
    return CameraFrame(depth, f, f * rng.uniform(0.95, 1.05), rng.uniform(0.4, 0.6) * w, rng.uniform(0.4, 0.6) * h,
                       0.001, rng.uniform(0.1, 0.5), rng.uniform(2.0, 4.0), R, p)


@pytest.mark.parametrize("seed", range(6))
def test_random_frames_match_the_reference(vox_dev, seed):
    rng = np.random.default_rng(seed)
    h, w = ((60, 106), (240, 424), (37, 53))[seed % 3]
    g = both(vox_dev, random_frame(rng, h, w, zero_fraction=(0.0, 0.3)[seed % 2]))
    assert len(np.unique(g)) >= 2  # the frame exercises more than one state


def test_no_pixel_outside_the_window_holds_a_workspace_point():
    partial = 0
    for seed in range(40):
        frame = random_frame(np.random.default_rng(seed), 120, 160, zero_fraction=0.0)
        v0, v1, u0, u1 = workspace_window(frame, WS)
        partial += (v1 - v0) * (u1 - u0) < 120 * 160
        inside = np.zeros(frame.shape, dtype=bool)
        inside[v0:v1, u0:u1] = True
        cut = replace(frame, depth_raw=np.where(inside, frame.depth_raw, 0).astype(np.uint16))
        np.testing.assert_array_equal(reference.voxelize(cut) == OCCUPIED, reference.voxelize(frame) == OCCUPIED)
    assert partial >= 10  # most cameras see the workspace from outside: the window is smaller than the image


def test_a_camera_inside_the_workspace(vox):
    # corners behind the camera: the window is the whole image. The plane at z = 0.5 - 0.375 = 0.125 fills the
    # middle of layer 2; only layer 3 (centre depth 0.325 m) is in front of it and beyond min_range (0.3 m).
    frame = replace(down_frame(plane(375)), p_base_cam_m=np.array([0.5, 0.0, 0.5]))
    assert workspace_window(frame, WS) == (0, 100, 0, 100)
    g = both(vox, frame)
    assert (g[:, :, 2] == OCCUPIED).sum() == 8 * 8  # +-50 px at 0.375 m: +-0.19 m around (0.5, 0) -> 8 x 8 cells
    assert (g[:, :, 3] == FREE).any() and not (g[:, :, 4:] == FREE).any()


def test_a_depth_frame_message_decodes_to_the_same_grid(vox):
    cam = replace(INDY7.camera, width_px=106, height_px=60)
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.2, 2.5, (60, 106)).astype(np.float32)
    msg = M.decode_stream("depth", fill_depth_frame(M.DepthFrame(), depth, cam, 3, 1234).SerializeToString())
    frame = CameraFrame.from_message(msg)
    assert frame.origin_stamp_ns == 1234 and frame.shape == (60, 106)
    np.testing.assert_allclose(frame.R_base_cam, cam.R_base_cam(), atol=1e-12)
    both(vox, frame)


@pytest.mark.parametrize("field, value", [("fx", 0.0), ("fy", float("nan")), ("depth_scale_m", -1.0),
                                          ("max_range_m", 0.1), ("q_base_cam_wxyz", [0.0, 0.0, 0.0, 0.0]),
                                          ("p_base_cam_m", [0.0, 1.0]), ("data", b"\x00" * 7)])
def test_bad_depth_frames_are_decode_errors(field, value):
    msg = fill_depth_frame(M.DepthFrame(), np.ones((60, 106), np.float32), replace(INDY7.camera, width_px=106,
                                                                                  height_px=60), 0)
    if isinstance(value, list):
        getattr(msg, field)[:] = value
    else:
        setattr(msg, field, value)
    with pytest.raises(M.DecodeError):
        CameraFrame.from_message(msg)


def test_a_frame_needs_a_proper_rotation():
    frame, _ = single_point()
    for R in (np.diag([1.0, 1.0, -1.0]), 2 * np.eye(3), np.eye(2)):  # a reflection, not orthonormal, wrong shape
        with pytest.raises(M.DecodeError, match="rotation"):
            replace(frame, R_base_cam=R)


def test_config_is_validated():
    for bad in ("gpu", "cuda:x", "CPU"):
        with pytest.raises(ValueError, match="device"):
            VoxelizerConfig(device=bad)
    with pytest.raises(ValueError, match="cols_per_thread"):
        VoxelizerConfig(cols_per_thread=-1)


def test_cuda_without_a_gpu_is_a_clear_error():
    import warp as wp

    if wp.is_cuda_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(ValueError, match="no CUDA device"):
        Voxelizer(VoxelizerConfig(device="cuda"))


def test_warmup_runs_the_kernels():
    assert workspace_window(blank_frame((24, 32)), WS) == (0, 24, 0, 32)  # so mark_points is launched too
    v = Voxelizer()
    v.warmup((24, 32))
    assert v._shape == (24, 32)  # buffers for the announced size are in place
    assert (v._states.numpy() == UNKNOWN).all()  # classify ran: a blank frame leaves nothing seen


def test_warp_is_imported_by_the_voxelizer_only():
    code = ("import sys; import cobotguard.perception.voxelize, cobotguard.perception.reference, "
            "cobotguard.perception.grid, cobotguard_train.sim.env, cobotguard_train.collect; "
            "assert 'warp' not in sys.modules, 'warp imported'; "
            "from cobotguard.perception.voxelize import Voxelizer; Voxelizer(); assert 'warp' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)


# ------------------------------------------------------------------ against the training sim's torch voxelizer
def training_grid(depth_m, o, R, rays, camera, stride, cfg):
    """The training sim's observation of one frame, as cell states: its ``voxels`` (occupied) and its ``occluded``
    label, both evaluated on the measured depth and the calibrated pose that the deploy path gets."""
    import torch
    from cobotguard_train.sim import camera as tcam
    from cobotguard_train.sim import labels

    E = depth_m.shape[0]
    occ = tcam.voxelize(depth_m, o.expand(E, 3), R.expand(E, 3, 3), rays, cfg.workspace_lower_m, cfg.voxel_m,
                        cfg.grid_dims)
    hidden = labels.occluded(depth_m, o.expand(E, 3), R.expand(E, 3, 3), labels.voxel_centres(cfg), camera, stride,
                             cfg.voxel_m, cfg.grid_dims)
    return torch.where(occ > 0, OCCUPIED, torch.where(hidden, UNKNOWN, FREE)).to(torch.uint8).numpy()


@pytest.mark.parametrize("stride", [4, 1])
def test_agrees_with_the_training_voxelizer(vox, stride):
    """Rendered frames of the training sim (random scenes, robot, tool, sensor noise and dropout), quantised to the
    bus's uint16 mm: the same depth image and camera pose go to both. Stride 4 (106 x 60) is what training
    renders by default, stride 1 the sim camera's full 424 x 240."""
    torch = pytest.importorskip("torch")
    from cobotguard_train.sim.config import CameraConfig, TaskConfig
    from cobotguard_train.sim.env import BatchedSim

    cfg = TaskConfig(camera=CameraConfig(stride=stride))
    sim = BatchedSim(cfg, 4 if stride == 4 else 2)
    state = sim.reset(torch.Generator().manual_seed(stride))
    H, W = sim.rays.height, sim.rays.width
    cam = replace(sim.camera, width_px=W, height_px=H)  # intrinsics of the strided image: fx / s, (cx + .5) / s - .5
    msgs = [fill_depth_frame(M.DepthFrame(), d.numpy(), cam, i) for i, d in enumerate(state.depth)]
    frames = [CameraFrame.from_message(m) for m in msgs]
    depth_q = torch.from_numpy(np.stack([f.depth_raw.astype(np.float32) * np.float32(f.depth_scale_m)
                                         for f in frames]))
    theirs = training_grid(depth_q, sim.cam_pos0, sim.cam_R0, sim.rays, sim.camera, stride, cfg)
    ours = np.stack([vox.voxelize(f) for f in frames])
    for name, a, b in (("cells", ours, theirs), ("occupied", ours == OCCUPIED, theirs == OCCUPIED),
                       ("unknown", ours == UNKNOWN, theirs == UNKNOWN)):
        agree = (a == b).mean()
        assert agree >= 0.99, f"{name}: deploy and training agree on {agree:.4f} of the cells"
    assert (theirs == OCCUPIED).mean() > 0.02 and (theirs == FREE).mean() > 0.1  # the frames show something



def test_bench_script_runs(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "bench/voxelize.py", "--frames", "3", "--ref-frames", "1", "--sizes", "64x48",
                        "--json", str(out)], capture_output=True, text=True, timeout=300,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert "| 64x48 | cpu |" in r.stdout and "load average" in r.stdout and "| True |" in r.stdout
    assert json.loads(out.read_text())["rows"][0]["grids_equal"] is True


@pytest.mark.slow  # ~9 s of CPU (three 424 x 240 renders); test_agrees_with_the_training_voxelizer is the check
def test_parity_bench_script_runs():
    pytest.importorskip("torch")
    r = subprocess.run([sys.executable, "bench/voxelize_parity.py", "--envs", "1"], capture_output=True, text=True,
                       timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.startswith("| 106x60 |")]
    assert len(rows) == 2 and rows[0].split("|")[4].strip() == "0"  # table 1: no cell differs


def test_strided_frames_see_what_the_training_sim_renders_at_that_stride(vox):
    """A full-resolution render, every 3rd pixel (odd: the training sim's block-centre rays exactly), against the
    training sim rendering at stride 3; noise-free, so both cast the very same rays (the mm quantisation of the
    bus frame is all that differs)."""
    torch = pytest.importorskip("torch")
    from cobotguard_train.sim.config import CameraConfig, TaskConfig
    from cobotguard_train.sim.env import BatchedSim

    clean = dict(noise_base_m=(0.0, 0.0), noise_quad_per_m=(0.0, 0.0), dropout=(0.0, 0.0), depth_quantum_m=0.0)
    full = BatchedSim(TaskConfig(camera=CameraConfig(stride=1, **clean)), 2)
    strided = BatchedSim(TaskConfig(camera=CameraConfig(stride=3, **clean)), 2)
    # the tool box is volumetric and random (tool_fill: where a ray stops inside it), so leave it out
    state = full.reset(torch.Generator().manual_seed(3))
    state = full.observe(state.replace(tool_fill=torch.zeros(2)))
    theirs = strided.observe(state).voxels.numpy()
    for e in range(2):
        frame = CameraFrame.from_message(fill_depth_frame(M.DepthFrame(), state.depth[e].numpy(), full.camera, e))
        sub = frame.strided(3)
        assert sub.shape == (strided.rays.height, strided.rays.width)
        agree = ((vox.voxelize(sub) == OCCUPIED) == (theirs[e] > 0)).mean()
        assert agree >= 0.995, agree
    with pytest.raises(ValueError):
        frame.strided(0)
