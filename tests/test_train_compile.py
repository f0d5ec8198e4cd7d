"""The torch.compile path of the training camera (used on GPUs: 126 k env-steps/s on an H100 vs 47 k eager)
gives the same depth as the eager path (checked here on the CPU through inductor's C++ backend)."""

import pytest
import torch

pytestmark = pytest.mark.slow


def test_compiled_cast_matches_eager():
    from cobotguard_train.sim import camera as cam
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.env import BatchedSim

    sim = BatchedSim(TASKS["default"], 4, "cpu")
    st = sim.reset(torch.Generator().manual_seed(0))
    prims = sim.render_prims(st, sim.kin.link_transforms(st.q))
    eager = cam.cast(st.cam_pos, st.cam_R, sim.rays, prims, torch.Generator().manual_seed(5))
    cam.use_compiled(True)
    try:
        compiled = cam.cast(st.cam_pos, st.cam_R, sim.rays, prims, torch.Generator().manual_seed(5))
    finally:
        cam.use_compiled(False)
    hit = torch.isfinite(eager) & (eager > 0)
    assert hit.float().mean() > 0.2  # the scene is actually seen
    assert torch.equal(hit, torch.isfinite(compiled) & (compiled > 0))
    assert (eager[hit] - compiled[hit]).abs().max() < 1e-5


def test_compiled_arm_tick_is_one_graph_and_matches_eager():
    """The tick's fixed-shape part (``BatchedSim._arm_tick``) traces as one graph that stays valid from step to
    step (no graph break, no recompilation: a reset's aliased tensors or a data-dependent shape would cause
    either), and computes what the eager tick does. ``aot_eager`` checks the capture without inductor's code
    generation, which takes minutes on two cores (docs/training_sim.md)."""
    from cobotguard_train.sim import env as sim_env
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.safety import BatchedSafetyFilter
    from torch._dynamo.utils import counters

    def run(compiled: bool):
        sim_env.use_compiled(camera=False, arm=compiled, backend="aot_eager", fullgraph=True)
        try:
            sim = sim_env.BatchedSim(TASKS["default"], 16, "cpu", render=False, labels=False)
        finally:
            sim_env.use_compiled(camera=False, arm=False)
        # the filter as on CUDA, where the compiled tick runs (5 halvings a pass: a quarter of the CPU's graph)
        sim.safety = BatchedSafetyFilter(sim.kin, sim.cfg.control_dt_s, levels_per_pass=5)
        g = torch.Generator().manual_seed(0)
        st = sim.reset(g)
        action = 0.05 * torch.randn(16, 6, generator=torch.Generator().manual_seed(1))
        for _ in range(60):  # episodes end and restart in some envs (the first reset spreads their clocks)
            st = sim.step(st, action, g)
        return st

    torch._dynamo.reset()
    counters.clear()
    compiled = run(True)
    assert counters["stats"]["unique_graphs"] == 1  # traced once, reused for all 60 steps
    eager = run(False)
    for name in ("q", "qdot", "q_des_1", "tcp_pos", "tool_corners", "target_pos"):
        assert torch.allclose(getattr(compiled, name), getattr(eager, name), atol=1e-5), name
    for k in eager.costs:
        assert torch.equal(compiled.costs[k], eager.costs[k]), k
    assert bool(eager.done.any() | (eager.t < 60).any())  # some env restarted its episode on the way
