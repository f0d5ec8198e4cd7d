"""The batched nominal law's cost per tick (``BatchedNominal``: up to 30 DLS iterations of about 150 small operators
each, launch-bound on a GPU), eager against one iteration through ``torch.compile``, in the same run:

    PYTHONPATH=shared:training python bench/nominal_solve.py --envs 2048 --device cuda
    PYTHONPATH=shared:training .venv/bin/python bench/nominal_solve.py --envs 64 --device cpu --backend aot_eager

The nominal law drives every tick of the perception model's training rollouts and the IK refinement of every Table
III row at a switch threshold, so its tick is part of both. Prints one JSON line: ms per solve (median of
``--ticks``) eager and compiled, the ratio, the compile time, and the largest joint difference between the two.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from cobotguard.control.nominal import NominalConfig
from cobotguard_train.sim.kinematics import TorchKinematics
from cobotguard_train.sim.nominal import BatchedNominal


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(nominal: BatchedNominal, q, p, R, ticks: int, device: torch.device) -> tuple[float, torch.Tensor]:
    times = []
    for _ in range(ticks):
        _sync(device)
        t0 = time.perf_counter()
        out = nominal(q, p, R)
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2], out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=2048)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--backend", default="inductor")
    a = ap.parse_args(argv)
    device = torch.device(a.device)
    torch.set_num_threads(1)
    kin = TorchKinematics(device=device)
    g = torch.Generator(device=device).manual_seed(0)
    q = kin.q_home + 0.6 * (torch.rand(a.envs, kin.dof, generator=g, device=device) - 0.5)
    T = kin.tcp(kin.link_transforms(q))
    p = T[:, :3, 3] + 0.2 * (torch.rand(a.envs, 3, generator=g, device=device) - 0.5)  # goals 0-17 cm away
    R = T[:, :3, :3]
    eager = BatchedNominal(kin, NominalConfig())
    fused = BatchedNominal(kin, NominalConfig(), compiled=True, backend=a.backend)
    t0 = time.perf_counter()
    fused(q, p, R)  # compiles
    _sync(device)
    compile_s = time.perf_counter() - t0
    timed(eager, q, p, R, 2, device)
    ms_eager, qe = timed(eager, q, p, R, a.ticks, device)
    ms_fused, qf = timed(fused, q, p, R, a.ticks, device)
    res = {"envs": a.envs, "device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
           "backend": a.backend, "solve_iters": NominalConfig().solve_iters, "eager_ms": round(ms_eager, 3),
           "compiled_ms": round(ms_fused, 3), "ratio": round(ms_eager / ms_fused, 2),
           "compile_s": round(compile_s, 1), "max_joint_diff_rad": float((qe - qf).abs().max())}
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
