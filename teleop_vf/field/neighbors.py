"""k-nearest-neighbour graphs of a point cloud, computed once and shared by every stage.

The search is exact: a uniform grid of cubes (:class:`~teleop_vf.field.grid.UniformGrid`) sized
for the cloud's density, searched in shells of cells around each query point until no cell
outside can hold a nearer point, compiled and parallel over the queries. Clouds
the grid cannot bucket evenly (a few far outliers stretching it) go to a kd-tree instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeAlias

import numba
import numpy as np

from teleop_vf.arrays import freeze_fields
from teleop_vf.field.grid import UniformGrid, cell_numbers

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

#: Points per occupied grid cell the grid is sized for: cells about as wide as the distance to
#: the 16th neighbour on a surface, so that most queries end after the first shell.
GRID_OCCUPANCY = 6.0
#: A grid whose occupied cells hold more than this many points on average is uneven: kd-tree.
_MAX_OCCUPANCY = 64.0
#: Grid cells allowed per point (the cell table is dense).
_CELLS_PER_POINT = 8


@dataclass(frozen=True)
class Neighbors:
    """The k nearest neighbours of every point, the point itself excluded.

    ``index[i]`` lists the neighbours of point ``i`` by increasing distance ``distance[i]``.
    """

    index: np.ndarray  # (N, k) int64
    distance: np.ndarray  # (N, k) float64

    def __post_init__(self) -> None:
        freeze_fields(self)

    @property
    def k(self) -> int:
        return int(self.index.shape[1])

    def first(self, k: int) -> Neighbors:
        """The ``k`` nearest of these neighbours."""
        if k > self.k:
            raise ValueError(f"asked for {k} neighbours, only {self.k} were computed")
        return Neighbors(self.index[:, :k], self.distance[:, :k])


@dataclass(frozen=True)
class PointGrid:
    """The points bucketed in a :class:`~teleop_vf.field.grid.UniformGrid`, for exact
    k-nearest-neighbour queries of the cloud's own points."""

    points: np.ndarray  # (N, 3) in the caller's order
    grid: UniformGrid
    rank: np.ndarray  # (N,) position of each point in ``grid.order``
    sorted_points: np.ndarray  # points[grid.order], contiguous for the cell scans

    def __post_init__(self) -> None:
        freeze_fields(self)

    def knn(self, rows: np.ndarray, k: int) -> Neighbors:
        """The ``k`` nearest neighbours of ``points[rows]``, each row's own point excluded.

        Ties in distance are broken by a fixed pseudo-random order of the points, not by index:
        on a lattice, index order would pick the same side for every point (stencils all biased
        one way, or mirror-symmetric where the indices are), a hash order mixes them.
        """
        rows = np.asarray(rows, dtype=np.int64)
        # Queries in cell order, so that consecutive queries scan the same cells.
        by_cell = np.argsort(self.rank[rows], kind="stable")
        index = np.empty((len(rows), k), dtype=np.int64)
        distance = np.empty((len(rows), k))
        g = self.grid
        _grid_query(
            self.sorted_points,
            g.order,
            g.start,
            g.origin,
            g.cell,
            g.dims,
            rows[by_cell],
            self.rank,
            k,
            by_cell,
            index,
            distance,
        )
        return Neighbors(index, distance)


