"""Per-frame cost of the convex-hull perception (``cobotguard.perception.tracking.HullPerception.step``: points,
crop, robot/tool/table removal, downsampling, clustering, hulls, tracking) against the number of obstacles, on the
MuJoCo sim's camera frames (424x240, the sim service's sensor model):

    .venv/bin/python bench/hull_timing.py --obstacles 1 2 4 6 8 10 --frames 40

Each scene: ``n`` upright boxes and cylinders (footprints 6-12 cm, heights 15-35 cm) drawn at random inside
the workspace, at least 6 cm apart, the arm at home; ``frames`` frames rendered once per scene (a fresh sensor-noise
draw each) and fed to one tracker in turn at 15 Hz; the first 3 are warm-up. Prints one JSON line per ``n``:
median / p99 / mean [ms] of the step, the obstacles found (tracks), the obstacle points, and the median as a ratio
to the first ``n``'s in the same run. Only the step is timed, not the rendering.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import tyro
from cobotguard.eval_camera import SimDepthFeed
from cobotguard.perception.hull import obstacle_points
from cobotguard.perception.tracking import HullPerception
from cobotguard.scenario import GoalPath, Scenario, random_upright_obstacles
from cobotguard.sim.world import SimWorld


@dataclass(frozen=True)
class Args:
    obstacles: tuple[int, ...] = (1, 2, 4, 6, 8, 10)
    frames: int = 40
    seed: int = 0


def measure(n: int, args: Args) -> dict:
    rng = np.random.default_rng([args.seed, n])
    sc = Scenario(f"hull_timing_{n}", 1.0, GoalPath(((0.5, 0.0, 0.5),)), obstacles=random_upright_obstacles(n, rng))
    world = SimWorld(sc, seed=args.seed)
    feed = SimDepthFeed()
    frames = []
    for k in range(args.frames):
        feed.pacer.due_s = 0.0  # render every call (the timing runs on a still scene)
        frames.append(feed.frame(world, k / 15).value)
    hp = HullPerception()
    times, tracks, pts = [], [], []
    for k, f in enumerate(frames):
        t0 = time.perf_counter()
        s = hp.step(f, world.q, world.tool, k / 15)
        dt = time.perf_counter() - t0
        if k >= 3:
            times.append(1e3 * dt)
            tracks.append(len(s.obstacles))
    pts = len(obstacle_points(frames[-1], world.q, world.tool, hp.cfg.hull, hp.mask))
    t = np.asarray(times)
    return {"obstacles": n, "median_ms": round(float(np.median(t)), 2), "p99_ms": round(float(np.percentile(t, 99)), 2),
            "mean_ms": round(float(t.mean()), 2), "tracks_median": int(np.median(tracks)), "points": pts,
            "frames": len(t)}


def main(args: Args) -> None:
    first = None
    for n in args.obstacles:
        row = measure(n, args)
        first = first or row["median_ms"]
        print(json.dumps({**row, "median_ratio": round(row["median_ms"] / first, 2)}), flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
