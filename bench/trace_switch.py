"""Tick-by-tick trace of the learned stack's switch around a trial's first body contact (headless, as ``cobotguard
eval --controller ours`` runs it): time, the active controller (i: IK refining, p: policy), the critic V (Eq. 3) and
an X on each tick in contact. How the release (``ArbiterConfig.release_ticks``) was found (docs/benchmarks.md,
"The switch's release"):

    .venv/bin/python bench/trace_switch.py --scenario crossing_0.4 --seeds 7 37 43 --release-ticks 0
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cobotguard import eval as ev
from cobotguard.bench.commands import scenario_command
from cobotguard.control.arbiter import ArbiterConfig
from cobotguard.control.pipeline import PipelineConfig
from cobotguard.eval_stack import DeployedStack, StackConfig
from cobotguard.scenario import load_scenario
from cobotguard.sim.world import SimWorld


def trace(scenario: str, seed: int, runner: ev.EvalRunner, last: dict) -> list[tuple[float, str, float | None, bool]]:
    sc = load_scenario(scenario).randomized(seed)
    world = SimWorld(sc, seed=seed)
    runner.reset(seed)
    dt, rows = 1.0 / ev.CONTROL_HZ, []
    for k in range(int(round(sc.duration_s * ev.CONTROL_HZ))):
        t = k * dt
        out = runner.tick(world, t, scenario_command(sc, t))
        if out.q_cmd_rad is not None:
            world.apply_command(out.q_cmd_rad)
        world.step(dt)
        c = last.get("critic")
        v = None if c is None else max(c.value[0], c.value[1] if world.mode == "protective" else 0.0)
        rows.append((t, out.controller, v, world.contacts().body))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="crossing_0.4")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000])
    ap.add_argument("--release-ticks", type=int, default=ArbiterConfig().release_ticks)
    ap.add_argument("--before-s", type=float, default=1.0, help="trace this long before the first contact")
    a = ap.parse_args()
    stack = DeployedStack(StackConfig(Path("models/perception.pt"), Path("models/policy.pt")), 1.0 / ev.CONTROL_HZ)
    last: dict = {}
    step = stack.step

    def recording(*args, **kw):  # the stack's output of each tick, for its critic
        out = step(*args, **kw)
        last["critic"] = out.critic
        return out

    stack.step = recording
    cfg = PipelineConfig(rate_hz=ev.CONTROL_HZ, arbiter=ArbiterConfig(release_ticks=a.release_ticks))
    runner = ev.EvalRunner("ours", cfg, stack=stack)
    for seed in a.seeds:
        rows = trace(a.scenario, seed, runner, last)
        hit = next((r for r in rows if r[3]), None)
        print(f"seed {seed}: " + ("no contact" if hit is None else f"first contact at {hit[0]:.2f} s ({hit[1]})"))
        if hit is not None:
            seg = [r for r in rows if hit[0] - a.before_s <= r[0] <= hit[0] + 0.2]
            print(" ".join(f"{t:.2f}:{c[0]}{'' if v is None else f'{v:.2f}'}{'X' if x else ''}" for t, c, v, x in seg))


if __name__ == "__main__":
    main()
