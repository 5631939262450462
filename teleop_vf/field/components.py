"""Connected components of a cloud's kNN graph, edges longer than a few local spacings cut
(:func:`connected_components`): the ear of a bunny scan is one surface with its head only if
the graph says so."""

from __future__ import annotations

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous
from teleop_vf.field.cloud import CloudError
from teleop_vf.field.neighbors import Neighbors, local_spacing


def connected_components(
    neighbors: Neighbors, n: int, *, max_edge_factor: float | None = 3.0
) -> tuple[int, np.ndarray]:
    """Components of the symmetric kNN graph, numbered by decreasing size (0 is the largest;
    equal sizes by their lowest-numbered point), by a compiled union-find over the edges.

    An edge longer than ``max_edge_factor`` times the larger local spacing (mean distance to the 6
    nearest) of its two endpoints is cut, so pieces of a scan that kNN bridges stay apart.
    """
    if neighbors.index.shape[0] != n:
        raise CloudError(
            f"connected_components: {neighbors.index.shape[0]} neighbour rows, not {n}"
        )
    spacing = local_spacing(neighbors, min(6, neighbors.k))
    factor = np.inf if max_edge_factor is None else float(max_edge_factor)
    labels, count = _union_components(
        readonly_contiguous(neighbors.index, np.int64),
        readonly_contiguous(neighbors.distance, np.float64),
        spacing,
        factor,
    )
    sizes = np.bincount(labels, minlength=count)
    rank = np.empty(count, dtype=np.int64)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(count)
    return int(count), rank[labels]


@numba.njit(cache=True)
def _union_components(index, distance, spacing, factor):  # pragma: no cover - compiled
    """Union-find (by size, with path halving) over the kNN edges no longer than ``factor``
    times the larger spacing of their ends; labels in the order of each set's lowest node."""
    n, k = index.shape
    parent = np.arange(n)
    size = np.ones(n, np.int64)
    for i in range(n):
        for j in range(k):
            q = index[i, j]
            if not distance[i, j] <= factor * max(spacing[i], spacing[q]):
                continue
            a = i
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            b = q
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a == b:
                continue
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
    labels = np.empty(n, np.int64)
    label = np.full(n, -1, np.int64)
    count = 0
    for x in range(n):
        r = x
        while parent[r] != r:
            r = parent[r]
        if label[r] < 0:
            label[r] = count
            count += 1
        labels[x] = label[r]
    return labels, count
