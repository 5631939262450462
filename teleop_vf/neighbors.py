"""k-nearest-neighbour graphs of a point cloud, computed once and shared by every stage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .arrays import freeze_fields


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
    n = len(points)
    if n < 2:
        raise ValueError("a neighbourhood needs at least two points")
    k_eff = min(k, n - 1)
    tree = cKDTree(points) if tree is None else tree
    dist, idx = tree.query(points, k=k_eff + 1, workers=-1)
    # The query point is normally first (always, once exact duplicates are removed).
    if np.array_equal(idx[:, 0], np.arange(n)):
        return Neighbors(
            np.ascontiguousarray(idx[:, 1:], dtype=np.int64), np.ascontiguousarray(dist[:, 1:])
        )
    # Otherwise drop the column where a row meets itself (or its last one).
    self_col = idx == np.arange(n)[:, None]
    has_self = self_col.any(axis=1)
    drop = np.where(has_self, self_col.argmax(axis=1), k_eff)
    keep = np.ones_like(idx, dtype=bool)
    keep[np.arange(n), drop] = False
    idx = idx[keep].reshape(n, k_eff)
    dist = dist[keep].reshape(n, k_eff)
    return Neighbors(idx.astype(np.int64), dist)
