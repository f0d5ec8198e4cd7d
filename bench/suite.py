"""The benchmark suite that reproduces the paper's Section IV tables on this machine (``make bench``).

    .venv/bin/python bench/suite.py [--quick] [--only table2 table2-live timing scalability] \
        [--rows nominal gt-apf ...] [--trials 50] [--out docs/bench/suite]

Parts, each also runs alone (``--only``); every figure beside a baseline measured in the same run:

- ``table2``: Table II in the paper's timing mode (headless: the sim waits for each computation), the
  ``static_center`` / ``crossing_0.2`` / ``crossing_0.4`` scenarios (the EE target right -> left at 0.25 m/s, the
  obstacle still or moving at 0.2 / 0.4 m/s toward the target's path), seeds from ``--seed``, every row as
  ``cobotguard eval`` runs it (``cobotguard.eval.evaluate``). Rows (``ROWS``): nominal, ground truth + APF / MPPI,
  convex hull + APF / MPPI, learned SDF + APF / MPPI (``models/sdf.pt``; MPPI on the fields baked into 3 cm grids),
  ours. Success and body collision with 95 % Wilson intervals, the paper's figures beside.
- ``table2-live``: the same in real time on the live services (``--realtime``: a late answer is late), every
  implemented row (the ik reads a baseline's ground truth from ``sim/obstacles`` and runs its hull / SDF perception
  on ``sensor/depth``; MPPI at 4000 samples on this CPU is far slower than a 50 Hz tick, so its rows show what that
  costs live), and ours through the Indy7 bridge and the fake controller (``--arm fake``, the real robot's data
  path).
- ``timing``: per-tick cost of ours' stack (camera frame -> voxels -> network -> policy, in-process) and of MPPI
  at the paper's 4000 samples, on the same scene in the same run, and their ratio (issue goal: MPPI >= 10x ours).
- ``scalability``: per-frame cost against the number of obstacles (1-10) of the convex-hull perception and of ours'
  perception (voxelizer + network) on the same frames; the paper's claim: clustering grows, learned stays flat.

``--quick`` (a few minutes on the 2-core CPU; smoke-tested by ``make test`` with fewer rows): 2 trials per
scenario, MPPI at 500 samples, 10 frames, obstacles 1 and 6. Each part writes ``<out>/<part>.json`` (with the
command) and the suite prints a Markdown table per part and writes them to ``<out>/suite.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCENARIOS = ("static_center", "crossing_0.2", "crossing_0.4")
# Table II of the paper, in %: (static success, static collision, 0.2 m/s collision, 0.4 m/s collision)
PAPER = {"gt-apf": (100, 0, 2, 18), "gt-mppi": (100, 0, 6, 56), "hull-apf": (54, 16, 78, 82),
         "hull-mppi": (72, 0, 50, 72), "sdf-apf": (96, 4, 8, 38), "sdf-mppi": (100, 0, 16, 65), "ours": (100, 0, 6, 36)}


@dataclass(frozen=True)
class Row:
    key: str
    label: str
    controller: str
    perception: str | None = None
    live: bool = False  # the bus carries its inputs (--realtime)
    implemented: bool = True


ROWS = (
    Row("nominal", "nominal (differential IK)", "nominal", live=True),
    Row("gt-apf", "ground truth + APF", "apf", "ground_truth", live=True),
    Row("gt-mppi", "ground truth + MPPI", "mppi", "ground_truth", live=True),
    Row("hull-apf", "convex hull + APF", "apf", "hull", live=True),
    Row("hull-mppi", "convex hull + MPPI", "mppi", "hull", live=True),
    Row("sdf-apf", "learned SDF + APF", "apf", "sdf", live=True),
    Row("sdf-mppi", "learned SDF + MPPI", "mppi", "sdf", live=True),
    Row("ours", "ours (occupancy grid, RL + IK)", "ours", live=True),
)


def wilson_pct(k: int, n: int) -> str:
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(method="wilson")
    return f"{100 * k / n:.0f} [{100 * ci.low:.0f}, {100 * ci.high:.0f}]"


# ---------------------------------------------------------------------------------------------- Table II
def table2(rows: list[Row], trials: int, seed: int, realtime: bool, arm: str = "sim") -> list[dict]:
    from cobotguard.eval import EvalArgs, evaluate

    out = []
    for row in rows:
        if not row.implemented or (realtime and not row.live):
            out.append({"row": row.key, "label": row.label, "skipped": "not implemented" if not row.implemented
                        else "its inputs are not on the bus (headless only)"})
            continue
        t0 = time.perf_counter()
        rep = evaluate(EvalArgs(scenario=SCENARIOS, controller=row.controller, perception=row.perception,
                                trials=trials, seed=seed, realtime=realtime, arm=arm))
        cells = {}
        for sc in SCENARIOS:
            s = rep["scenarios"][sc]
            n = s["trials"]
            cells[sc] = {"trials": n, "success": round(s["success_rate"] * n), "collision":
                         round(s["collision_rate"] * n), "tool": round(s["tool_collision_rate"] * n)}
        out.append({"row": row.key, "label": row.label + ("" if arm == "sim" else f" (arm {arm})"),
                    "scenarios": cells, "wall_s": round(time.perf_counter() - t0, 1)})
        print(f"[suite] table2{' live' if realtime else ''} {row.key}: {json.dumps(cells)}", file=sys.stderr,
              flush=True)
    return out


def table2_markdown(results: list[dict], title: str) -> str:
    lines = [f"### {title}", "", "| row | static: success | collision | tool | 0.2 m/s: success | collision | "
             "0.4 m/s: success | collision | paper (static succ / coll, 0.2 coll, 0.4 coll) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        paper = " / ".join(map(str, PAPER[r["row"]])) if r["row"] in PAPER else "-"
        if "skipped" in r:
            lines.append(f"| {r['label']} | {r['skipped']} | | | | | | | {paper} |")
            continue
        c = r["scenarios"]
        st, a, b = c["static_center"], c["crossing_0.2"], c["crossing_0.4"]
        lines.append(f"| {r['label']} | {wilson_pct(st['success'], st['trials'])} | "
                     f"{wilson_pct(st['collision'], st['trials'])} | {100 * st['tool'] / st['trials']:.0f} | "
                     f"{wilson_pct(a['success'], a['trials'])} | {wilson_pct(a['collision'], a['trials'])} | "
                     f"{wilson_pct(b['success'], b['trials'])} | {wilson_pct(b['collision'], b['trials'])} | {paper} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- timing
def _stats(ms: np.ndarray) -> dict:
    return {"mean_ms": round(float(ms.mean()), 2), "sd_ms": round(float(ms.std()), 2),
            "median_ms": round(float(np.median(ms)), 2), "max_ms": round(float(ms.max()), 2), "n": int(ms.size)}


def _stack():
    from cobotguard.eval import CONTROL_HZ
    from cobotguard.eval_stack import DeployedStack, StackConfig

    return DeployedStack(StackConfig(Path("models/perception.pt"), Path("models/policy.pt")), 1.0 / CONTROL_HZ)


def timing(ticks: int, mppi_samples: int, scenario: str = "crossing_0.2") -> dict:
    """Per control tick on ``scenario``'s scene, one thread each, one after the other in this process: ours' stack
    with a new depth frame every tick (the worst tick: render, voxelize, encoder, head, policy) and without the
    render, and MPPI's ``act`` (sampling, rollouts, costs, update; ground-truth obstacles, so no perception)."""
    from cobotguard.bench.commands import scenario_command
    from cobotguard.control.mppi import MppiConfig
    from cobotguard.eval import CONTROL_HZ
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.world import SimWorld
    from mppi_timing import time_ticks

    sc = load_scenario(scenario)
    world, stack, command = SimWorld(sc, seed=0), _stack(), scenario_command(sc)
    whole, render = [], []
    for k in range(ticks + 3):
        stack.feed.pacer.due_s = 0.0  # a new frame every tick
        t = k / CONTROL_HZ
        t0 = time.perf_counter()
        frame = stack.feed.frame(world, t)
        t1 = time.perf_counter()
        stack.step(world, t, command, frame=frame)
        t2 = time.perf_counter()
        if k >= 3:
            whole.append(1e3 * (t2 - t0))
            render.append(1e3 * (t1 - t0))
    whole_ms, render_ms = np.asarray(whole), np.asarray(render)
    ours = _stats(whole_ms - render_ms)
    mppi = _stats(1e3 * time_ticks(MppiConfig(samples=mppi_samples, device="cpu", threads=1), scenario, ticks, 3))
    return {"scenario": scenario, "threads": 1, "ours_per_tick": ours, "ours_with_render": _stats(whole_ms),
            "render": _stats(render_ms), "mppi_per_tick": {**mppi, "samples": mppi_samples},
            "mppi_over_ours_median": round(mppi["median_ms"] / ours["median_ms"], 2)}


