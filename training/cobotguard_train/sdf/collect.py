"""The learned SDF's data: obstacle clusters as the deployed convex-hull perception sees them in the MuJoCo sim,
with the analytic signed distance and normal of the obstacle each one is of (numpy, MuJoCo, scipy; CPU).

Per scene ``s`` (its generator ``default_rng([seed, s])``, so every scene, and every shard, is reproducible
alone):

1. ``cobotguard.scenario.random_upright_obstacles``: 1-4 upright boxes and cylinders on the table inside the
   workspace (bench/hull_timing.py's scenes: footprints 6-12 cm, heights 15-35 cm, >= 6 cm apart; the sim has no
   other shapes, ``cobotguard.scenario.SHAPES``);
2. :func:`random_arm`: the arm at a random joint configuration within its limits, its collision spheres above
   the table and clear of the obstacles, so that it hides parts of them as it does in use;
3. one frame of the sim service's camera and sensor model (``SimDepthFeed``), then ``hull.obstacle_points`` and
   ``hull.clusters`` with the default ``HullConfig``: the deploy pipeline, unchanged;
4. each cluster matched to the obstacle whose analytic |SDF| has the smallest median over the cluster's points;
   dropped as ambiguous when that median exceeds ``match_tol_m`` (arm remnants, two obstacles merged into one
   cluster) or more than ``merged_fraction`` of its points lie nearer another obstacle;
5. per kept cluster: ``sample_cluster`` -> (origin x_c, ``SDF_POINTS`` points), and ``queries`` query points, half
   on the true surface (the bottom face, on the table, left out) plus isotropic noise N(0, s^2), s ~ U(1, 3 cm)
   per point, half uniform in a +-``box_m`` cube around x_c; all clipped to z >= the table top (the arm never
   queries below it). Labels: the matched obstacle's signed distance and outward normal
   (``control.distance.obstacle_distance``; the other obstacles ignored, the field is per object), and the
   baseline's, the cluster's completed convex hull (``hull.cluster_hull``, ``control.distance.hull_distance``).

Shards ``shard_00000.npz`` ... of ``scenes_per_shard`` scenes each, written atomically; a rerun skips the shards
that exist (the manifest must match the settings). Arrays per shard, C clusters, Q queries, lengths in metres,
points relative to x_c unless named otherwise: ``scene`` (C,), ``shape`` (C,) 0 box / 1 cylinder, ``size`` (C, 3)
(box: full extents; cylinder: radius, height, 0), ``center`` (C, 3) and ``yaw`` (C,) in base, ``origin`` (C, 3)
in base, ``points`` (C, SDF_POINTS, 3), ``cloud`` (sum n_i, 3) every point of the clusters, ``cloud_offsets``
(C + 1,), ``query`` (C, Q, 3), ``sdf`` (C, Q), ``normal`` (C, Q, 3), ``hull_sdf`` (C, Q), ``hull_normal``
(C, Q, 3); float32 but ``origin``, ``center``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from cobotguard.control.distance import hull_distance, obstacle_distance
from cobotguard.eval_camera import SimDepthFeed
from cobotguard.learn.sdf import SDF_POINTS, sample_cluster
from cobotguard.perception.hull import HullConfig, RobotMask, cluster_hull, clusters, hull_obstacle, obstacle_points
from cobotguard.robot.kinematics import link_transforms
from cobotguard.robot.table import INDY7
from cobotguard.scenario import Obstacle, random_upright_obstacles
from cobotguard.sim.world import SimWorld
from tqdm import tqdm

DATA_FORMAT = "cobotguard-sdf-data-v1"
SHAPE_CODE = {"box": 0, "cylinder": 1}
TABLE_Z_M = float(INDY7.table.upper_m[2])


@dataclass(frozen=True)
class SdfCollectConfig:
    """The dataset's settings (module docstring); its folder is the training run's ``data_dir``."""

    scenes: int = 2000
    scenes_per_shard: int = 100
    seed: int = 0
    queries: int = 512
    """query points per cluster (half near the surface, half in the box)"""
    box_m: float = 0.35
    """half side of the uniform query cube around x_c"""
    noise_min_m: float = 0.01
    noise_max_m: float = 0.03
    match_tol_m: float = 0.02
    merged_fraction: float = 0.1
    max_obstacles: int = 4

    def __post_init__(self) -> None:
        if self.scenes < 1 or self.scenes_per_shard < 1 or self.queries < 2 or self.max_obstacles < 1:
            raise ValueError(f"SdfCollectConfig: scenes, scenes_per_shard, max_obstacles >= 1, queries >= 2: {self}")
        if not (self.box_m > 0 and 0 <= self.noise_min_m <= self.noise_max_m and self.match_tol_m > 0
                and 0 <= self.merged_fraction < 1):
            raise ValueError(f"SdfCollectConfig: invalid lengths or fraction: {self}")


def sphere_centres(q_rad: np.ndarray, mask: RobotMask) -> np.ndarray:
    """The body's collision spheres' centres (S, 3) in base at ``q_rad`` (radii: ``mask.radius``)."""
    T = link_transforms(q_rad, mask.robot)
    R = np.stack([T[n][:3, :3] for n in mask.links])
    return np.einsum("sij,sj->si", R, mask.local) + np.stack([T[n][:3, 3] for n in mask.links])


def random_arm(rng: np.random.Generator, obstacles, mask: RobotMask, spread_rad: float = 1.2) -> np.ndarray:
    """A joint configuration (6,): home + U(-spread, spread) per joint, within the limits (less their margin),
    every collision sphere above the table and outside every obstacle (rejection; home as the last resort)."""
    robot = mask.robot
    home = np.asarray(robot.q_home_rad)
    lo = np.maximum(robot.lower_rad + robot.joint_limit_margin_rad, home - spread_rad)
    hi = np.minimum(robot.upper_rad - robot.joint_limit_margin_rad, home + spread_rad)
    for _ in range(200):
        q = rng.uniform(lo, hi)
        c = sphere_centres(q, mask)
        if (c[:, 2] - mask.radius < TABLE_Z_M).any():
            continue
        if all((obstacle_distance(c, ob)[0] > mask.radius).all() for ob in obstacles):
            return q
    return home


def surface_points(ob: Obstacle, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points (n, 3) in base uniform by area on the obstacle's surface, its bottom face (on the table)
    left out."""
    c = np.asarray(ob.position, dtype=float)
    if ob.shape == "box":
        hx, hy, hz = np.asarray(ob.size) / 2.0
        area = np.array([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy])  # -x, +x, -y, +y, +z
        face = rng.choice(5, size=n, p=area / area.sum())
        u = rng.uniform(-1.0, 1.0, size=(n, 3)) * [hx, hy, hz]
        axis = np.array([0, 0, 1, 1, 2])[face]
        sign = np.array([-1.0, 1.0, -1.0, 1.0, 1.0])[face]
        u[np.arange(n), axis] = sign * np.array([hx, hy, hz])[axis]
        cy, sy = np.cos(ob.yaw), np.sin(ob.yaw)
        local = np.stack([cy * u[:, 0] - sy * u[:, 1], sy * u[:, 0] + cy * u[:, 1], u[:, 2]], axis=1)
        return c + local
    r, h = ob.size
    top = rng.random(n) < (np.pi * r * r) / (np.pi * r * r + 2 * np.pi * r * h)
    theta = rng.uniform(0.0, 2 * np.pi, n)
    rad = np.where(top, r * np.sqrt(rng.random(n)), r)
    z = np.where(top, h / 2.0, rng.uniform(-h / 2.0, h / 2.0, n))
    return c + np.stack([rad * np.cos(theta), rad * np.sin(theta), z], axis=1)


