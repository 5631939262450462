"""A uniform grid of cubes over a point set: the bucketing behind the compiled nearest-point
searches (the kNN graph, single-point field queries, the fixture's obstacle facets).

Cell (ix, iy, iz) has the number (ix·ny + iy)·nz + iz, so a row of cells along z is contiguous
in :attr:`UniformGrid.order`; a search visits the cells in shells around a query's cell (the
classical cell-list method, e.g. Bentley & Friedman 1979).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop_vf.arrays import freeze_fields, set_state_readonly

__all__ = ["UniformGrid"]


@dataclass(frozen=True)
class UniformGrid:
    """Points bucketed in cubes of side ``cell`` from ``origin``, ``dims`` cells per axis.

    ``order`` lists the point indices sorted by cell (stable: by index within a cell) and
    ``start`` (cells + 1) the offset of each cell's points in ``order``.
    """

    origin: np.ndarray  # (3,)
    cell: float
    dims: np.ndarray  # (3,) int64
    order: np.ndarray  # (N,) int64
    start: np.ndarray  # (cells + 1,) int64

    def __post_init__(self) -> None:
        freeze_fields(self)

    def __setstate__(self, state: dict) -> None:
        set_state_readonly(self, state)

    @classmethod
    def build(cls, points: np.ndarray, cell: float, dims: np.ndarray | None = None) -> UniformGrid:
        """The grid of ``points`` with cubes of side ``cell`` from the points' lower corner;
        ``dims`` defaults to ⌊extent / cell⌋ + 1 cells per axis (points beyond the last cell
        fall into it)."""
        points = np.asarray(points, dtype=np.float64)
        origin = points.min(axis=0)
        if dims is None:
            dims = np.floor((points.max(axis=0) - origin) / cell).astype(np.int64) + 1
        dims = np.asarray(dims, dtype=np.int64)
        cells = cell_numbers(points, origin, cell, dims)
        counts = np.bincount(cells, minlength=int(np.prod(dims)))
        start = np.zeros(len(counts) + 1, dtype=np.int64)
        np.cumsum(counts, out=start[1:])
        order = np.argsort(cells, kind="stable").astype(np.int64)
        return cls(origin=origin, cell=float(cell), dims=dims, order=order, start=start)

    @property
    def counts(self) -> np.ndarray:
        """Points per cell."""
        return np.diff(self.start)


def cell_numbers(
    points: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray
) -> np.ndarray:
    """The number of the cell holding each point (clipped into the grid)."""
    ijk = np.clip(((points - origin) / cell).astype(np.int64), 0, dims - 1)
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
