"""A service process's CPU scheduling priority (its nice value), by its place in the control chain.

Where every service shares a few cores (the 2-core development machine, one industrial PC beside the arm),
the kernel's fair scheduler gives each runnable thread the same share, so a burst of the depth renderer, the
perception network or the dashboard can delay a joint state or a joint command past its 20 ms tick. The nodes
that the 50 Hz command stream passes through (the arm's side: the sim or the Indy7 bridge; the router, which
forwards every message; the ik, the last stage before the robot) run at a lower nice value than the learned
stack, and the dashboard at a higher one (:attr:`cobotguard.graph.NodeSpec.nice`). Nice, not a
real-time class: a SCHED_FIFO thread that spins (an IK solve, a render) would starve the others outright;
nice weights shares (-10 against 0 is about 9 : 1) and starves nobody.

Applied by ``cobotguard <node>`` (:mod:`cobotguard.cli`) before the service module is imported, so every thread
the process starts later (Zenoh's, torch's) inherits it: on Linux the nice value is per thread. Lowering it needs
root, ``CAP_SYS_NICE`` or an ``RLIMIT_NICE`` that allows it; without it the process runs at its inherited value
and logs a warning, never fails. In compose the containers run as an unprivileged user and get the weight as
``cpu_shares`` instead (between containers the scheduler weighs cgroups, not nice values:
:func:`cobotguard.graph.cpu_shares`). An ``RLIMIT_NICE`` there would need an engine that may raise hard limits,
and not every one may (this project's development machine's may not: compose then fails to start the container).
``COBOTGUARD_PRIORITY=off`` leaves every process at its inherited value (to measure the difference:
docs/benchmarks.md, "Scheduling priority").
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("cobotguard.priority")

ENV = "COBOTGUARD_PRIORITY"


def enabled(environ: os._Environ | dict | None = None) -> bool:
    value = (os.environ if environ is None else environ).get(ENV, "on").strip().lower()
    if value not in ("on", "off", "1", "0", "true", "false", ""):
        raise ValueError(f"{ENV}={value!r}: expected on or off")
    return value not in ("off", "0", "false")


def apply(name: str, nice: int) -> int | None:
    """Set the calling thread's nice value to ``nice`` (threads started afterwards inherit it). Returns the value
    now in force, or None when it is left alone (``COBOTGUARD_PRIORITY=off``, or ``nice`` is 0)."""
    if not -20 <= nice <= 19:
        raise ValueError(f"{name}: nice {nice} outside -20..19")
    if nice == 0 or not enabled():
        return None
    current = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except PermissionError:
        log.warning("%s: cannot set nice %d (needs root, CAP_SYS_NICE or RLIMIT_NICE); running at nice %d, so a "
                    "loaded machine may delay its ticks", name, nice, current)
        return current
    now = os.getpriority(os.PRIO_PROCESS, 0)
    log.info("%s: nice %d -> %d", name, current, now)
    return now


def thread(name: str, nice: int) -> None:
    """Raise the calling thread's nice value to ``nice`` (a heavy worker inside a high-priority process: the sim's
    depth renderer, which stands in for a camera, and the ik's tracked perception run at the learned stack's
    value, not at the control chain's). Raising needs no privilege; a thread already at or above it is left."""
    if not enabled():
        return
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if nice > current:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        log.info("%s: thread nice %d -> %d", name, current, nice)
