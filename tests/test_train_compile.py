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
