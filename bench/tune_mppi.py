"""Sweep of the MPPI baseline's config on the MuJoCo scenarios (headless eval, the same pipeline as ``cobotguard eval
--controller mppi``), one field changed at a time from the defaults (``MppiConfig``; nested: ``weights.collision``):

    .venv/bin/python bench/tune_mppi.py --trials 1 --seed 100 --base samples=500 --grid noise_std_rad_s2=0.3,1.0

One line per setting, as ``bench/tune_apf.py`` prints. Tune on seeds other than the reported ones (seed 0).
"""

from __future__ import annotations

import tyro
from cobotguard.control.mppi import MppiConfig, MppiController
from tune_apf import TuneArgs, sweep


def main(args: TuneArgs) -> None:
    sweep("mppi", MppiController, MppiConfig(), args)


if __name__ == "__main__":
    main(tyro.cli(TuneArgs))
