"""Several chunks side by side on one GPU machine in one call, fitted to the call's time and brought back packed.

    PYTHONPATH=shared:training python -m cobotguard_train.device_plan run PLAN.json --budget-s 570 --out $OUT
    PYTHONPATH=shared:training python -m cobotguard_train.device_plan unpack /work/.device/<call>/ --into runs/s10

A device call is started at a cost of minutes, may be cut short by the session's time left, and brings back at
most 8 files of < 16 MiB each. One chunk (``device_chunk``) at a time leaves most of an H100 idle: the teacher's
rollouts and the batched evaluator are launch-bound. So a plan names several ``device_chunk`` commands, each with
the seconds it needs after its training budget (``reserve_s``: start-up, compilation, export, evaluation rows),
and this runs them at once, as many as the card's memory holds:
- every job's training minutes are the call's budget less its reserve, so the whole plan ends inside the call
  whatever budget is left when the machine comes (``--budget-s``); a job whose reserve does not fit is skipped;
- a job may name its peak GPU memory (``gpu_gb``): jobs start in plan order while the running ones' sum fits the
  card (an H100's 80 GB held three 22 GB students and a 12 GB one of 2026-12-22 only until the fourth ran out of
  memory); one that does not fit waits for a running job to end and gets the minutes then left;
- every job is killed ``margin_s`` before the budget ends, so the packing always runs;
- each job's folder comes back as one tar under ``--split-mib``, its largest files beside it, one tar each
  (``<name>.1.tar``, ...), until the rest fits (a perception checkpoint's two weight files), its log in
  ``logs.tar``; more than 8 files is an error before anything is lost to the limit. Every name is made of
  letters, digits, ``.``, ``_`` and ``-``, the only ones a call brings back.

A plan (JSON)::

    {"jobs": [
      {"name": "teacher", "reserve_s": 60, "gpu_gb": 4,
       "args": ["policy", "--resume", "models/candidates/resume/teacher",
                "--set", "{\\"num_envs\\": 4096}"]},
      {"name": "shipped", "reserve_s": 0, "args": ["eval", "--policy", "models/policy.pt", ...]}
    ]}

``eval`` jobs take no minutes; every other job gets ``--minutes`` and ``--out`` added (``--out`` for eval too).
How the tree travels and the calls are made: docs/gpu_training.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

MAX_FILES = 8
"""what one device call brings back"""
MAX_FILE_MIB = 16
"""the largest file it brings back"""
MAX_TOTAL_MIB = 64
"""what it brings back in all (the call of 2026-12-22 lost a job's whole tar, its model with it, past this)"""
NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")
"""a job's name: what a call brings back (it also takes '.', which here separates ``<name>.<k>.tar``)"""


@dataclass(frozen=True)
class Job:
    name: str
    args: tuple[str, ...]
    reserve_s: float = 0.0
    """seconds the job needs besides its training minutes (start-up, compilation, export, evaluation)"""
    min_minutes: float = 0.5
    """below this training budget the job is skipped (an eval job: never)"""
    gpu_gb: float = 0.0
    """its peak GPU memory [GB] (the logs' ``peak_gpu_GB``): jobs run at once only while their sum fits the card"""

    @property
    def trains(self) -> bool:
        return self.args[0] != "eval"


def load_plan(path: Path) -> list[Job]:
    """The plan's jobs, checked: names that survive the trip back, unique, and device_chunk's own commands."""
    raw = json.loads(Path(path).read_text())
    jobs = [Job(name=j["name"], args=tuple(j["args"]), reserve_s=float(j.get("reserve_s", 0.0)),
                min_minutes=float(j.get("min_minutes", 0.5)), gpu_gb=float(j.get("gpu_gb", 0.0)))
            for j in raw["jobs"]]
    names = [j.name for j in jobs]
    for j in jobs:
        if not j.name or set(j.name) - NAME_CHARS or j.name == "logs":
            raise ValueError(f"job name {j.name!r}: letters, digits, '_' and '-' only, and not 'logs'")
        if j.args[0] not in ("perception", "policy", "distill", "eval"):
            raise ValueError(f"job {j.name}: the first argument must be a device_chunk command, got {j.args[0]!r}")
        if any(a in ("--minutes", "--out") for a in j.args):
            raise ValueError(f"job {j.name}: --minutes and --out are set by the plan")
    if len(set(names)) != len(names):
        raise ValueError(f"job names repeat: {names}")
    if len(jobs) + 1 > MAX_FILES:
        raise ValueError(f"{len(jobs)} jobs and their logs make more than {MAX_FILES} files")
    return jobs


def minutes_for(job: Job, budget_s: float, margin_s: float) -> float | None:
    """A training job's minutes in this budget (None: its reserve does not fit; skip it); 0 for eval."""
    if not job.trains:
        return 0.0
    m = (budget_s - margin_s - job.reserve_s) / 60.0
    return round(m, 2) if m >= job.min_minutes else None


def gpu_memory_gb() -> float:
    """The first GPU's memory [GB] by nvidia-smi; infinite where there is none (the CPU: no limit to keep)."""
    if shutil.which("nvidia-smi") is None:
        return float("inf")
    try:
        mib = subprocess.run(["nvidia-smi", "--query-gpu=memory.total", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=30, check=True).stdout.split()[0]
        return float(mib) / 1024
    except (subprocess.SubprocessError, OSError, IndexError, ValueError):
        return float("inf")


def run(jobs: list[Job], budget_s: float, out: Path, margin_s: float = 25.0, split_mib: float = 15.0,
        python: str = sys.executable, gpu_gb: float | None = None) -> dict:
    """Start the jobs, in plan order, as many at once as the GPU's memory holds by their ``gpu_gb`` (a job that
    would pass it waits for running ones to end, then gets the minutes left); wait (each killed ``margin_s``
    before the budget ends); pack. The summary row."""
    t0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    capacity = gpu_memory_gb() if gpu_gb is None else gpu_gb
    summary = {"budget_s": budget_s, "gpu_gb": None if capacity == float("inf") else round(capacity, 1),
               "jobs": {}}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    smi = _gpu_monitor(logs)
    deadline = t0 + budget_s - margin_s
    pending, running = list(jobs), {}

    def start(job: Job) -> None:
        now = time.monotonic() - t0
        minutes = minutes_for(job, budget_s - now, margin_s)
        if minutes is None:
            summary["jobs"][job.name] = {"skipped": f"reserve {job.reserve_s:g} s leaves under "
                                                    f"{job.min_minutes:g} min of the {budget_s - now:.0f} s left"}
            return
        cmd = [python, "-m", "cobotguard_train.device_chunk", *job.args, "--out", str(out / job.name)]
        if job.trains:
            cmd += ["--minutes", str(minutes)]
        log = open(logs / f"{job.name}.log", "w")
        log.write(" ".join(cmd) + "\n")
        log.flush()
        running[job.name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log, job)
        summary["jobs"][job.name] = {"minutes": minutes, "started_at_s": round(now, 1)}

    while pending or running:
        while pending:  # in plan order: a job never waits behind a later one
            used = sum(j.gpu_gb for _, _, j in running.values())
            if running and used + pending[0].gpu_gb > capacity:
                break
            start(pending.pop(0))
        late = time.monotonic() >= deadline
        for name, (p, log, _) in list(running.items()):
            rc = p.poll()
            if rc is None and late:
                p.kill()
                rc = p.wait()
                summary["jobs"][name]["killed_at_s"] = round(time.monotonic() - t0, 1)
            if rc is not None:
                log.close()
                summary["jobs"][name].update(rc=rc, wall_s=round(time.monotonic() - t0, 1))
                del running[name]
        if late:
            for job in pending:
                summary["jobs"][job.name] = {"skipped": "the budget ended before the GPU had room for it"}
            pending = []
        if running:
            time.sleep(0.5)
    if smi is not None:
        smi.terminate()
    summary["run_wall_s"] = round(time.monotonic() - t0, 1)
    for name, row in summary["jobs"].items():  # the end of each log, for the call's own output
        if "rc" in row:
            lines = (logs / f"{name}.log").read_text(errors="replace").splitlines()
            row["tail"] = [x[:400] for x in lines[-4:]]
    (logs / "plan_summary.json").write_text(json.dumps(summary, indent=1))
    try:
        summary["files"] = pack(out, [j.name for j in jobs], split_mib=split_mib)
    except RuntimeError as exc:  # nothing was moved: the folders stay as they are, and say why
        summary["pack_error"] = str(exc)
    return summary


def _gpu_monitor(logs: Path) -> subprocess.Popen | None:
    if shutil.which("nvidia-smi") is None:
        return None
    with open(logs / "gpu.csv", "w") as f:  # the child keeps its own handle
        return subprocess.Popen(["nvidia-smi", "--query-gpu=name,utilization.gpu,memory.used", "--format=csv",
                                 "-l", "20"], stdout=f, stderr=subprocess.STDOUT)


def pack(out: Path, names: list[str], split_mib: float = 15.0, total_mib: float = MAX_TOTAL_MIB - 2) -> list[str]:
    """Each job folder (and ``logs``) -> ``<name>.tar`` in ``out``, under ``split_mib``: its largest files come
    beside it, one tar each (``<name>.1.tar``, ``<name>.2.tar``, ... holding ``<name>/<path>``), until the rest
    fits. Where all of it would pass ``total_mib``, whole resume checkpoints (``<name>/checkpoint/``, the largest
    first) are left behind until it fits, named in ``logs/dropped.json``: the exported models, curves and records
    always come back. Raises before packing anything if the result would exceed :data:`MAX_FILES` or the total
    without any checkpoint, a single file is over the limit, or a name is one a call cannot bring back."""
    limit = split_mib * 2**20
    folders = [out / n for n in [*names, "logs"] if (out / n).is_dir()]
    bad = [d.name for d in folders if set(d.name) - NAME_CHARS]
    if bad:
        raise RuntimeError(f"job names {bad}: letters, digits, '_' and '-' only (a call brings back no other)")
    dropped = _fit_total(out, folders, total_mib * 2**20)
    if dropped:
        print(f"device_plan: left behind (over the call's total): {dropped}", file=sys.stderr)
    large = {d: _split_out(d, limit) for d in folders}
    count = len(folders) + sum(len(v) for v in large.values())
    if count > MAX_FILES:
        raise RuntimeError(f"{count} files to bring back, more than {MAX_FILES}: "
                           f"{[str(f.relative_to(out)) for v in large.values() for f in v]} come beside their tars")
    too_big = [str(f.relative_to(out)) for v in large.values() for f in v if f.stat().st_size > MAX_FILE_MIB * 2**20]
    if too_big:
        raise RuntimeError(f"{too_big}: over {MAX_FILE_MIB} MiB, cannot come back")
    made = []
    for d in folders:
        for k, f in enumerate(large[d], start=1):
            with tarfile.open(out / f"{d.name}.{k}.tar", "w") as tar:
                tar.add(f, arcname=f"{d.name}/{f.relative_to(d)}")
            f.unlink()
            made.append(f"{d.name}.{k}.tar")
        with tarfile.open(out / f"{d.name}.tar", "w") as tar:
            tar.add(d, arcname=d.name)
        shutil.rmtree(d)
        made.append(f"{d.name}.tar")
    return sorted(made)


def _size(path: Path) -> int:
    files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
    return sum(f.stat().st_size + 1024 for f in files) + 10240  # + tar headers


def _fit_total(out: Path, folders: list[Path], limit: float) -> list[str]:
    """Remove whole resume checkpoints (a ``checkpoint/`` folder, a ``checkpoint*.pt``): every one over the file
    limit (it cannot come back), then the largest first until every folder together fits ``limit`` bytes.
    The names removed, also written to ``out/logs/dropped.json``. Raises (nothing removed) if even without any
    checkpoint it would not fit."""
    total = sum(_size(d) for d in folders)
    size = {c: _size(c) for d in folders for c in [d / "checkpoint", *d.glob("checkpoint*.pt")] if c.exists()}
    if total - sum(size.values()) > limit:
        raise RuntimeError(f"{total / 2**20:.1f} MiB to bring back, over {limit / 2**20:.0f} MiB even without "
                           f"the resume checkpoints")
    too_big = [c for c in size if c.is_file() and c.stat().st_size > MAX_FILE_MIB * 2**20]
    dropped = []
    for c in too_big + sorted(set(size) - set(too_big), key=size.get, reverse=True):
        if total <= limit and c not in too_big:
            break
        total -= size[c]
        shutil.rmtree(c) if c.is_dir() else c.unlink()
        dropped.append(str(c.relative_to(out)))
    if dropped:
        (out / "logs").mkdir(exist_ok=True)
        (out / "logs" / "dropped.json").write_text(json.dumps(
            {"dropped": dropped, "why": f"a call brings back {MAX_FILE_MIB} MiB a file, {MAX_TOTAL_MIB} MiB in all"},
            indent=1))
        if out / "logs" not in folders:
            folders.append(out / "logs")
    return dropped


def _split_out(folder: Path, limit: float) -> list[Path]:
    """The largest files of ``folder``, as few as leave the rest (its tar) under ``limit`` bytes."""
    files = sorted((f for f in folder.rglob("*") if f.is_file()), key=lambda f: f.stat().st_size, reverse=True)
    total, out = sum(f.stat().st_size for f in files) + 10240 * (len(files) + 1), []  # + tar headers
    for f in files:
        if total <= limit:
            break
        out.append(f)
        total -= f.stat().st_size
    return out


def unpack(src: Path, into: Path) -> list[str]:
    """What :func:`pack` made (the call's files, in ``src``) -> the job folders again, under ``into``: every tar
    (``<name>.tar`` and its split-out ``<name>.<k>.tar``) extracted there; the job names restored."""
    into.mkdir(parents=True, exist_ok=True)
    restored = []
    for t in sorted(src.glob("*.tar")):
        with tarfile.open(t) as tar:
            tar.extractall(into, filter="data")
        restored.append(t.name[: -len(".tar")].split(".", 1)[0])
    return sorted(set(restored))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("run", help="run a plan's jobs side by side and pack their folders")
    r.add_argument("plan", type=Path)
    r.add_argument("--budget-s", type=float, required=True, help="seconds this call may run (all jobs included)")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--margin-s", type=float, default=25.0, help="kill the jobs this long before the budget ends")
    r.add_argument("--gpu-gb", type=float, default=None,
                   help="the GPU memory the jobs' gpu_gb must fit [GB] (default: the card's, by nvidia-smi)")
    r.add_argument("--split-mib", type=float, default=15.0,
                   help="the size of a tar [MiB]; a folder's largest files come beside it until the rest fits")
    u = sub.add_parser("unpack", help="restore the job folders from a call's files")
    u.add_argument("src", type=Path)
    u.add_argument("--into", type=Path, required=True)
    a = ap.parse_args(argv)
    if a.what == "unpack":
        print("restored", unpack(a.src, a.into))
        return 0
    try:
        jobs = load_plan(a.plan)
    except (ValueError, KeyError, json.JSONDecodeError) as exc:
        print(f"device_plan: bad plan {a.plan}: {exc}", file=sys.stderr)
        return 2
    summary = run(jobs, a.budget_s, a.out, margin_s=a.margin_s, split_mib=a.split_mib, gpu_gb=a.gpu_gb)
    for name, row in summary["jobs"].items():
        tail = row.pop("tail", [])
        print(f"== {name}: {row}")
        print("\n".join(tail))
    print(json.dumps({k: v for k, v in summary.items() if k != "jobs"}))
    if "pack_error" in summary:
        print(f"device_plan: not packed: {summary['pack_error']}", file=sys.stderr)
        return 1
    return 0 if all(j.get("rc", 0) == 0 for j in summary["jobs"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
