"""Cost of the deploy voxelizer (``cobotguard.perception``, Warp) per depth frame, against its numpy reference.

    .venv/bin/python bench/voxelize.py [--device cpu|cuda] [--frames 200] [--sizes 424x240 640x480 1280x720]

For each size, renders depth frames of the MuJoCo cell (robot, table, the ``crossing_0.2`` obstacles; the sim's
sensor model) with the sim camera's pose and field of view at that resolution, serialises them as the bus's
``DepthFrame`` and times, per frame, what perception does with one it has received: ``CameraFrame.from_message``
then ``Voxelizer.voxelize`` (upload, both kernels, the grid back as numpy), and the same with
``reference.voxelize``, in one run, per size; checks the two grids are equal. Prints the load average before
and after (a shared machine: wall times move with it; the thread's CPU time per frame much less) and a table;
``--json`` for a file. With ``--device cuda`` the CPU column is the host's share only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
from cobotguard.interface import messages as M
from cobotguard.perception import reference
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.voxelize import Voxelizer, VoxelizerConfig

SIZES = ("424x240", "640x480", "1280x720")


def render_frames(width: int, height: int, n: int, seed: int = 0) -> list[bytes]:
    """``n`` serialised DepthFrames of the crossing cell at ``width`` x ``height`` (the obstacles moved between)."""
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.camera import DepthCamera
    from cobotguard.sim.world import SimWorld

    world = SimWorld(load_scenario("crossing_0.2"))
    cam = DepthCamera.with_resolution(width, height)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        world.step(0.1)
        out.append(cam.to_message(cam.render(world, rng), seq=i).SerializeToString())
    return out


def time_ms(fn, payloads: list[bytes], repeats: int) -> tuple[list[float], float]:
    """Wall times [ms] of ``fn(CameraFrame.from_message(parsed payload))``, cycling over the payloads, and the
    mean CPU time [ms] of this thread per call: on a loaded machine the wall time also counts the time spent
    waiting for a core, the CPU time mostly not (Warp runs CPU kernels in the calling thread)."""
    msgs = [M.decode_stream("depth", p) for p in payloads]
    fn(CameraFrame.from_message(msgs[0]))
    ts = []
    c0 = time.thread_time()
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(CameraFrame.from_message(msgs[i % len(msgs)]))
        ts.append(1e3 * (time.perf_counter() - t0))
    return ts, 1e3 * (time.thread_time() - c0) / repeats


def bench(device: str, sizes, frames: int, ref_frames: int) -> list[dict]:
    vox = Voxelizer(VoxelizerConfig(device=device))
    t0 = time.perf_counter()
    vox.warmup()
    warmup_s = time.perf_counter() - t0
    rows = []
    for size in sizes:
        w, h = (int(v) for v in size.split("x"))
        payloads = render_frames(w, h, 4)
        frame = CameraFrame.from_message(M.decode_stream("depth", payloads[0]))
        match = bool(np.array_equal(vox.voxelize(frame), reference.voxelize(frame)))
        warp_ms, warp_cpu_ms = time_ms(vox.voxelize, payloads, frames)
        ref_ms, ref_cpu_ms = time_ms(reference.voxelize, payloads, ref_frames)
        q = statistics.quantiles(warp_ms, n=100)
        rows.append({"size": size, "device": device, "warp_mean_ms": statistics.fmean(warp_ms), "warp_p50_ms": q[49],
                     "warp_p99_ms": q[98], "warp_cpu_ms": warp_cpu_ms, "numpy_mean_ms": statistics.fmean(ref_ms),
                     "numpy_cpu_ms": ref_cpu_ms, "ratio": statistics.fmean(ref_ms) / statistics.fmean(warp_ms),
                     "cpu_ratio": ref_cpu_ms / warp_cpu_ms, "grids_equal": match, "warmup_s": warmup_s})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="Warp device: cpu, cuda or cuda:N")
    ap.add_argument("--frames", type=int, default=200, help="timed Warp frames per size")
    ap.add_argument("--ref-frames", type=int, default=20, help="timed numpy frames per size")
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), help="WIDTHxHEIGHT ...")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    load0 = os.getloadavg()
    rows = bench(args.device, args.sizes, args.frames, args.ref_frames)
    load1 = os.getloadavg()
    print(f"# {os.cpu_count()} CPUs; load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; warmup {rows[0]['warmup_s']:.2f} s")
    print("| size | device | Warp wall mean / p50 / p99 ms | Warp CPU ms | numpy wall ms | numpy CPU ms "
          "| numpy / Warp (wall, CPU) | grids equal |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['device']} | {r['warp_mean_ms']:.2f} / {r['warp_p50_ms']:.2f} / "
              f"{r['warp_p99_ms']:.2f} | {r['warp_cpu_ms']:.2f} | {r['numpy_mean_ms']:.1f} | {r['numpy_cpu_ms']:.1f} "
              f"| {r['ratio']:.1f}x, {r['cpu_ratio']:.1f}x | {r['grids_equal']} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"load_before": load0, "load_after": load1, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
