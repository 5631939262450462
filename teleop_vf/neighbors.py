"""k-nearest-neighbour graphs of a point cloud, computed once and shared by every stage."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from .arrays import freeze_fields

# OpenMP first: thread-safe, and present wherever the numerical wheels run (libgomp); the TBB
# layer is tried only after it, so an old system TBB does not warn on every start. Set here, as
# every module with parallel kernels imports this one.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]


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


def knn(points: np.ndarray, k: int, tree: cKDTree | None = None) -> Neighbors:
    """The ``k`` nearest neighbours of each point (self excluded), with a kd-tree on all cores."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        raise ValueError("a neighbourhood needs at least two points")
    tree = cKDTree(points) if tree is None else tree
    return knn_of(tree, points, np.arange(len(points)), k)


def knn_of(tree: cKDTree, points: np.ndarray, rows: np.ndarray, k: int) -> Neighbors:
    """The ``k`` nearest neighbours of ``points[rows]`` in ``tree`` (built on ``points``), each
    row's own point excluded — for asking more neighbours of a few points only."""
    k = min(k, len(points) - 1)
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
