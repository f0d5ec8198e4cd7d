"""Perception, deploy side: depth frame -> point cloud in base -> the workspace grid of cell states.

- :mod:`cobotguard.perception.grid`: the bus encoding of a grid (0 free, 127 unknown, 255 occupied; the
  predicted occupancy as ``round(255 p)``), :func:`~cobotguard.perception.grid.encode_grid` / ``decode_grid``;
- :mod:`cobotguard.perception.frame`: :class:`~cobotguard.perception.frame.CameraFrame`, a checked
  ``DepthFrame``;
- :mod:`cobotguard.perception.voxelize`: :class:`~cobotguard.perception.voxelize.Voxelizer`, the Warp kernels on
  CPU or CUDA (warp is imported when one is built, not by this package);
- :mod:`cobotguard.perception.reference`: the same maths in numpy, the voxelizer's test reference.

Pipeline, definitions and figures: ``docs/perception.md``.
"""