def point_grid(points: np.ndarray) -> PointGrid | None:
    """The grid of :class:`PointGrid` for a cloud, or None when the cloud does not bucket evenly.

    The cell is first sized as if the points covered the bounding box's faces evenly, then
    resized twice by the points per occupied cell found, assuming they lie on a surface
    (occupancy ∝ cell²).
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = len(points)
    lo = points.min(axis=0)
    extent = np.maximum(points.max(axis=0) - lo, 0.0)
    scale = float(extent.max())
    if n < 2 or not np.isfinite(scale) or scale == 0.0:
        return None
    extent = np.maximum(extent, 1e-9 * scale)
    faces = extent[0] * extent[1] + extent[1] * extent[2] + extent[2] * extent[0]
    cell = float(np.sqrt(2.0 * faces / n))
    for _ in range(2):
        dims, cell = _fit(extent, cell, n)
        occupancy = n / np.count_nonzero(np.bincount(cell_numbers(points, lo, cell, dims)))
        cell *= float(np.sqrt(GRID_OCCUPANCY / occupancy))
    dims, cell = _fit(extent, cell, n)
    grid = UniformGrid.build(points, cell, dims)
    if n > _MAX_OCCUPANCY * np.count_nonzero(grid.counts):
        return None
    rank = np.empty(n, dtype=np.int64)
    rank[grid.order] = np.arange(n)
    return PointGrid(
        points=points,
        grid=grid,
        rank=rank,
        sorted_points=np.ascontiguousarray(points[grid.order]),
    )


def _dims(extent: np.ndarray, cell: float) -> np.ndarray:
    return np.floor(extent / cell).astype(np.int64) + 1


def _fit(extent: np.ndarray, cell: float, n: int) -> tuple[np.ndarray, float]:
    """Grid dimensions and cell, the cell enlarged until the dense cell table has at most
    :data:`_CELLS_PER_POINT` cells per point."""
    dims = _dims(extent, cell)
    while float(np.prod(dims.astype(np.float64))) > _CELLS_PER_POINT * n + 4096:
        cell *= 1.25
        dims = _dims(extent, cell)
    return dims, cell


#: What :func:`knn_of` searches. (A name for annotations only: scipy.spatial, whose import
#: costs as much as a field's kNN search, is imported where a kd-tree is built.)
Search: TypeAlias = "PointGrid | cKDTree"


def search_index(points: np.ndarray) -> Search:
    """The structure :func:`knn_of` searches: a :class:`PointGrid`, or a kd-tree where the
    cloud does not bucket evenly."""
    grid = point_grid(points)
    if grid is None:
        from scipy.spatial import cKDTree

        return cKDTree(points)
    return grid


def knn(points: np.ndarray, k: int, tree: Search | None = None) -> Neighbors:
    """The ``k`` nearest neighbours of each point (self excluded), compiled on all cores."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        raise ValueError("a neighbourhood needs at least two points")
    tree = search_index(points) if tree is None else tree
    return knn_of(tree, points, np.arange(len(points)), k)


def knn_of(tree: Search, points: np.ndarray, rows: np.ndarray, k: int) -> Neighbors:
    """The ``k`` nearest neighbours of ``points[rows]`` in ``tree`` (built on ``points``), each
    row's own point excluded — for asking more neighbours of a few points only."""
    k = min(k, len(points) - 1)
    if isinstance(tree, PointGrid):
        return tree.knn(rows, k)
    dist, idx = tree.query(points[rows], k=k + 1, workers=-1)
    # The query point is normally first (always, once exact duplicates are removed).
    if np.array_equal(idx[:, 0], rows):
        return Neighbors(
            np.ascontiguousarray(idx[:, 1:], dtype=np.int64), np.ascontiguousarray(dist[:, 1:])
        )
    # Otherwise drop the column where a row meets itself, or its farthest.
    keep = idx != rows[:, None]
    keep[keep.all(axis=1), -1] = False
    m = len(rows)
    return Neighbors(idx[keep].reshape(m, k).astype(np.int64), dist[keep].reshape(m, k))


@numba.njit(cache=True, inline="always")
def _tie_key(j):  # pragma: no cover - compiled
    """A fixed pseudo-random order of the point indices (Fibonacci hashing, a bijection of the
    64-bit integers) that breaks ties in distance."""
    return np.uint64(j) * np.uint64(0x9E3779B97F4A7C15)


@numba.njit(cache=True, inline="always")
def _scan(sorted_points, order, a, b, px, py, pz, me, k, count, best_d, best_i):  # pragma: no cover
    """Offer the points at positions a…b−1 of the cell order (``me``: the query's own position,
    skipped) to the sorted k best (by distance², then :func:`_tie_key`); returns the new count."""
    for t in range(a, b):
        dx = sorted_points[t, 0] - px
        dy = sorted_points[t, 1] - py
        dz = sorted_points[t, 2] - pz
        d = dx * dx + dy * dy + dz * dz
        if count == k:
            last = best_d[k - 1]
            if d > last or t == me:
                continue
            j = order[t]
            if d == last and _tie_key(j) > _tie_key(best_i[k - 1]):
                continue
            s = k - 1
        else:
            if t == me:
                continue
            j = order[t]
            s = count
            count += 1
        key = _tie_key(j)
        while s > 0 and (
            best_d[s - 1] > d or (best_d[s - 1] == d and _tie_key(best_i[s - 1]) > key)
        ):
            best_d[s] = best_d[s - 1]
            best_i[s] = best_i[s - 1]
            s -= 1
        best_d[s] = d
        best_i[s] = j
    return count


