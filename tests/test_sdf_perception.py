"""The learned-SDF perception variant: clusters of the sim camera's frames as tracked ReDSDF fields
(perception/sdf.py), their distances in the APF's scene query (control/distance.py), and ``cobotguard eval
--controller apf --perception sdf`` on it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from cobotguard import eval as ev  # noqa: E402
from cobotguard.control.distance import obstacle_distance, scene_distances  # noqa: E402
from cobotguard.eval_camera import SimDepthFeed  # noqa: E402
from cobotguard.learn.sdf import RedSdfNet, SdfConfig, save_sdf_model  # noqa: E402
from cobotguard.perception.sdf import SdfObstacle, SdfPerception, sdf_distances  # noqa: E402
from cobotguard.perception.tracking import HullPerception  # noqa: E402
from cobotguard.scenario import GoalPath, Obstacle, Scenario  # noqa: E402
from cobotguard.sim.world import SimWorld  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OBSTACLES = (Obstacle("box", (0.1, 0.1, 0.3), (0.55, 0.25, 0.15)),
             Obstacle("cylinder", (0.05, 0.25), (0.5, -0.3, 0.125)))


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return RedSdfNet(SdfConfig()).eval()


def _frames(n: int, velocity=(0.0, 0.0, 0.0)):
    obs = (OBSTACLES[0], Obstacle("cylinder", (0.05, 0.25), (0.5, -0.3, 0.125), velocity=velocity))
    world = SimWorld(Scenario("sdf_test", 2.0, GoalPath(((0.5, 0.0, 0.5),)), obstacles=obs), seed=0)
    feed = SimDepthFeed()
    out = []
    for k in range(n):
        world.step(1 / 15)
        feed.pacer.due_s = 0.0
        out.append((feed.frame(world, k / 15), world.q.copy()))
    return world, out


def test_each_cluster_becomes_a_tracked_field_with_the_hull_tracks(net):
    world, frames = _frames(4, velocity=(0.0, 0.2, 0.0))
    sdf, hull = SdfPerception(net), HullPerception()
    for f, q in frames:
        s = sdf.step(f.value, q, world.tool, f.stamp_s)
        h = hull.step(f.value, q, world.tool, f.stamp_s)
    assert s.ok and len(s.obstacles) == len(h.obstacles) == 2
    assert sorted(o.track_id for o in s.obstacles) == sorted(o.track_id for o in h.obstacles) == [0, 1]
    by_id = {o.track_id: o for o in h.obstacles}
    for o in s.obstacles:
        assert o.code.shape == (SdfConfig().code_dim,) and o.net is net and o.finite()
        # the field's origin is the mean of the cluster's points, a few cm from its hull's centroid
        assert np.linalg.norm(o.origin - by_id[o.track_id].centroid) < 0.06
        np.testing.assert_allclose(o.velocity, by_id[o.track_id].velocity)
    moving = max(s.obstacles, key=lambda o: o.velocity[1])
    assert moving.velocity[1] > 0.05  # the crossing cylinder's track moves
    np.testing.assert_allclose(moving.moved(0.5).origin, moving.origin + 0.5 * moving.velocity)


def test_an_unusable_frame_is_not_ok(net):
    world, frames = _frames(1)
    f = frames[0][0].value
    q = np.full(6, np.nan)
    assert not SdfPerception(net).step(f, q, world.tool, 0.0).ok


def test_scene_distances_query_the_fields_in_one_call_in_order(net):
    code = np.zeros(SdfConfig().code_dim, dtype=np.float32)
    a = SdfObstacle(np.array([0.5, 0.2, 0.2]), code, np.zeros(3), 0.0, 0, net)
    b = SdfObstacle(np.array([0.4, -0.2, 0.1]), code + 0.1, np.zeros(3), 0.0, 1, net)
    box = OBSTACLES[0]
    p = np.random.default_rng(0).uniform([0.2, -0.5, 0.0], [0.8, 0.5, 0.6], (20, 3))
    d, n = scene_distances(p, [a, box, b], table=None)
    assert d.shape == (3, 20) and n.shape == (3, 20, 3)
    d_ab, n_ab = sdf_distances(p, [a, b])
    np.testing.assert_allclose(d[[0, 2]], d_ab)
    np.testing.assert_allclose(n[[0, 2]], n_ab)
    np.testing.assert_allclose(d[1], obstacle_distance(p, box)[0])
    np.testing.assert_allclose(np.linalg.norm(n_ab, axis=2), 1.0, atol=1e-5)


def test_eval_apf_on_the_sdf_perception(net, tmp_path, capsys):
    model = tmp_path / "sdf.pt"
    save_sdf_model(model, net, {"iterations": 0})
    argv = ["--scenario", "free_space", "--controller", "apf", "--perception", "sdf", "--trials", "1",
            "--sdf-model", str(model)]
    assert ev.main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["perception"] == ["sdf"] and report["hull"]["model"]["path"] == str(model)
    assert report["trials"] == 1 and report["success_rate"] == 1.0  # no obstacle: the APF reaches the goal
    missing = ["--scenario", "free_space", "--controller", "apf", "--perception", "sdf", "--sdf-model",
               str(tmp_path / "none.pt")]
    assert ev.main(missing) == 2 and "train sdf" in capsys.readouterr().err
    # on the live services the ik loads the model and runs the fields on sensor/depth (perception.tracked_input)
    short = tmp_path / "short.yaml"
    short.write_text("name: short\nduration: 1.5\nmode: protective\n"
                     "goal_path: {waypoints: [[0.5, 0.2, 0.3]], rpy: [3.14159265, 0.0, 3.14159265]}\n"
                     "obstacles:\n  - {shape: box, size: [0.10, 0.10, 0.30], position: [0.45, -0.35, 0.15]}\n")
    live = ["--scenario", str(short), "--controller", "apf", "--perception", "sdf", "--trials", "1", "--sdf-model",
            str(model), "--realtime"]
    assert ev.main(live) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["backend"] == "live" and report["perception"] == ["sdf"] and report["collision_rate"] == 0.0
    assert report["hull"]["counts"]["frames"] >= 10, report["hull"]  # the fields computed in the ik at 15 Hz


@pytest.mark.slow
def test_the_shipped_field_keeps_apf_off_the_static_box():
    model = ROOT / "models" / "sdf.pt"
    if not model.is_file():
        pytest.skip("models/sdf.pt is not shipped in this checkout")
    report = ev.evaluate(ev.EvalArgs(scenario=("static_center",), controller="apf", perception="sdf", trials=2,
                                     seed=1000, sdf_model=model))
    assert report["collision_rate"] == 0.0, report


def test_a_baked_field_answers_as_the_net_inside_its_cube_and_moves_with_the_obstacle(net):
    """MPPI's learned-SDF input: each field baked on its 3 cm cube (``bake_fields``), looked up trilinearly
    (``distance_torch.field_sdf``) within a few mm of the net, the grid carried along the tracked velocity; outside
    the cube the border value plus the distance to it, never above the net's answer by more than the grid's error."""
    from cobotguard.control.distance_torch import field_sdf, scene_min_sdf, scene_tensors
    from cobotguard.perception.sdf import FIELD_GRID_CELL_M, FIELD_GRID_HALF_M, bake_fields

    code = np.random.default_rng(1).normal(size=SdfConfig().code_dim).astype(np.float32) * 0.1
    ob = SdfObstacle(np.array([0.5, 0.0, 0.15]), code, np.array([0.0, 0.2, 0.0]), 0.0, 3, net)
    grids = bake_fields([ob])
    n = int(round(2 * FIELD_GRID_HALF_M / FIELD_GRID_CELL_M)) + 1
    assert grids.shape == (1, n, n, n) and grids.dtype == np.float32
    p = np.random.default_rng(2).uniform(-0.6, 0.6, (1500, 3)) + ob.origin
    inside = np.all(np.abs(p - ob.origin) <= FIELD_GRID_HALF_M, axis=1)
    d_net = sdf_distances(p, [ob])[0][0]
    d_grid = field_sdf(torch.from_numpy(p), torch.from_numpy(grids[0][None]).double(), torch.from_numpy(ob.origin),
                       FIELD_GRID_HALF_M).numpy()
    assert np.abs(d_grid - d_net)[inside].max() < 0.01  # trilinear on 3 cm cells
    assert (d_grid - d_net)[~inside].max() < 0.01  # the extension outside: at most what the net says (safe side)
    scene = scene_tensors([ob], None, "cpu", torch.float64)
    assert scene.shapes == 1 and scene.field_grid.shape == (1, 1, n, n, n)
    t = torch.tensor([0.0, 0.5], dtype=torch.float64)
    d = scene_min_sdf(torch.from_numpy(p).view(1, 1, -1, 3).expand(1, 2, -1, -1).contiguous(), scene, t)[0].numpy()
    moved = ob.moved(0.5)
    in_moved = np.all(np.abs(p - moved.origin) <= FIELD_GRID_HALF_M, axis=1)
    assert np.abs(d[1] - sdf_distances(p, [moved])[0][0])[in_moved].max() < 0.01  # the field 0.1 m along y at 0.5 s
    assert np.array_equal(d[0], d_grid)
    with pytest.raises(ValueError, match="whole number"):
        bake_fields([ob], half_m=0.44, cell_m=0.03)


def test_mppi_on_learned_fields_moves_on_a_fresh_scene_and_holds_on_a_stale_one(net):
    from cobotguard.control import registry
    from cobotguard.control.mppi import MppiConfig, MppiController
    from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
    from cobotguard.control.pipeline import make_pipeline
    from cobotguard.interface.commands import Goal
    from cobotguard.perception.sdf import SdfScene
    from cobotguard.robot.table import INDY7

    assert registry.spec("mppi", "sdf").needs == {"sdf"}
    code = np.zeros(SdfConfig().code_dim, dtype=np.float32)
    scene = SdfScene((SdfObstacle(np.array([0.5, 0.3, 0.15]), code, np.zeros(3), 0.0, 0, net),), 0.0)
    home = np.asarray(INDY7.q_home_rad)
    for stamp, moves in ((0.0, True), (-0.5, False)):
        pipe = make_pipeline("mppi", perception="sdf")
        pipe.controller = MppiController(pipe.nominal, MppiConfig(samples=64), perception="sdf")
        obs = ObservationBuilder(pipe.controller.needs).build(
            0.0, CommandState(Goal((0.5, -0.2, 0.3), (np.pi, 0.0, np.pi)), "engage"), Stamped((home, None), 0.0),
            sources={"sdf": lambda stamp=stamp: Stamped(scene, stamp)})
        out = pipe.step(obs)
        assert (out.controller == "mppi") == moves and (np.abs(out.q_cmd_rad - home).max() > 1e-6) == moves, stamp


def test_the_ik_refuses_to_start_on_a_missing_or_corrupt_field_model(tmp_path, caplog):
    """Before its node opens (so it never announces itself alive): exit 2 with the reason."""
    from cobotguard.bus import BusConfig
    from cobotguard_services.ik.main import EXIT_START_FAILED, IkServiceConfig, run

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    for path, reason in ((tmp_path / "none.pt", "not found"), (bad, "not a readable torch checkpoint")):
        cfg = IkServiceConfig(controller="apf", perception="sdf", sdf_model=path)
        caplog.clear()
        assert run(cfg, BusConfig(connect=("tcp/127.0.0.1:1",))) == EXIT_START_FAILED == 2
        assert "ik cannot start" in caplog.text and reason in caplog.text, caplog.text