def match(points: np.ndarray, obstacles, cfg: SdfCollectConfig) -> int | None:
    """The index of the obstacle a cluster (n, 3) is of, or None when ambiguous (module docstring, step 4)."""
    dist = np.abs(np.stack([obstacle_distance(points, ob)[0] for ob in obstacles]))  # (M, n)
    med = np.median(dist, axis=1)
    best = int(med.argmin())
    if med[best] > cfg.match_tol_m or np.mean(dist.argmin(axis=0) != best) > cfg.merged_fraction:
        return None
    return best


def queries(ob: Obstacle, origin: np.ndarray, cfg: SdfCollectConfig, rng: np.random.Generator) -> np.ndarray:
    """Query points (Q, 3) in base around a cluster's origin (module docstring, step 5)."""
    n_surf = cfg.queries // 2
    std = rng.uniform(cfg.noise_min_m, cfg.noise_max_m, size=(n_surf, 1))
    near = surface_points(ob, n_surf, rng) + std * rng.standard_normal((n_surf, 3))
    box = origin + rng.uniform(-cfg.box_m, cfg.box_m, size=(cfg.queries - n_surf, 3))
    x = np.concatenate([near, box])
    x[:, 2] = np.maximum(x[:, 2], TABLE_Z_M)
    return x


class SceneCollector:
    """One sim world, camera and robot mask reused over scenes; :meth:`collect` renders and labels one."""

    def __init__(self, cfg: SdfCollectConfig, hull_cfg: HullConfig | None = None):
        self.cfg, self.hull_cfg = cfg, hull_cfg or HullConfig()
        self.world, self.feed, self.mask = SimWorld(), SimDepthFeed(), RobotMask()

    def collect(self, s: int, obstacles: tuple[Obstacle, ...] | None = None) -> tuple[list[dict], int]:
        """Scene ``s`` (or these ``obstacles``, the arm, points and noise then drawn from scene ``s``'s generators)
        -> (its kept clusters' records, the number dropped as ambiguous)."""
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, s])
        n = int(rng.integers(1, cfg.max_obstacles + 1))
        obs = obstacles if obstacles is not None else random_upright_obstacles(n, rng)
        self.world.set_obstacles(obs)
        self.world.reset(random_arm(rng, obs, self.mask))
        self.feed.reset(int(np.random.SeedSequence([cfg.seed, s, 1]).generate_state(1)[0]))
        frame = self.feed.frame(self.world, 0.0).value
        p = obstacle_points(frame, self.world.q, self.world.tool, self.hull_cfg, self.mask)
        cam = np.asarray(frame.p_base_cam_m, dtype=float)
        out, dropped = [], 0
        for c in clusters(p, self.hull_cfg) if p is not None else []:
            k = match(c, obs, cfg)
            if k is None:
                dropped += 1
                continue
            ob = obs[k]
            origin, rel = sample_cluster(c, SDF_POINTS, rng)
            x = queries(ob, origin, cfg, rng)
            d, n = obstacle_distance(x, ob)
            hd, hn = hull_distance(x, hull_obstacle(cluster_hull(c, cam, self.hull_cfg, TABLE_Z_M), 0.0))
            size = np.zeros(3)
            size[:len(ob.size)] = ob.size
            out.append({"scene": s, "shape": SHAPE_CODE[ob.shape], "size": size, "center": np.asarray(ob.position),
                        "yaw": ob.yaw, "origin": origin, "points": rel, "cloud": (c - origin).astype(np.float32),
                        "query": (x - origin).astype(np.float32), "sdf": d, "normal": n, "hull_sdf": hd,
                        "hull_normal": hn})
        return out, dropped


