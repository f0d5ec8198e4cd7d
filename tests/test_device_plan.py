"""Several device chunks side by side in one call, at toy scale on the CPU: minutes fitted to the budget, the
folders packed into few files and restored, a job past the budget killed before the packing, bad plans refused."""

import json
import re
import sys

import pytest
from cobotguard_train import device_plan as dp

TEACHER = "models/candidates/policy-teacher-it616.pt"
PERCEPTION = "models/candidates/perception-s3-it288.pt"


def test_minutes_follow_the_budget_and_bad_plans_are_refused(tmp_path):
    train = dp.Job("t", ("policy",), reserve_s=60)
    assert dp.minutes_for(train, budget_s=570, margin_s=30) == 8.0
    assert dp.minutes_for(train, budget_s=110, margin_s=30) is None  # 20 s of training: skipped
    assert dp.minutes_for(dp.Job("e", ("eval",), reserve_s=400), budget_s=100, margin_s=30) == 0.0
    for bad in ({"jobs": [{"name": "a/b", "args": ["policy"]}]},
                {"jobs": [{"name": "a.b", "args": ["policy"]}]},  # "." separates <name>.<k>.tar
                {"jobs": [{"name": "logs", "args": ["policy"]}]},
                {"jobs": [{"name": "a", "args": ["train"]}]},
                {"jobs": [{"name": "a", "args": ["policy", "--minutes", "3"]}]},
                {"jobs": [{"name": "a", "args": ["policy"]}, {"name": "a", "args": ["eval"]}]},
                {"jobs": [{"name": f"j{i}", "args": ["eval"]} for i in range(8)]}):  # 8 jobs + logs > 8 files
        (tmp_path / "p.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError):
            dp.load_plan(tmp_path / "p.json")
    (tmp_path / "p.json").write_text("{not json")
    assert dp.main(["run", str(tmp_path / "p.json"), "--budget-s", "60", "--out", str(tmp_path / "o")]) == 2


def test_pack_refuses_more_files_than_a_call_brings_back(tmp_path):
    for i in range(5):
        (tmp_path / f"j{i}").mkdir()
        (tmp_path / f"j{i}" / "big.pt").write_bytes(b"x" * 2048)
    with pytest.raises(RuntimeError, match="more than 8"):
        dp.pack(tmp_path, [f"j{i}" for i in range(5)], split_mib=1 / 1024)  # 5 tars + 5 split files > 8
    assert all((tmp_path / f"j{i}" / "big.pt").exists() for i in range(5))  # nothing moved before the refusal
    # a perception chunk: two weight files that fit one by one but not together -> one comes beside the tar
    perc = tmp_path / "perc" / "checkpoint"
    perc.mkdir(parents=True)
    for name in ("model.pt", "target.pt"):
        (perc / name).write_bytes(b"w" * 600_000)
    (perc / "meta.pt").write_bytes(b"m" * 1000)
    made = dp.pack(tmp_path, ["perc"], split_mib=1)
    assert made == ["perc.1.tar", "perc.tar"]
    # every name is one a device call brings back (letters, digits, '.', '_', '-': docs/gpu_training.md); the
    # '@' names of the first version were left out by the call of 2026-12-17 (a perception checkpoint lost)
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", n) for n in made), made
    back = tmp_path / "back"
    dp.unpack(tmp_path, back)
    assert sorted(f.name for f in (back / "perc" / "checkpoint").iterdir()) == ["meta.pt", "model.pt", "target.pt"]
    assert (back / "perc" / "checkpoint" / "model.pt").read_bytes() == b"w" * 600_000


def test_pack_leaves_resume_checkpoints_behind_before_any_model(tmp_path, monkeypatch):
    """A call brings back 64 MiB in all; past it the call of 2026-12-22 lost one job's tar (its model with it).
    Now whole checkpoints go first, the largest first, and the exported models always come back."""
    for name, ckpt in (("a", 500_000), ("b", 300_000)):
        (tmp_path / name / "checkpoint").mkdir(parents=True)
        (tmp_path / name / "checkpoint" / "model.pt").write_bytes(b"c" * ckpt)
        (tmp_path / name / "perception.pt").write_bytes(name.encode() * 200_000)
    made = dp.pack(tmp_path, ["a", "b"], split_mib=1, total_mib=1.0)  # 1.2 MB of files, 1.05 MB allowed
    back = tmp_path / "back"
    dp.unpack(tmp_path, back)
    assert not (back / "a" / "checkpoint").exists() and (back / "b" / "checkpoint" / "model.pt").exists()
    assert (back / "a" / "perception.pt").read_bytes() == b"a" * 200_000
    assert json.loads((back / "logs" / "dropped.json").read_text())["dropped"] == ["a/checkpoint"]
    assert "logs.tar" in made
    for name in ("c", "d"):  # models alone over the total: refused before anything is removed
        (tmp_path / name / "checkpoint").mkdir(parents=True)
        (tmp_path / name / "checkpoint" / "x.pt").write_bytes(b"x" * 1000)
        (tmp_path / name / "policy.pt").write_bytes(b"p" * 800_000)
    with pytest.raises(RuntimeError, match="even without"):
        dp.pack(tmp_path, ["c", "d"], split_mib=1, total_mib=1.0)
    assert (tmp_path / "c" / "checkpoint" / "x.pt").exists()
    # a policy chunk's one-file checkpoint over the file limit (an End-to-End student's, of 2026-12-22, stopped
    # the whole packing): left behind, the rest packed
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "checkpoint.pt").write_bytes(b"k" * 300_000)
    (tmp_path / "e" / "policy.pt").write_bytes(b"p" * 1000)
    monkeypatch.setattr(dp, "MAX_FILE_MIB", 0.25)
    assert "e.tar" in dp.pack(tmp_path, ["e"], split_mib=1, total_mib=10)
    assert not (tmp_path / "e.1.tar").exists()


