"""The bus encoding of a voxel grid (``cobotguard.perception.grid``): states, probabilities, the message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cobotguard.interface import messages as M
from cobotguard.perception import grid
from cobotguard.robot.table import INDY7

DIMS = INDY7.workspace.dims


def test_states_round_trip_through_the_bus_check():
    cells = np.random.default_rng(0).choice(grid.STATES, size=DIMS).astype(np.uint8)
    msg = grid.encode_grid(cells, seq=7, origin_stamp_ns=123, now_ns=456)
    back = M.decode_stream("voxels", msg.SerializeToString())  # the consumers' one decoding path accepts it
    assert (back.header.seq, back.header.stamp_ns, back.header.origin_stamp_ns) == (7, 456, 123)
    assert list(back.origin_m) == list(INDY7.workspace.lower_m) and back.voxel_m == INDY7.workspace.voxel_m
    np.testing.assert_array_equal(grid.decode_grid(back), cells)


def test_byte_order_is_x_slowest():
    cells = np.zeros(DIMS, dtype=np.uint8)
    cells[1, 2, 3] = grid.OCCUPIED
    data = grid.encode_grid(cells, 0, 0).data
    nx, ny, nz = DIMS
    assert data.index(bytes([grid.OCCUPIED])) == (1 * ny + 2) * nz + 3


def test_a_byte_that_is_no_state_is_rejected_for_voxels_only():
    cells = np.full(DIMS, grid.FREE, dtype=np.uint8)
    cells[0, 0, 0] = 200
    msg = grid.encode_grid(cells, 0, 0)
    with pytest.raises(M.DecodeError, match="not a cell state"):
        grid.decode_grid(msg)
    assert grid.decode_grid(msg, states=False)[0, 0, 0] == 200  # an occupancy grid may hold any byte


def test_encode_checks_shape_and_dtype():
    with pytest.raises(ValueError):
        grid.encode_grid(np.zeros((12, 20, 11), np.uint8), 0, 0)
    with pytest.raises(ValueError):
        grid.encode_grid(np.zeros(DIMS, np.float32), 0, 0)


def test_one_threshold_reads_both_kinds():
    p = np.array([0.0, 0.25, 0.4999, 0.5, 0.75, 1.0, -1.0, 2.0])
    b = grid.occupancy_bytes(p)
    np.testing.assert_array_equal(b, [0, 64, 127, 128, 191, 255, 0, 255])
    np.testing.assert_array_equal(grid.occupied(b), np.clip(p, 0, 1) >= 0.5)
    np.testing.assert_allclose(grid.occupancy_probability(b), np.clip(p, 0, 1), atol=0.5 / 255)
    # unknown sits just below the threshold, occupied above it
    np.testing.assert_array_equal(grid.occupied(np.array(grid.STATES, np.uint8)), [False, False, True])


def test_interface_doc_states_the_encoding():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "interface.md").read_text()
    for value, word in ((grid.FREE, "free"), (grid.UNKNOWN, "unknown"), (grid.OCCUPIED, "occupied")):
        assert f"| `perception/voxels` | {value} | {word}:" in doc, (value, word)
    assert f"a byte >= {grid.OCCUPIED_THRESHOLD} is occupied" in doc
