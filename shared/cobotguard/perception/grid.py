"""The bus encoding of a voxel grid, defined here once (``docs/interface.md``, next to ``VoxelGrid``).

A ``VoxelGrid`` carries the workspace grid (``INDY7.workspace``: 12 x 20 x 12 cells of 0.05 m, ``origin_m`` its
lower corner) as ``nx * ny * nz`` bytes in C order, x slowest: cell (i, j, k) is byte ``(i * ny + j) * nz + k``
and its centre is ``origin_m + (i + 0.5, j + 0.5, k + 0.5) * voxel_m``. One byte per cell, two meanings by key:

- ``perception/voxels`` (the measured input grid): ``FREE`` = 0 (seen empty: the depth ray through the cell
  reached beyond it), ``UNKNOWN`` = 127 (not seen: outside the image or the range, occluded, or its pixel gave
  no return), ``OCCUPIED`` = 255 (a depth point fell inside). No other value.
- ``perception/occupancy`` (the model's prediction): ``round(255 * p)`` for an occupancy probability p in
  [0, 1].

Both read the same way with one threshold: a byte >= 128 is occupied (p >= 0.5; the dashboard's voxel view
draws exactly those), and 127 = unknown sits just below it, so a viewer that knows nothing of the three states
shows the occupied cells only.
"""

from __future__ import annotations

import numpy as np

from cobotguard.interface import messages as M
from cobotguard.robot.table import INDY7, Workspace

FREE, UNKNOWN, OCCUPIED = 0, 127, 255
STATES = (FREE, UNKNOWN, OCCUPIED)
OCCUPIED_THRESHOLD = 128  # byte >= this: occupied (measured) / p >= 0.5 (predicted)


def encode_grid(cells: np.ndarray, seq: int, origin_stamp_ns: int, workspace: Workspace = INDY7.workspace,
                now_ns: int | None = None):
    """(nx, ny, nz) uint8 cells (states or ``occupancy_bytes``) -> a stamped ``messages.VoxelGrid``.

    ``origin_stamp_ns``: the depth frame's origin stamp, so latency traces back to the sensor frame."""
    cells = np.asarray(cells)
    if cells.shape != workspace.dims or cells.dtype != np.uint8:
        raise ValueError(f"cells must be {workspace.dims} uint8, got {cells.shape} {cells.dtype}")
    msg = M.stamp(M.VoxelGrid(), seq, origin_stamp_ns, now_ns)
    msg.dims[:] = list(workspace.dims)
    msg.origin_m[:] = list(workspace.lower_m)
    msg.voxel_m = workspace.voxel_m
    msg.data = np.ascontiguousarray(cells).tobytes()
    return msg


def decode_grid(msg, states: bool = True) -> np.ndarray:
    """``messages.VoxelGrid`` -> (nx, ny, nz) uint8 cells. With ``states`` (a ``perception/voxels`` grid), a byte
    other than FREE / UNKNOWN / OCCUPIED is a :class:`messages.DecodeError`."""
    cells = M.voxel_array(msg)
    if states:
        bad = ~np.isin(cells, STATES)
        if bad.any():
            raise M.DecodeError(f"VoxelGrid: byte {int(cells[bad][0])} is not a cell state {STATES}")
    return cells


def occupancy_bytes(p: np.ndarray) -> np.ndarray:
    """Occupancy probabilities (any shape, clipped to [0, 1]) -> uint8 ``round(255 * p)``."""
    return np.rint(255.0 * np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)).astype(np.uint8)


def occupancy_probability(cells: np.ndarray) -> np.ndarray:
    """uint8 bytes of a ``perception/occupancy`` grid -> float32 probabilities ``byte / 255``."""
    return np.asarray(cells, dtype=np.float32) / np.float32(255.0)


def occupied(cells: np.ndarray) -> np.ndarray:
    """Either kind of grid -> bool occupied mask (byte >= 128): the training sim's 0/1 ``voxels`` input."""
    return np.asarray(cells) >= OCCUPIED_THRESHOLD