def test_jobs_wait_for_gpu_memory_and_get_the_minutes_left(tmp_path):
    """Two 50 GB jobs on an 80 GB card run one after the other (a 10 GB one, next in the plan, beside the first;
    jobs start in plan order), the second with
    the minutes left when it starts; a stand-in interpreter plays device_chunk (sleeps, writes its folder)."""
    fake = tmp_path / "fake-python"
    fake.write_text("#!/bin/sh\nout=''; prev=''; for a in \"$@\"; do [ \"$prev\" = --out ] && out=$a; prev=$a; done\n"
                    "mkdir -p \"$out\"; echo \"$@\" > \"$out/args\"; sleep 2\n")
    fake.chmod(0o755)
    plan = [dp.Job("a", ("policy",), reserve_s=5, min_minutes=0.01, gpu_gb=50),
            dp.Job("c", ("eval",), gpu_gb=10),
            dp.Job("b", ("policy",), reserve_s=5, min_minutes=0.01, gpu_gb=50)]
    summary = dp.run(plan, budget_s=60, out=tmp_path / "out", margin_s=5, python=str(fake), gpu_gb=80)
    jobs = summary["jobs"]
    assert summary["gpu_gb"] == 80 and all(jobs[n]["rc"] == 0 for n in "abc"), summary
    assert jobs["a"]["started_at_s"] < 1 and jobs["c"]["started_at_s"] < 1  # c fits beside a
    assert jobs["b"]["started_at_s"] >= 2  # only after a ended
    assert jobs["b"]["minutes"] < jobs["a"]["minutes"] == round((60 - 5 - 5) / 60, 2)
    back = tmp_path / "back"
    dp.unpack(tmp_path / "out", back)
    assert "--minutes" in (back / "b" / "args").read_text() and "--minutes" not in (back / "c" / "args").read_text()