def stack(records: list[dict], queries_per_cluster: int) -> dict[str, np.ndarray]:
    """Cluster records -> one shard's arrays (module docstring)."""
    f32 = np.float32
    if not records:  # a shard of scenes without a usable cluster: keep the shapes
        q = queries_per_cluster
        return {"scene": np.zeros(0, np.int32), "shape": np.zeros(0, np.int8), "size": np.zeros((0, 3), f32),
                "center": np.zeros((0, 3)), "yaw": np.zeros(0, f32), "origin": np.zeros((0, 3)),
                "points": np.zeros((0, SDF_POINTS, 3), f32), "cloud": np.zeros((0, 3), f32),
                "cloud_offsets": np.zeros(1, np.int64), "query": np.zeros((0, q, 3), f32), "sdf": np.zeros((0, q), f32),
                "normal": np.zeros((0, q, 3), f32), "hull_sdf": np.zeros((0, q), f32),
                "hull_normal": np.zeros((0, q, 3), f32)}
    out = {k: np.stack([r[k] for r in records]) for k in records[0] if k != "cloud"}
    out = {k: v if k in ("origin", "center") else v.astype(f32) for k, v in out.items()}
    out["scene"], out["shape"] = out["scene"].astype(np.int32), out["shape"].astype(np.int8)
    out["cloud"] = np.concatenate([r["cloud"] for r in records])
    out["cloud_offsets"] = np.cumsum([0] + [len(r["cloud"]) for r in records]).astype(np.int64)
    return out


