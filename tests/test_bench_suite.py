"""``make bench``'s suite (bench/suite.py), smoke-run at its smallest: every part writes its JSON and table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("warp")
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_quick_suite_writes_every_part(tmp_path):
    if not (ROOT / "models" / "perception.pt").is_file():
        pytest.skip("the shipped models are not in this checkout")
    r = subprocess.run([sys.executable, "bench/suite.py", "--quick", "--only", "table2", "timing", "scalability",
                        "--rows", "nominal", "gt-apf", "--trials", "1", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    t2 = json.loads((tmp_path / "table2.json").read_text())
    assert t2["command"].startswith("bench/suite.py --quick")
    rows = {x["row"]: x for x in t2["results"]}
    assert set(rows) == {"nominal", "gt-apf"} and not any("skipped" in x for x in rows.values())
    nominal, apf = rows["nominal"]["scenarios"], rows["gt-apf"]["scenarios"]
    assert set(nominal) == {"static_center", "crossing_0.2", "crossing_0.4"}
    assert all(c["trials"] == 1 for c in nominal.values())
    assert all(c["collision"] == 1 for c in nominal.values())  # the nominal controller drives into every obstacle
    assert apf["static_center"]["collision"] == 0  # APF on ground truth goes around the static box
    timing = json.loads((tmp_path / "timing.json").read_text())["results"]
    assert timing["mppi_over_ours_median"] > 1 and timing["ours_per_tick"]["n"] == 20
    scal = json.loads((tmp_path / "scalability.json").read_text())["results"]
    assert [s["obstacles"] for s in scal] == [1, 6] and scal[1]["hull"]["tracks_median"] >= 3
    md = (tmp_path / "suite.md").read_text()
    assert "ground truth + APF |" in md and "MPPI / ours (median)" in md
