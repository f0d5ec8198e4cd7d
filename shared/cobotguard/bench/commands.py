"""The user command a benchmark plays for a scenario, built in one place for the bench scripts (bench/*.py).

Imports only the scenario and the observation types (no MuJoCo, Pinocchio or torch), so the benches that run on
a GPU machine with ``PYTHONPATH=shared`` alone (bench/mppi_timing.py) can use it.
"""

from __future__ import annotations

from cobotguard.control.observation import CommandState
from cobotguard.interface.commands import Goal
from cobotguard.scenario import Scenario


def scenario_command(sc: Scenario, t_s: float | None = None) -> CommandState:
    """The command state of scenario ``sc``: its goal path's target at ``t_s`` [s] (None: the final target, the
    last waypoint), in the scenario's mode and tool, not stopped. The goal's position and rpy are plain floats."""
    p, rpy = sc.goal_path.final_target() if t_s is None else sc.goal_path.target_at(t_s)
    return CommandState(Goal(tuple(map(float, p)), tuple(map(float, rpy))), sc.mode, sc.tool)  # type: ignore[arg-type]