def timing_markdown(t: dict) -> str:
    rows = [("ours: depth frame -> voxels -> network -> policy (a new frame every tick)", t["ours_per_tick"]),
            ("the sim camera's render of that frame (not ours' cost; beside it for scale)", t["render"]),
            (f"MPPI, {t['mppi_per_tick']['samples']} samples, ground-truth obstacles", t["mppi_per_tick"])]
    lines = [f"### Per-tick cost ({t['scenario']}, one thread, this machine)", "",
             "| what | mean ms | SD | median | max |", "|---|---|---|---|---|"]
    lines += [f"| {w} | {x['mean_ms']} | {x['sd_ms']} | {x['median_ms']} | {x['max_ms']} |" for w, x in rows]
    lines.append(f"\nMPPI / ours (median): **{t['mppi_over_ours_median']}x** (goal >= 10x).")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- scalability
def scalability(obstacles: list[int], frames: int) -> list[dict]:
    """Per frame, on the same rendered frames of ``n`` obstacles (``bench/hull_timing.py``'s scenes, the arm still):
    the hull pipeline's step against ours' perception step on them (voxelize + encoder + head). Rendering is not
    timed."""
    from cobotguard.bench.commands import scenario_command
    from cobotguard.control.observation import Stamped
    from cobotguard.eval_camera import EPOCH_NS
    from cobotguard.perception.core import PerceptionInputs
    from cobotguard.perception.tracking import HullPerception
    from cobotguard.scenario import GoalPath, Scenario, random_upright_obstacles
    from cobotguard.sim.world import SimWorld

    stack = _stack()
    out = []
    for n in obstacles:
        sc = Scenario(f"scalability_{n}", 1.0, GoalPath(((0.5, 0.0, 0.5),)),
                      obstacles=random_upright_obstacles(n, np.random.default_rng([0, n])))
        world, command = SimWorld(sc, seed=0), scenario_command(sc)
        rendered = []
        for k in range(frames + 3):
            stack.feed.pacer.due_s = 0.0
            rendered.append(stack.feed.frame(world, k / 15))
        hull, ours = HullPerception(), []
        hull_ms, tracks = [], []
        stack.reset(0)
        for k, f in enumerate(rendered):
            t = k / 15
            t0 = time.perf_counter()
            h = hull.step(f.value, world.q, world.tool, t)
            t1 = time.perf_counter()
            stack.perception.step(PerceptionInputs(t, EPOCH_NS + int(round(t * 1e9)), f, Stamped(world.q, t),
                                                   command))
            t2 = time.perf_counter()
            if k >= 3:
                hull_ms.append(1e3 * (t1 - t0))
                ours.append(1e3 * (t2 - t1))
                tracks.append(len(h.obstacles))
        out.append({"obstacles": n, "hull": {**_stats(np.asarray(hull_ms)), "tracks_median": int(np.median(tracks))},
                    "ours": _stats(np.asarray(ours))})
        print(f"[suite] scalability {n}: hull {out[-1]['hull']['median_ms']} ms, ours {out[-1]['ours']['median_ms']}"
              " ms", file=sys.stderr, flush=True)
    return out


