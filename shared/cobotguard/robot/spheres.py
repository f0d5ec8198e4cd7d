"""The body's collision spheres, from the robot table's primitives (numpy): one definition for the batched
training sim (``cobotguard_train.sim.kinematics``, its cost indicators) and the APF baseline's control points
(``cobotguard.control.apf``).

Frames: centres are in their link's frame ``link_<i>`` [m]; ``T_base_link @ centre`` puts them in base.
"""

from __future__ import annotations

import math

import numpy as np

from cobotguard.geometry import rpy_to_matrix
from cobotguard.robot.table import INDY7, Primitive, RobotTable

# Collision spheres are spaced at most this fraction of their radius apart along a primitive's axis: the
# envelope then sags by r * (1 - sqrt(1 - 0.25^2 / 4)) < 1 % of r between neighbours.
SPHERE_SPACING = 0.5


def primitive_spheres(p: Primitive) -> tuple[np.ndarray, np.ndarray]:
    """One primitive (in its link frame) -> sphere centres (S, 3) and radii (S,).

    Capsules are exact unions of spheres along their segment. A cylinder (r, L) gets spheres of radius r
    whose centres span its axis to r/2 inside each end face: the spheres then overshoot the flat faces by
    up to r/2 at the axis and miss the rim corners by about 0.12 r (conservative on average, good enough for
    a cost indicator; the camera renders the exact cylinder).
    """
    R = rpy_to_matrix(p.rpy)
    r = p.radius_m
    if p.kind == "sphere":
        return np.asarray(p.xyz)[None], np.array([r])
    if p.kind == "capsule":
        half = p.length_m / 2.0
    elif p.kind == "cylinder":
        half = max(p.length_m / 2.0 - r / 2.0, 0.0)
    else:
        raise ValueError(f"no sphere model for primitive kind {p.kind!r}")
    n = max(1, int(math.ceil(2.0 * half / (SPHERE_SPACING * r))) + 1) if half > 0 else 1
    zs = np.linspace(-half, half, n) if n > 1 else np.zeros(1)
    centres = np.asarray(p.xyz)[None] + zs[:, None] * R[:, 2][None]
    return centres, np.full(n, r)


def link_spheres(robot: RobotTable = INDY7, links: tuple[str, ...] | None = None
                 ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The spheres of ``links`` (default: every link but the base ``link0``, which sits on the table) ->
    (link name per sphere (S,), centres (S, 3) in their link frame, radii (S,)), in table order."""
    links = links or tuple(j.child for j in robot.joints)
    names: list[str] = []
    cen, rad = [], []
    for link in robot.links:
        if link.name not in links:
            continue
        for p in link.primitives:
            c, r = primitive_spheres(p)
            names += [link.name] * len(r)
            cen.append(c)
            rad.append(r)
    return names, np.concatenate(cen), np.concatenate(rad)
