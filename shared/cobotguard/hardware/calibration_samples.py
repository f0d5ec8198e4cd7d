"""The calibration samples directory: what ``cobotguard calibrate-camera capture`` writes and ``solve`` reads.

One pose is two files with the same stem, ``pose_000.png`` (the image: 8-bit grey for infrared, BGR for colour)
and ``pose_000.json``::

    {"format": "cobotguard/calibration-sample", "version": 1,
     "q_rad": [6 floats],                 # measured joints (state/joints) once the arm had settled
     "stream": "infrared1",               # the RealSense stream the image is from: infrared1 | color
     "intrinsics": {"width_px", "height_px", "fx", "fy", "cx", "cy", "dist": [5]},   # of that stream [px]
     "T_depth_stream": [[4 x 4]],         # that stream's optical frame -> the depth optical frame (identity for
                                          # infrared1, the depth frame's own imager)
     "marker": {"dictionary", "marker_id", "size_m"},
     "stamp_ns": int}                     # when it was taken (host clock), for the record

Every pose of a directory must share the stream, intrinsics, ``T_depth_stream`` and marker: they are one
calibration of one camera frame. A directory can also be written by hand or by another tool in this shape.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cobotguard.hardware.calibration import CalibrationError, Intrinsics, MarkerSpec

FORMAT = "cobotguard/calibration-sample"
VERSION = 1
STREAMS = ("infrared1", "color")


@dataclass(frozen=True)
class SampleSet:
    """A loaded samples directory: ``names`` (N,) stems, ``images`` N arrays, joints ``q_rad`` (N, 6), and what
    the poses share: ``intrinsics``, ``T_depth_stream`` (4, 4), ``marker``, ``stream``."""

    names: tuple[str, ...]
    images: tuple[np.ndarray, ...]
    q_rad: np.ndarray
    intrinsics: Intrinsics
    T_depth_stream: np.ndarray
    marker: MarkerSpec
    stream: str


def save_sample(directory: str | Path, index: int, image: np.ndarray, q_rad, intrinsics: Intrinsics,
                marker: MarkerSpec, stream: str = "infrared1", T_depth_stream: np.ndarray | None = None,
                stamp_ns: int = 0) -> Path:
    """Write pose ``index`` (``pose_{index:03d}.png`` + ``.json``) into ``directory``; returns the JSON's path."""
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {STREAMS}, got {stream!r}")
    q = np.asarray(q_rad, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"q_rad must be 6 finite joint angles, got {q}")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    stem = d / f"pose_{index:03d}"
    if not cv2.imwrite(str(stem.with_suffix(".png")), image):
        raise OSError(f"could not write {stem}.png")
    T = np.eye(4) if T_depth_stream is None else np.asarray(T_depth_stream, dtype=float)
    meta = {"format": FORMAT, "version": VERSION, "q_rad": q.tolist(), "stream": stream,
            "intrinsics": intrinsics.to_json(), "T_depth_stream": T.tolist(), "marker": marker.to_json(),
            "stamp_ns": int(stamp_ns)}
    path = stem.with_suffix(".json")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(meta, indent=1) + "\n")
    os.replace(tmp, path)  # the JSON last and atomically: a half-written pose has no JSON and is not a sample
    return path


def load_samples(directory: str | Path, marker: MarkerSpec | None = None) -> SampleSet:
    """Read every ``*.json`` sample of ``directory`` (sorted by name). ``marker`` overrides the samples' own
    (e.g. a corrected size); :class:`CalibrationError` naming the file when something is missing or disagrees."""
    d = Path(directory)
    if not d.is_dir():
        raise CalibrationError(f"{d}: no such samples directory (write one with `cobotguard calibrate-camera "
                               "capture --samples DIR`)")
    files = sorted(p for p in d.glob("*.json") if not p.name.startswith("."))
    if not files:
        raise CalibrationError(f"{d}: no samples (*.json + *.png per pose)")
    names, images, qs, shared = [], [], [], None
    for f in files:
        meta = _read(f)
        png = f.with_suffix(".png")
        image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise CalibrationError(f"{png}: missing or unreadable image for {f.name}")
        try:
            q = np.asarray(meta["q_rad"], dtype=float)
            intr = Intrinsics.from_json(meta["intrinsics"])
            T = np.asarray(meta.get("T_depth_stream", np.eye(4).tolist()), dtype=float)
            m = MarkerSpec(**meta["marker"]) if marker is None else marker
            stream = meta.get("stream", "infrared1")
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{f}: malformed sample ({type(exc).__name__}: {exc})") from None
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise CalibrationError(f"{f}: q_rad must be 6 finite joint angles [rad], got {meta['q_rad']!r}")
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise CalibrationError(f"{f}: T_depth_stream must be a finite 4 x 4 matrix")
        if (image.shape[1], image.shape[0]) != (intr.width_px, intr.height_px):
            raise CalibrationError(f"{png}: image is {image.shape[1]}x{image.shape[0]}, the intrinsics say "
                                   f"{intr.width_px}x{intr.height_px}")
        key = (stream, intr, tuple(T.ravel()), m)
        if shared is None:
            shared = key
        elif key != shared:
            raise CalibrationError(f"{f}: its stream, intrinsics, T_depth_stream or marker differ from "
                                   f"{files[0].name}'s; one calibration needs one camera stream and one marker")
        names.append(f.stem)
        images.append(image)
        qs.append(q)
    stream, intr, T, m = shared
    return SampleSet(tuple(names), tuple(images), np.stack(qs), intr, np.asarray(T).reshape(4, 4), m, stream)


def _read(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"{path}: unreadable sample ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CalibrationError(f"{path}: not a calibration sample (format {FORMAT!r} expected)")
    if meta.get("version") != VERSION:
        raise CalibrationError(f"{path}: sample version {meta.get('version')!r} is not supported ({VERSION})")
    return meta
