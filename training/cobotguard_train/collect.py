"""Collect perception / safety-critic training data: roll out the nominal controller in the batched simulator
and write a chunked, resumable dataset (format: ``docs/training_data.md``).

    cobotguard collect --out runs/data --num-envs 64 --num-chunks 10 [--device cuda]

Every chunk holds ``steps_per_chunk`` consecutive 50 Hz steps of all envs (frame order: step-major, then env),
so (s, s') pairs for the safety critic's value iteration are the same env in consecutive steps, unless
``done``. After each chunk the rollout state and the generator state are checkpointed; a rerun with the same
arguments continues at the first missing chunk and produces the same bytes as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from cobotguard.control.nominal import NominalConfig
from cobotguard.learn.checkpoint import CheckpointError, atomic_write, load_checkpoint, save_checkpoint
from cobotguard.learn.device import select_device
from tqdm import tqdm

from .sim.config import TASKS
from .sim.env import BatchedSim, State
from .sim.nominal import BatchedNominal, nominal_action

FORMAT = "cobotguard-perception-v2"  # v2: the training distribution is ``task`` (was ``scenario``)
COSTS = ("collision", "tool_violation", "ee_speed", "joint_speed")


@dataclass(frozen=True)
class CollectConfig:
    """Data collection run (``cobotguard collect``). ``task``: a name in ``cobotguard_train.sim.config.TASKS``."""

    out: Path = Path("runs/perception_data")
    """Dataset folder (chunks, manifest, resume checkpoint); rerunning with the same settings resumes."""
    task: str = "default"
    """Training distribution to sample episodes from (``cobotguard_train.sim.config.TASKS``)."""
    num_envs: int = 64
    """Environments simulated in parallel."""
    num_chunks: int = 10
    """Chunks to write in total (a resumed run continues up to this count)."""
    steps_per_chunk: int = 50
    """Control steps (1/50 s each) per chunk."""
    seed: int = 0
    """Seed of the whole run (scenes, tools, modes, sensor noise)."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:N or auto (cuda if torch sees one)."""
    threads: int = 1
    """torch intra-op threads on CPU."""
    nominal: NominalConfig = dataclasses.field(default_factory=NominalConfig)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose one of {sorted(TASKS)}")
        for name in ("num_envs", "num_chunks", "steps_per_chunk", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def identity(self) -> dict:
        """The fields that decide the data (a resumed run must match them); not ``out``/``threads``/``num_chunks``."""
        d = dataclasses.asdict(self)
        for k in ("out", "threads", "num_chunks", "device"):
            d.pop(k)
        return d


def frame_arrays(state: State, episode: torch.Tensor) -> dict[str, np.ndarray]:
    """One step of E envs -> the dataset's per-frame arrays (leading dim E)."""
    def np_(x: torch.Tensor, dtype) -> np.ndarray:
        return x.detach().cpu().numpy().astype(dtype)

    out = {
        "voxels": np_(state.voxels, np.uint8),
        "occupancy": np_(state.occupancy, np.uint8),
        "occluded": np_(state.occluded, np.uint8),
        "esdf": np_(state.esdf.clamp(-1.0, 1.0), np.float16),
        "q": np_(state.q, np.float32),
        "qdot": np_(state.qdot, np.float32),
        "q_des": np_(state.q_des_1, np.float32),
        "tcp_pos": np_(state.tcp_pos, np.float32),
        "tcp_R": np_(state.tcp_R, np.float32),
        "target_pos": np_(state.target_pos, np.float32),
        "target_R": np_(state.target_R, np.float32),
        "tool_size": np_(state.tool_size, np.float32),
        "tool_offset": np_(state.tool_offset, np.float32),
        "protective": np_(state.protective, np.uint8),
        "env": np.arange(state.q.shape[0], dtype=np.int32),
        "episode": np_(episode, np.int64),
        "t": np_(state.t, np.int32),
        "done": np_(state.done, np.uint8),
    }
    for k in COSTS:
        out[f"cost_{k}"] = np_(state.costs[k], np.uint8)
    return out


def run(cfg: CollectConfig, progress: bool = True) -> Path:
    """Write chunks ``0 .. num_chunks - 1`` under ``cfg.out`` (skipping those a previous run finished)."""
    torch.set_num_threads(cfg.threads)
    device = select_device(cfg.device)
    cfg.out.mkdir(parents=True, exist_ok=True)
    task = TASKS[cfg.task]
    sim = BatchedSim(task, cfg.num_envs, device)
    nominal = BatchedNominal(sim.kin, cfg.nominal, task.control_dt_s)
    manifest_path, ckpt_path = cfg.out / "manifest.json", cfg.out / "resume.pt"
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("format") != FORMAT:
            raise SystemExit(f"{cfg.out} holds data of format {manifest.get('format')!r}, not {FORMAT!r}; "
                             "use another --out")
        if manifest["collect"] != json.loads(json.dumps(cfg.identity(), default=str)):
            raise SystemExit(f"{cfg.out} holds data of other settings ({manifest['collect']}); use another --out")
        # Our own file holding our own State dataclass, hence not weights_only.
        ck = load_checkpoint(ckpt_path, map_location=device, weights_only=False)
        state, episode, next_chunk = ck["state"], ck["episode"], ck["next_chunk"]
        gen.set_state(ck["gen"])
    else:
        state = sim.reset(gen)
        episode = torch.arange(cfg.num_envs, device=device)  # globally unique: e + k * num_envs
        next_chunk = 0
        manifest = {
            "format": FORMAT, "collect": json.loads(json.dumps(cfg.identity(), default=str)),
            "task": json.loads(json.dumps(dataclasses.asdict(task), default=str)),
            "grid_dims": list(task.grid_dims), "voxel_m": task.voxel_m,
            "workspace_lower_m": list(task.workspace_lower_m), "control_dt_s": task.control_dt_s,
            "frames_per_chunk": cfg.num_envs * cfg.steps_per_chunk, "chunks": [],
        }
    n_episodes = int(episode.max().item()) + 1
    todo = range(next_chunk, cfg.num_chunks)
    bar = tqdm(total=len(todo) * cfg.steps_per_chunk, desc="collect", unit="step", disable=not progress)
    for k in todo:
        frames: list[dict[str, np.ndarray]] = []
        for _ in range(cfg.steps_per_chunk):
            state = sim.step(state, nominal_action(sim, state, nominal), gen, auto_reset=False)
            frames.append(frame_arrays(state, episode))
            if bool(state.done.any()):
                n_new = int(state.done.sum().item())
                new_ids = torch.arange(n_episodes, n_episodes + n_new, device=device)
                episode = episode.clone()
                episode[state.done] = new_ids
                n_episodes += n_new
                state = sim.reset_done(state, gen)
            bar.update(1)
        chunk = {key: np.concatenate([f[key] for f in frames]) for key in frames[0]}
        name = f"chunk_{k:06d}.npz"
        atomic_write(cfg.out / name, lambda f, c=chunk: np.savez_compressed(f, **c))
        save_checkpoint(ckpt_path, {"state": state, "episode": episode, "next_chunk": k + 1, "gen": gen.get_state()})
        manifest["chunks"] = sorted(set(manifest["chunks"]) | {name})
        manifest["fields"] = {key: {"dtype": str(v.dtype), "shape": list(v.shape[1:])} for key, v in chunk.items()}
        atomic_write(manifest_path, lambda f: f.write(json.dumps(manifest, indent=1).encode()))
    bar.close()
    return cfg.out


def main(argv: list[str] | None = None) -> int:
    """``cobotguard collect [--help]``: progress on stderr, then one JSON line (out, chunks, frames) on stdout."""
    cfg = tyro.cli(CollectConfig, args=argv)  # exits 2 with the message of an invalid setting
    try:
        out = run(cfg)
    except (ValueError, CheckpointError) as e:  # no such device, or a damaged resume file: say so, no traceback
        print(f"cobotguard collect: {e}", file=sys.stderr)
        return 2
    manifest = json.loads((out / "manifest.json").read_text())
    print(json.dumps({"out": str(out), "format": manifest["format"], "chunks": len(manifest["chunks"]),
                      "frames": len(manifest["chunks"]) * manifest["frames_per_chunk"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