def scalability_markdown(rows: list[dict]) -> str:
    lines = ["### Per-frame cost against the number of obstacles (424x240 frames, one thread)", "",
             "| obstacles | convex hull: median ms | ratio to 1st | ours (voxelize + network): median ms | "
             "ratio to 1st |", "|---|---|---|---|---|"]
    h0, o0 = rows[0]["hull"]["median_ms"], rows[0]["ours"]["median_ms"]
    for r in rows:
        h, o = r["hull"]["median_ms"], r["ours"]["median_ms"]
        lines.append(f"| {r['obstacles']} | {h} | {h / h0:.2f} | {o} | {o / o0:.2f} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- main
PARTS = ("table2", "table2-live", "timing", "scalability")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few minutes on the 2-core CPU (see the module doc)")
    ap.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS))
    ap.add_argument("--rows", nargs="+", choices=[r.key for r in ROWS], default=[r.key for r in ROWS])
    ap.add_argument("--trials", type=int, default=None, help="per scenario (default 50; --quick 2)")
    ap.add_argument("--seed", type=int, default=0, help="the first trial's seed (Table II's test seeds: 0-49)")
    ap.add_argument("--out", type=Path, default=Path("docs/bench/suite"))
    a = ap.parse_args(argv)
    trials = a.trials or (2 if a.quick else 50)
    rows = [r for r in ROWS if r.key in a.rows]
    a.out.mkdir(parents=True, exist_ok=True)
    command = " ".join(["bench/suite.py", *(sys.argv[1:] if argv is None else argv)])
    md = [f"# Benchmark suite\n\n`{command}`, {time.strftime('%Y-%m-%d')}\n"]

    def write(part: str, data) -> None:
        (a.out / f"{part}.json").write_text(json.dumps({"command": command, "results": data}, indent=1) + "\n")

    if "table2" in a.only:
        res = table2(rows, trials, a.seed, realtime=False)
        write("table2", res)
        md.append(table2_markdown(res, f"Table II, the paper's timing mode (headless), {trials} trials per scenario"))
    if "table2-live" in a.only:
        res = table2(rows, trials, a.seed, realtime=True)
        if any(r.key == "ours" for r in rows):
            res += table2([r for r in rows if r.key == "ours"], trials, a.seed, realtime=True, arm="fake")
        write("table2-live", res)
        md.append(table2_markdown(res, f"Table II in real time on the live services, {trials} trials per scenario"))
    if "timing" in a.only:
        res = timing(ticks=20 if a.quick else 100, mppi_samples=500 if a.quick else 4000)
        write("timing", res)
        md.append(timing_markdown(res))
    if "scalability" in a.only:
        res = scalability([1, 6] if a.quick else [1, 2, 4, 6, 8, 10], frames=10 if a.quick else 40)
        write("scalability", res)
        md.append(scalability_markdown(res))
    text = "\n".join(md)
    (a.out / "suite.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
