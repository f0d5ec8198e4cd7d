"""The camera calibration's accuracy against image noise and blur, on synthetic scenes with a known camera (the
table in docs/real_robot.md, "How it was tested"):

    .venv/bin/python bench/calibration_noise.py --scenes 10 --poses 12 --seed 0 \
        [--json docs/bench/calibration-noise.json]

The cell is ``cobotguard.hardware.calibration_synth.SyntheticCell.default()`` (the nominal camera moved by
(30, -20, 15) mm and ~2.5 deg, the marker plate 15 mm off the flange centre, turned 29 deg), the one
tests/test_calibration.py runs. Scene ``k``: ``poses`` random joint vectors that put the marker in view (generator
``default_rng([seed, k])``); every level renders those same poses (its noise from ``default_rng([seed, k, 1 + i])``
for level ``i``), so the levels differ in the images only, and the noise-free level is the baseline of the same
run. Each scene runs ``calibration.calibrate_images`` from the images, as ``cobotguard calibrate-camera solve``
does. Reported per level, over the scenes: the camera's position and rotation error against the truth (median /
max), the marker offset's position error, the corner RMS in px and mm (median / max), and the scenes refused
(``CalibrationError``). Prints the Markdown table; ``--json`` writes the results with the command, and the table
beside it (``.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from cobotguard.hardware import calibration as cal
from cobotguard.hardware.calibration_synth import SyntheticCell, pose_errors

# (noise std [grey levels], blur sigma [px]): docs/real_robot.md's rows, from none to heavy
LEVELS = ((0.0, 0.0), (2.0, 0.8), (6.0, 1.2), (12.0, 1.5))


def parse_level(text: str) -> tuple[float, float]:
    """``"noise:blur"`` (e.g. ``6:1.2``) -> (noise, blur)."""
    try:
        noise, blur = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a level is noise:blur (grey levels : px), e.g. 6:1.2; got {text!r}"
                                         ) from None
    if noise < 0 or blur < 0:
        raise argparse.ArgumentTypeError(f"noise and blur must be >= 0, got {text!r}")
    return noise, blur


def run_scene(cell: SyntheticCell, k: int, poses: int, seed: int, levels) -> list[dict]:
    """Scene ``k`` at every level -> one row per level (errors, RMS; or the refusal's reason)."""
    qs = cell.random_poses(np.random.default_rng([seed, k]), poses)
    names = [f"p{i}" for i in range(poses)]
    rows = []
    for i, (noise, blur) in enumerate(levels):
        rng = np.random.default_rng([seed, k, 1 + i])
        images = [cell.render_q(q, rng, noise, blur) for q in qs]
        row: dict = {"scene": k, "noise": noise, "blur": blur}
        try:
            res = cal.calibrate_images(images, qs, names, cell.marker, cell.intr)
        except cal.CalibrationError as e:
            rows.append({**row, "refused": str(e).splitlines()[0]})
            continue
        dp, dr = pose_errors(res.T_base_cam, cell.T_base_cam)
        dm, _ = pose_errors(res.T_flange_marker, cell.T_flange_marker)
        rows.append({**row, "cam_mm": round(dp, 3), "cam_deg": round(dr, 4), "marker_mm": round(dm, 3),
                     "rms_px": round(res.rms_px, 3), "rms_mm": round(res.rms_mm, 3), "skipped": len(res.skipped),
                     "outliers": len(res.outliers)})
    return rows


def summarize(rows: list[dict], levels) -> list[dict]:
    """Per level: median and max over its solved scenes, and the count refused."""
    out = []
    for noise, blur in levels:
        mine = [r for r in rows if r["noise"] == noise and r["blur"] == blur]
        ok = [r for r in mine if "refused" not in r]
        s: dict = {"noise": noise, "blur": blur, "scenes": len(mine), "refused": len(mine) - len(ok)}
        for key in ("cam_mm", "cam_deg", "marker_mm", "rms_px", "rms_mm"):
            v = np.asarray([r[key] for r in ok])
            s[key] = {"median": round(float(np.median(v)), 4), "max": round(float(v.max()), 4)} if len(v) else None
        out.append(s)
    return out


def markdown(summary: list[dict], scenes: int, poses: int) -> str:
    def mm(x, f=".2f"):
        return "-" if x is None else f"{x['median']:{f}} / {x['max']:{f}}"

    lines = [f"| pixel noise (grey levels), blur σ | camera position error, median / max of {scenes} scenes | "
             "rotation error | marker offset error | corner RMS, median / max | refused |",
             "|---|---|---|---|---|---|"]
    for s in summary:
        blur = "none" if s["blur"] == 0 else f"{s['blur']:g} px"
        lines.append(f"| {s['noise']:g}, {blur} | {mm(s['cam_mm'])} mm | {mm(s['cam_deg'], '.3f')}° | "
                     f"{mm(s['marker_mm'])} mm | {mm(s['rms_px'])} px | {s['refused']} / {s['scenes']} |")
    return "\n".join(lines) + f"\n\n({poses} poses per scene.)\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", nargs="+", type=parse_level, default=list(LEVELS),
                    help="noise:blur pairs (grey levels : px); default: docs/real_robot.md's four")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--poses", type=int, default=12, help="per scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="write the results here and the table beside (.md)")
    a = ap.parse_args(argv)
    if a.scenes < 1 or a.poses < 1:
        ap.error("--scenes and --poses must be >= 1")
    command = " ".join(["bench/calibration_noise.py", *(sys.argv[1:] if argv is None else argv)])
    cell, rows, t0 = SyntheticCell.default(), [], time.perf_counter()
    for k in range(a.scenes):
        rows += run_scene(cell, k, a.poses, a.seed, a.levels)
        print(f"scene {k + 1}/{a.scenes}: " + ", ".join(f"{r['noise']:g}:{r['blur']:g} "
              + (f"{r['cam_mm']:.2f} mm" if "refused" not in r else "refused") for r in rows[-len(a.levels):]),
              file=sys.stderr, flush=True)
    summary = summarize(rows, a.levels)
    table = markdown(summary, a.scenes, a.poses)
    print(table)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"command": command, "date": time.strftime("%Y-%m-%d"),
                                      "wall_s": round(time.perf_counter() - t0, 1), "summary": summary,
                                      "scenes": rows}, indent=1) + "\n")
        a.json.with_suffix(".md").write_text(f"# Calibration against image noise\n\n`{command}`, "
                                             f"{time.strftime('%Y-%m-%d')}\n\n{table}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