def collect(cfg: SdfCollectConfig, out_dir: Path, progress: bool = True) -> dict:
    """Write (or complete) the dataset in ``out_dir``; returns its manifest (settings and counts)."""
    from cobotguard.learn.checkpoint import atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    man_path = out_dir / "manifest.json"
    settings = {"format": DATA_FORMAT, "config": asdict(cfg), "hull": asdict(HullConfig())}
    if man_path.exists():
        old = json.loads(man_path.read_text())
        if {k: old.get(k) for k in settings} != settings:
            raise ValueError(f"{out_dir}: holds a dataset of other settings ({old.get('config')}); use another folder")
    n_shards = -(-cfg.scenes // cfg.scenes_per_shard)
    todo = [k for k in range(n_shards) if not (out_dir / f"shard_{k:05d}.npz").exists()]
    collector = SceneCollector(cfg) if todo else None
    t0 = time.monotonic()
    bar = tqdm(total=cfg.scenes, initial=cfg.scenes - sum(min(cfg.scenes_per_shard, cfg.scenes - k *
                                                                cfg.scenes_per_shard) for k in todo),
               desc="sdf data", unit="scene", disable=not progress)
    counts = json.loads(man_path.read_text()).get("shards", {}) if man_path.exists() else {}
    for k in todo:
        records, dropped = [], 0
        for s in range(k * cfg.scenes_per_shard, min((k + 1) * cfg.scenes_per_shard, cfg.scenes)):
            rec, drop = collector.collect(s)
            records += rec
            dropped += drop
            bar.update(1)
        arrays = stack(records, cfg.queries)
        atomic_write(out_dir / f"shard_{k:05d}.npz", lambda f, a=arrays: np.savez(f, **a))
        counts[f"shard_{k:05d}.npz"] = {"clusters": len(records), "dropped": dropped}
        man = {**settings, "shards": counts, "collect_s_last_run": round(time.monotonic() - t0, 1)}
        atomic_write(man_path, lambda f, m=man: f.write(json.dumps(m, indent=1).encode()))
    bar.close()
    man = json.loads(man_path.read_text()) if man_path.exists() else {**settings, "shards": counts}
    man["clusters"] = sum(v["clusters"] for v in man["shards"].values())
    man["dropped"] = sum(v["dropped"] for v in man["shards"].values())
    return man


def load_shards(data_dir: Path, scenes: int, scenes_per_shard: int) -> dict[str, np.ndarray]:
    """The dataset's first ``scenes`` scenes' shards concatenated (``cloud_offsets`` made global)."""
    parts = [dict(np.load(Path(data_dir) / f"shard_{k:05d}.npz")) for k in range(-(-scenes // scenes_per_shard))]
    out = {}
    for key in parts[0]:
        if key == "cloud_offsets":
            base = np.cumsum([0] + [len(p["cloud"]) for p in parts[:-1]])
            out[key] = np.concatenate([parts[0][key][:1]] + [p[key][1:] + b for p, b in zip(parts, base)])
        else:
            out[key] = np.concatenate([p[key] for p in parts])
    return out
