"""The learned stack's per-tick model cost: the shipped perception model's forward pass (one grid, batch 1) and the
policy's, on one device, with the device synchronised around each call:

    PYTHONPATH=shared .venv/bin/python bench/model_inference.py cpu
    PYTHONPATH=shared python bench/model_inference.py cuda      # on a GPU machine (torch only)

Prints one JSON line: median / p99 / max in ms of ``perception_forward`` (``PerceptionNet(voxels, prev, proprio)``),
``perception_head_only`` (the split path the perception service runs, ``head(encode(...))``, both parts timed
together) and ``policy_forward`` (the actor); on CUDA also the peak GPU memory allocated. Run it beside
``bench/mppi_timing.py`` in one command for MPPI's per-tick cost as a ratio to ours on the same card
(docs/benchmarks.md, "Timing on a GPU"). The point cloud's voxelization (Warp) and the IK (Pinocchio) are not in
it: neither travels to the GPU machine.
"""

import json
import sys
import time

import torch
from cobotguard.learn.perception import PROPRIO_DIM, load_model
from cobotguard.learn.policy import load_policy, obs_dim


def timed(f, dev: str, n: int = 200) -> dict:
    with torch.inference_mode():
        for _ in range(20):
            f()
        if dev == "cuda":
            torch.cuda.synchronize()
        out = []
        for _ in range(n):
            a = time.perf_counter()
            f()
            if dev == "cuda":
                torch.cuda.synchronize()
            out.append(1000 * (time.perf_counter() - a))
    out.sort()
    return {"median_ms": round(out[n // 2], 3), "p99_ms": round(out[int(0.99 * n)], 3), "max_ms": round(out[-1], 3)}


def main(dev: str) -> dict:
    net, _ = load_model("models/perception.pt", dev)
    actor, _ = load_policy("models/policy.pt", dev)
    X, Y, Z = net.cfg.grid_dims
    vox = (torch.rand(1, X, Y, Z, device=dev) < 0.05).float()
    prev = torch.zeros(1, X, Y, Z, device=dev)
    prop = torch.randn(1, PROPRIO_DIM, device=dev)
    obs = torch.randn(1, obs_dim(net.cfg.latent_dim), device=dev)
    r = {"device": torch.cuda.get_device_name() if dev == "cuda" else "cpu",
         "perception_forward": timed(lambda: net(vox, prev, prop), dev),
         "perception_head_only": timed(lambda: net.head(net.encode(vox, prev), prop), dev),
         "policy_forward": timed(lambda: actor(obs), dev)}
    if dev == "cuda":  # the GPU memory column: what the two models need at batch 1
        r["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    print(json.dumps(r))
    return r


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "cpu")
