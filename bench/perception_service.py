"""Cost of the perception service: one pass of the network at batch 1, and depth frame -> critic on the bus.

    .venv/bin/python bench/perception_service.py [--model models/perception.pt] [--device cpu] [--passes 500]
                                                 [--seconds 20] [--no-bus] [--json out.json]

1. **Network** (in this process, ``torch.set_num_threads(1)`` as the service runs): per call, the whole
   encoder-decoder + critic (``forward``: what the ``tick`` recurrence runs every tick), the encoder alone and the
   head alone (proprioception -> latent, decoder, critic: what the ``frame`` recurrence runs between frames), and
   ``forward`` traced and frozen by TorchScript (``torch.jit.trace`` + ``torch.jit.freeze``) as the export
   option, timed side by side in one run and given as ratios to eager ``forward``. Plus the service's whole
   tick (``PerceptionCore.step``, the Warp voxelizer on a new frame every 3rd tick). Wall time p50 / p99 and
   this thread's CPU time per call (on a shared machine the wall time counts waits for a core).
2. **Bus** (unless ``--no-bus``): router + sim (``static_center``) launched on a free port (``cobotguard <service>``;
   no ik: perception needs none), the camera's rate measured with the sim alone (baseline), then perception
   started, its CPU use (cores) and the camera's rate measured again, a subscriber here. Per depth frame: the
   first critic that carries its stamp,
   ``receive here - frame stamp`` (sensor frame -> critic at a consumer: frame transit, the wait for the next
   joint-state tick, voxelize + network, critic transit) and ``critic stamp - frame stamp`` (the same less the
   last transit); in the same run, ``receive here - frame stamp`` of the depth frames themselves (the camera's
   own transit, 200 KB) as the baseline, and the critic's rate and unknown share.

The model file's weights do not change the cost; without ``models/perception.pt`` an untrained network of the
same architecture is timed (and written to a temporary file for the bus part). Load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from cobotguard.bench.fuzz import cpu_s

ROOT = Path(__file__).resolve().parents[1]


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3), "mean_ms": round(float(a.mean()), 3)}


def time_calls(fn, n: int) -> dict:
    for _ in range(20):
        fn()
    ts = []
    c0 = time.thread_time()
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return {**_stats(ts), "cpu_ms": round(1e3 * (time.thread_time() - c0) / n, 3)}


def network(model, device: torch.device, n: int) -> dict:
    from cobotguard.learn.perception import PROPRIO_DIM

    dims = model.cfg.grid_dims
    g = torch.Generator().manual_seed(0)
    vox = (torch.rand((1, *dims), generator=g) < 0.1).float().to(device)
    prev = torch.rand((1, *dims), generator=g).to(device)
    prop = torch.randn((1, PROPRIO_DIM), generator=g).to(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    out = {}
    with torch.inference_mode():
        feats = model.encode(vox, prev)
        with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.15; still the CPU export option here
            warnings.simplefilter("ignore", FutureWarning)
            traced = torch.jit.freeze(torch.jit.trace(model, (vox, prev, prop)))
        calls = {"forward": lambda: model(vox, prev, prop), "encode": lambda: model.encode(vox, prev),
                 "head": lambda: model.head(feats, prop), "torchscript_forward": lambda: traced(vox, prev, prop)}
        for name, fn in calls.items():
            out[name] = time_calls(lambda fn=fn: (fn(), sync()), n)
        ref = model(vox, prev, prop)
        err = max(float((a - b).abs().max()) for a, b in zip(ref, traced(vox, prev, prop)))
    base = out["forward"]["p50_ms"]
    out["ratio_p50_vs_forward"] = {k: round(v["p50_ms"] / base, 2) for k, v in out.items() if k != "forward"}
    out["torchscript_max_abs_diff"] = err
    return out


def service_tick(model, info: dict, device: torch.device, n: int) -> dict:
    """``PerceptionCore.step`` as the shell calls it, on sim-camera frames (Warp on ``device``), per recurrence."""
    from dataclasses import replace

    from cobotguard.control.observation import CommandState, Stamped
    from cobotguard.interface import messages as M
    from cobotguard.interface.commands import Goal
    from cobotguard.perception.core import PerceptionCore, PerceptionCoreConfig, PerceptionInputs
    from cobotguard.perception.frame import CameraFrame
    from cobotguard.perception.voxelize import Voxelizer, VoxelizerConfig
    from cobotguard.robot.table import INDY7
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.camera import DepthCamera
    from cobotguard.sim.world import SimWorld

    world = SimWorld(load_scenario("crossing_0.2"))
    cam = DepthCamera.with_resolution(INDY7.camera.width_px, INDY7.camera.height_px)
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(8):
        world.step(0.1)
        msg = cam.to_message(cam.render(world, rng), seq=0)
        frames.append(CameraFrame.from_message(M.decode_stream("depth", msg.SerializeToString())))
    vox = Voxelizer(VoxelizerConfig(device=str(device) if device.type == "cuda" else "cpu"))
    command = CommandState(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, np.pi)), "protective")
    q = np.array(INDY7.q_home_rad)
    out = {}
    for recurrence in ("tick", "frame"):
        core = PerceptionCore(model, vox.voxelize, PerceptionCoreConfig(recurrence=recurrence), info, device)
        vox.warmup(frames[0].strided(core.stride).shape)
        ts: dict[bool, list[float]] = {True: [], False: []}
        depth = None
        for k in range(n + 30):
            t, wall = 0.02 * k, time.time_ns()
            if k % 3 == 0:
                depth = Stamped(replace(frames[k // 3 % len(frames)], origin_stamp_ns=wall), t)
            t0 = time.perf_counter()
            o = core.step(PerceptionInputs(t, wall, depth, Stamped(q, t), command))
            if k >= 30:
                ts[o.new_frame].append(1e3 * (time.perf_counter() - t0))
        out[recurrence] = {"between_frames": _stats(ts[False]), "with_a_frame": _stats(ts[True])}
    out["stride"] = core.stride
    return out


def bus(model_path: Path, device: str, seconds: float) -> dict:
    from cobotguard.bus import BusConfig, open_session
    from cobotguard.interface import messages as M
    from cobotguard.launch import free_port, start_service, stop_services

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", COBOTGUARD_ZENOH_CONNECT=endpoint,
               COBOTGUARD_ZENOH_LISTEN="tcp/127.0.0.1:0")
    logs = ROOT / "runs" / "bench"
    logs.mkdir(parents=True, exist_ok=True)
    procs = [start_service("router", [], dict(env, COBOTGUARD_ZENOH_LISTEN=endpoint), logs, "wb")]
    time.sleep(1.0)
    procs.append(start_service("sim", ["--scenario", "static_center"], env, logs, "wb"))
    cfg = BusConfig(connect=(endpoint,), listen=("tcp/127.0.0.1:0",))
    session = open_session(cfg)
    lock = threading.Lock()
    depth_rx: dict[int, int] = {}  # frame stamp -> receive time here
    critic_first: dict[int, tuple[int, int]] = {}  # frame stamp -> (critic stamp, receive time) of the first
    critics = {"n": 0, "unknown": 0, "t": []}

    def on_depth(s):
        now = time.time_ns()
        h = M.decode(M.DepthFrame, s.payload.to_bytes()).header
        with lock:
            depth_rx[h.origin_stamp_ns] = now

    def on_critic(s):
        now = time.time_ns()
        c = M.decode(M.Critic, s.payload.to_bytes())
        with lock:
            critics["n"] += 1
            critics["unknown"] += c.unknown
            critics["t"].append(time.monotonic())
            if not c.unknown:
                critic_first.setdefault(c.header.origin_stamp_ns, (c.header.stamp_ns, now))

    try:
        time.sleep(4.0)  # baseline in the same run: the camera's rate with the sim alone
        alone = []
        sub = session.declare_subscriber(cfg.keys.depth, lambda s: alone.append(time.monotonic()))
        time.sleep(seconds / 2)
        sub.undeclare()
        procs.append(start_service("perception", ["--model", str(model_path), "--device", device], env, logs, "wb"))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "perception running" not in (logs / "perception.log").read_text(
                errors="replace"):
            time.sleep(0.5)
        time.sleep(3.0)  # the first frames after start-up are not the steady state
        cpu0, t0 = cpu_s(procs[-1].pid), time.monotonic()
        subs = [session.declare_subscriber(cfg.keys.depth, on_depth),
                session.declare_subscriber(cfg.keys.critic, on_critic)]
        time.sleep(seconds)
        for s in subs:
            s.undeclare()
        cores = (cpu_s(procs[-1].pid) - cpu0) / (time.monotonic() - t0)
    finally:
        session.close()
        stop_services(procs)
    with lock:
        frames = sorted(set(depth_rx) & set(critic_first))
        e2e = [(critic_first[f][1] - f) / 1e6 for f in frames]
        in_node = [(critic_first[f][0] - f) / 1e6 for f in frames]
        depth_transit = [(depth_rx[f] - f) / 1e6 for f in depth_rx]
        t = critics["t"]
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else 0.0
        return {"seconds": seconds, "perception_cores": round(cores, 3),
                "depth_hz_sim_alone": round((len(alone) - 1) / (alone[-1] - alone[0]), 2) if len(alone) > 1 else 0,
                "depth_hz_with_perception": round(len(depth_rx) / seconds, 2),
                "depth_frames": len(depth_rx), "frames_with_a_critic": len(frames),
                "critic_rate_hz": round(rate, 2),
                "critic_unknown_share": round(critics["unknown"] / max(1, critics["n"]), 4),
                "frame_to_critic_at_subscriber": _stats(e2e) if e2e else {"n": 0},
                "frame_to_critic_published": _stats(in_node) if in_node else {"n": 0},
                "baseline_depth_frame_transit": _stats(depth_transit) if depth_transit else {"n": 0}}


def main(argv: list[str] | None = None) -> int:
    from cobotguard.learn.device import select_device
    from cobotguard.learn.perception import PerceptionNet, load_model, save_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "perception.pt")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--passes", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--no-bus", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    device = select_device(a.device)
    tmp = None
    if a.model.is_file():
        model, info = load_model(a.model, device)
        model_path, which = a.model, str(a.model)
    else:
        torch.manual_seed(0)
        tmp = tempfile.TemporaryDirectory()
        model_path = Path(tmp.name) / "perception.pt"
        save_model(model_path, PerceptionNet(), {"camera_stride": 1.5})  # as the trainer writes today
        model, info = load_model(model_path, device)
        which = f"untrained PerceptionNet ({a.model} does not exist)"
    report = {"model": which, "device": str(device), "torch": torch.__version__, "cpus": os.cpu_count(),
              "python": sys.version.split()[0], "load_before": os.getloadavg()}
    report["network_batch1"] = network(model, device, a.passes)
    report["service_tick"] = service_tick(model, info, device, max(60, a.passes // 2))
    if not a.no_bus:
        report["bus"] = bus(model_path, a.device, a.seconds)
    report["load_after"] = os.getloadavg()
    text = json.dumps(report, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
