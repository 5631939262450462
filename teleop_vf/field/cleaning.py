"""Cleaning a cloud before the fields: non-finite points and exact duplicates dropped, optional
voxel averaging and statistical outlier removal (:func:`clean`)."""

from __future__ import annotations

import numba
import numpy as np

from teleop_vf.field.cloud import CloudError, PointCloud
from teleop_vf.field.neighbors import knn


def _unique_rows_first(rows: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each distinct row of finite (N, 3) coordinates, in
    input order: one pass over an open-addressing hash table of the rows' bit patterns (−0.0
    taken as 0.0), linear in N where a sort of the rows is N log N."""
    bits = (np.ascontiguousarray(rows, dtype=np.float64) + 0.0).view(np.int64)
    return np.flatnonzero(_first_of_rows(bits))


@numba.njit(cache=True)
def _first_of_rows(bits):  # pragma: no cover - compiled
    """Whether each row of ``bits`` (N, 3) is the first with its value."""
    n = bits.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    table = np.full(size, -1, np.int64)
    mask = np.uint64(size - 1)
    first = np.zeros(n, np.bool_)
    for i in range(n):
        h = np.uint64(0x9E3779B97F4A7C15)
        for c in range(3):
            h = (h ^ np.uint64(bits[i, c])) * np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(31)
        slot = h & mask
        while True:
            j = table[slot]
            if j < 0:
                table[slot] = i
                first[i] = True
                break
            if bits[j, 0] == bits[i, 0] and bits[j, 1] == bits[i, 1] and bits[j, 2] == bits[i, 2]:
                break
            slot = (slot + np.uint64(1)) & mask
    return first


def _voxel_groups(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, int]:
    """The voxel number (0..V-1) of each point on a grid of cubes of side ``voxel_size``."""
    cells = np.floor((points - points.min(axis=0)) / voxel_size).astype(np.int64)
    extent = cells.max(axis=0) + 1
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2.0**62:
        key = cells[:, 0] + extent[0] * (cells[:, 1] + extent[1] * cells[:, 2])
        _, group = np.unique(key, return_inverse=True)
    else:
        _, group = np.unique(cells, axis=0, return_inverse=True)
    group = group.reshape(-1)
    return group, int(group.max()) + 1


def _first_per_group(group: np.ndarray, *order_keys: np.ndarray) -> np.ndarray:
    """For each group, the index of the element that sorts first by ``order_keys`` (primary last)."""
    order = np.lexsort((*order_keys, group))
    starts = np.flatnonzero(np.r_[True, group[order][1:] != group[order][:-1]])
    return order[starts]


def _majority(group: np.ndarray, n_groups: int, labels: np.ndarray) -> np.ndarray:
    """The most frequent label of each group; ties go to the smallest label."""
    values, code = np.unique(labels, return_inverse=True)
    key = group.astype(np.int64) * len(values) + code.reshape(-1)
    pairs, counts = np.unique(key, return_counts=True)
    pair_group = pairs // len(values)
    pair_code = pairs % len(values)
    best = _first_per_group(pair_group, pair_code, -counts)
    result = np.empty(n_groups, dtype=np.int64)
    result[pair_group[best]] = values[pair_code[best]]
    return result


def _voxel_downsample(cloud: PointCloud, voxel_size: float) -> tuple[PointCloud, np.ndarray]:
    points = cloud.points
    group, n_groups = _voxel_groups(points, voxel_size)
    counts = np.bincount(group, minlength=n_groups).astype(np.float64)
    means = np.column_stack(
        [np.bincount(group, weights=points[:, i], minlength=n_groups) / counts for i in range(3)]
    )
    # The representative is the input point closest to its voxel's mean.
    offset = np.einsum("ij,ij->i", points - means[group], points - means[group])
    representative = _first_per_group(group, offset)
    colors = None
    if cloud.colors is not None:
        channels = cloud.colors.astype(np.float64)
        colors = np.column_stack(
            [
                np.bincount(group, weights=channels[:, i], minlength=n_groups) / counts
                for i in range(3)
            ]
        )
        colors = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
    labels = None if cloud.labels is None else _majority(group, n_groups, cloud.labels)
    return PointCloud(means, colors, labels, cloud.viewpoint), representative


def _statistical_inliers(points: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """Mask of points whose mean distance to their ``k`` nearest is ≤ mean + std_ratio·std."""
    if len(points) < 2:
        return np.ones(len(points), dtype=bool)
    mean_distance = knn(points, k).distance.mean(axis=1)
    threshold = mean_distance.mean() + std_ratio * mean_distance.std()
    return mean_distance <= threshold


def clean(
    cloud: PointCloud,
    *,
    voxel_size: float | None = None,
    outlier_neighbors: int | None = None,
    outlier_std_ratio: float = 2.0,
) -> tuple[PointCloud, np.ndarray]:
    """Drop non-finite and duplicate points, then optionally voxel-downsample and drop outliers.

    Duplicates keep their first occurrence. A voxel becomes the mean of its points (colours
    averaged, labels by majority). Statistical outlier removal drops points whose mean distance to
    their ``outlier_neighbors`` nearest exceeds the cloud's mean of that by ``outlier_std_ratio``
    standard deviations. Returns the cleaned cloud and, for each of its points, the index of the
    input point it comes from (for a voxel: the input point nearest to the voxel's mean).
    """
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise CloudError(f"clean: voxel_size must be a positive number, got {voxel_size}")
    if outlier_neighbors is not None and outlier_neighbors < 1:
        raise CloudError(f"clean: outlier_neighbors must be at least 1, got {outlier_neighbors}")
    n = len(cloud)
    if n == 0:
        raise CloudError("cloud: no points")
    finite = np.flatnonzero(np.isfinite(cloud.points).all(axis=1))
    if len(finite) == 0:
        raise CloudError(f"cloud: all {n} points are non-finite")
    index = finite[_unique_rows_first(cloud.points[finite])]
    result = cloud.subset(index)
    if voxel_size is not None:
        result, representative = _voxel_downsample(result, float(voxel_size))
        index = index[representative]
    if outlier_neighbors is not None:
        keep = _statistical_inliers(result.points, int(outlier_neighbors), outlier_std_ratio)
        result = result.subset(keep)
        index = index[keep]
    return result, index