@numba.njit(cache=True, parallel=True)
def _grid_query(
    sorted_points, order, start, origin, cell, dims, rows, rank, k, slot, out_i, out_d
):  # pragma: no cover - compiled
    """Exact k nearest of the points ``rows[q]`` (itself excluded; ``rank``: their positions in
    the cell order) into out_i/out_d[slot[q]]: shells of
    cells at Chebyshev distance 0, 1, 2, … around its cell, until the k-th nearest is closer
    than any cell outside the searched block."""
    m = len(rows)
    nx, ny, nz = dims[0], dims[1], dims[2]
    chunk = 64
    for c in numba.prange((m + chunk - 1) // chunk):
        best_d = np.empty(k)
        best_i = np.empty(k, np.int64)
        for q in range(c * chunk, min(m, (c + 1) * chunk)):
            me = rank[rows[q]]
            px = sorted_points[me, 0]
            py = sorted_points[me, 1]
            pz = sorted_points[me, 2]
            hx = min(max(int((px - origin[0]) / cell), 0), nx - 1)
            hy = min(max(int((py - origin[1]) / cell), 0), ny - 1)
            hz = min(max(int((pz - origin[2]) / cell), 0), nz - 1)
            count = 0
            r = 0
            while True:
                z0 = max(hz - r, 0)
                z1 = min(hz + r, nz - 1)
                for ix in range(max(hx - r, 0), min(hx + r, nx - 1) + 1):
                    face_x = ix == hx - r or ix == hx + r
                    for iy in range(max(hy - r, 0), min(hy + r, ny - 1) + 1):
                        row = (ix * ny + iy) * nz
                        if face_x or iy == hy - r or iy == hy + r:
                            # A whole row of the shell: its cells are contiguous in ``order``.
                            count = _scan(
                                sorted_points, order, start[row + z0], start[row + z1 + 1],
                                px, py, pz, me, k, count, best_d, best_i,
                            )  # fmt: skip
                        else:
                            if hz - r >= 0:
                                cz = row + hz - r
                                count = _scan(
                                    sorted_points, order, start[cz], start[cz + 1],
                                    px, py, pz, me, k, count, best_d, best_i,
                                )  # fmt: skip
                            if hz + r < nz:
                                cz = row + hz + r
                                count = _scan(
                                    sorted_points, order, start[cz], start[cz + 1],
                                    px, py, pz, me, k, count, best_d, best_i,
                                )  # fmt: skip
                # Distance to the nearest face of the searched block that has cells beyond it.
                margin = np.inf
                if hx - r > 0:
                    margin = min(margin, px - (origin[0] + (hx - r) * cell))
                if hx + r < nx - 1:
                    margin = min(margin, origin[0] + (hx + r + 1) * cell - px)
                if hy - r > 0:
                    margin = min(margin, py - (origin[1] + (hy - r) * cell))
                if hy + r < ny - 1:
                    margin = min(margin, origin[1] + (hy + r + 1) * cell - py)
                if hz - r > 0:
                    margin = min(margin, pz - (origin[2] + (hz - r) * cell))
                if hz + r < nz - 1:
                    margin = min(margin, origin[2] + (hz + r + 1) * cell - pz)
                if margin == np.inf:
                    break  # the block holds the whole grid
                if count == k and margin > 0.0 and best_d[k - 1] < margin * margin:
                    break
                r += 1
            s = slot[q]
            for j in range(k):
                out_i[s, j] = best_i[j]
                out_d[s, j] = np.sqrt(best_d[j])


def local_spacing(neighbors: Neighbors, k: int = 6) -> np.ndarray:
    """Per point, the mean distance to its ``k`` nearest neighbours (N,)."""
    return neighbors.first(k).distance.mean(axis=1)


def mean_spacing(neighbors: Neighbors, k: int = 6) -> float:
    """h: the mean distance between neighbouring points (over each point's ``k`` nearest).

    This is the h of the diffusion time t_D = h² recommended for the heat method.
    """
    return float(neighbors.first(k).distance.mean())