@pytest.mark.slow
@pytest.mark.serial
def test_a_plan_runs_side_by_side_packs_and_unpacks(tmp_path):
    tiny = {"num_envs": 8, "steps_per_env": 2}
    plan = {"jobs": [
        # each reserve covers its job's start-up, export and rows with room on a slow 2-core machine (2026-12-24:
        # at 30 s the student's overhead of 30 s got it killed, its machine a third slower than the last)
        {"name": "teacher", "reserve_s": 35, "min_minutes": 0.1,
         "args": ["policy", "--device", "cpu", "--resume", "models/candidates/resume/teacher",
                  "--set", json.dumps(tiny)]},
        {"name": "dclear", "reserve_s": 45, "min_minutes": 0.1,
         "args": ["distill", "--device", "cpu", "--teacher", TEACHER, "--perception", PERCEPTION,
                  "--set", json.dumps({**tiny, "student_input": "clearance", "beta_iterations": 1}),
                  "--eval-episodes", "2", "--eval-episode-s", "0.1", "--eval-tasks", "static",
                  "--eval-thresholds", "0.65"]},
        {"name": "later", "reserve_s": 500, "args": ["policy", "--device", "cpu"]},  # does not fit: skipped
    ]}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    out, back = tmp_path / "out", tmp_path / "back"
    # split at 2 MiB: the teacher's checkpoint (2.6 MB) comes back beside its tar, the student's (1.1 MB) inside
    assert dp.main(["run", str(tmp_path / "plan.json"), "--budget-s", "70", "--margin-s", "8", "--out", str(out),
                    "--split-mib", "2"]) == 0
    files = sorted(p.name for p in out.iterdir())
    assert files == ["dclear.tar", "logs.tar", "teacher.1.tar", "teacher.tar"]
    dp.unpack(out, back)
    assert (back / "teacher" / "checkpoint.pt").stat().st_size > 2**20
    assert (back / "teacher" / "policy.pt").exists() and (back / "dclear" / "policy.pt").exists()
    rows = [json.loads(x) for x in (back / "dclear" / "table3.jsonl").read_text().splitlines()]
    assert [(r["task"], r["mode"], r["critic_threshold"]) for r in rows] == [
        ("static", "protective", 0.65), ("static", "engage", 0.65)]
    summary = json.loads((back / "logs" / "plan_summary.json").read_text())
    assert summary["jobs"]["later"]["skipped"] and summary["jobs"]["teacher"]["rc"] == 0
    assert summary["jobs"]["teacher"]["minutes"] == round((70 - 8 - 35) / 60, 2)
    # the teacher resumed: its curves go on from the shipped run's iterations
    curves = [json.loads(x) for x in (back / "teacher" / "curves.jsonl").read_text().splitlines()]
    assert curves[-1]["iteration"] > 616


@pytest.mark.slow  # not serial: it only asks that the job be killed at the budget, which load cannot change
def test_a_job_past_the_budget_is_killed_and_the_rest_still_comes_back(tmp_path):
    plan = {"jobs": [
        # an eval of many episodes cannot finish in 15 s on the CPU
        {"name": "slow", "args": ["eval", "--device", "cpu", "--policy", "models/policy.pt", "--perception",
                                  "models/perception.pt", "--eval-episodes", "4096", "--eval-tasks", "static"]},
    ]}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    out = tmp_path / "out"
    rc = dp.main(["run", str(tmp_path / "plan.json"), "--budget-s", "15", "--margin-s", "3", "--out", str(out)])
    assert rc == 1  # a killed job is a failure of the call's command
    assert "logs.tar" in {p.name for p in out.iterdir()} <= {"logs.tar", "slow.tar"}  # slow/: if made in time
    dp.unpack(out, tmp_path / "back")
    summary = json.loads((tmp_path / "back" / "logs" / "plan_summary.json").read_text())
    assert summary["jobs"]["slow"]["killed_at_s"] < 15 and summary["jobs"]["slow"]["rc"] != 0
    assert sys.executable in (tmp_path / "back" / "logs" / "slow.log").read_text().splitlines()[0]


def test_the_queued_plans_load_and_name_files_that_are_in_the_tree():
    """Every plan in training/device_plans is one load_plan accepts; those still to run (no "ran") name only model
    files and folders the tree holds, so that a device call does not start for a job that cannot."""
    from pathlib import Path

    plans = sorted(Path("training/device_plans").glob("*.json"))
    assert plans
    for path in plans:
        jobs = dp.load_plan(path)
        if "ran" in json.loads(path.read_text()):
            continue
        missing = [a for j in jobs for a in j.args if a.startswith(("models/", "runs/")) and not Path(a).exists()]
        assert not missing, f"{path.name}: {missing}"
