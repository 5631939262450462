"""The grid k-nearest-neighbour search against a kd-tree: the same neighbours and distances."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import fibonacci_sphere, planar_grid, random_plane, random_sphere
from scipy.spatial import cKDTree

from teleop_vf.field.neighbors import PointGrid, knn, knn_of, point_grid, search_index


def _reference(points: np.ndarray, rows: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices of the k nearest by a kd-tree (the point itself first, dropped)."""
    d, i = cKDTree(points).query(points[rows], k=k + 1)
    return d[:, 1:], i[:, 1:]


def _tie_free(points: np.ndarray, k: int) -> np.ndarray:
    """Rows whose k + 1 nearest other points are at distinct distances (a unique answer)."""
    d, _ = cKDTree(points).query(points, k=min(k + 2, len(points)))
    return np.all(np.diff(d[:, 1:], axis=1) > 0, axis=1)


@pytest.mark.parametrize(
    "points",
    [
        random_sphere(4000, seed=3).points,
        fibonacci_sphere(3000).points,
        random_plane(3000, seed=1).points,
        np.random.default_rng(0).normal(size=(2000, 3)),  # a volume, not a surface
        np.c_[np.random.default_rng(1).random(500), np.zeros((500, 2))],  # a line
    ],
    ids=["random_sphere", "fibonacci", "random_plane", "volume", "line"],
)
@pytest.mark.parametrize("k", [1, 8, 16, 48])
def test_grid_knn_is_the_exact_knn(points, k):
    grid = point_grid(points)
    assert isinstance(grid, PointGrid)
    nb = knn(points, k, tree=grid)
    d, i = _reference(points, np.arange(len(points)), k)
    np.testing.assert_array_equal(nb.distance, d)
    unique = _tie_free(points, k)
    assert unique.mean() > 0.5
    np.testing.assert_array_equal(nb.index[unique], i[unique])


def test_grid_knn_of_a_few_rows_and_ties_on_a_lattice():
    points = planar_grid(30, 20, spacing=0.1).points
    grid = point_grid(points)
    rows = np.array([0, 7, 299, 598, 599, 31])
    nb = knn_of(grid, points, rows, 12)
    d, _ = _reference(points, rows, 12)
    np.testing.assert_allclose(nb.distance, d, rtol=0, atol=1e-15)
    assert not np.any(nb.index == rows[:, None])
    # Each neighbour is really at its distance.
    actual = np.linalg.norm(points[nb.index] - points[rows][:, None], axis=2)
    np.testing.assert_allclose(actual, nb.distance, rtol=0, atol=1e-15)


def test_duplicates_are_neighbours_at_distance_zero_never_the_point_itself():
    points = np.random.default_rng(1).normal(size=(300, 3))
    points = np.vstack([points, points[:10]])
    nb = knn(points, 4, tree=point_grid(points))
    assert not np.any(nb.index == np.arange(len(points))[:, None])
    assert np.array_equal(nb.index[:10, 0], np.arange(300, 310))
    assert np.all(nb.distance[:10, 0] == 0.0)


def test_more_neighbours_than_points_and_uneven_clouds_fall_back_to_a_kd_tree():
    rng = np.random.default_rng(2)
    small = rng.normal(size=(5, 3))
    assert knn(small, 10).k == 4
    apart = np.vstack([rng.normal(size=(400, 3)), rng.normal(size=(400, 3)) + 1e4])
    assert point_grid(apart) is None
    assert isinstance(search_index(apart), cKDTree)
    d, _ = _reference(apart, np.arange(len(apart)), 6)
    np.testing.assert_array_equal(knn(apart, 6).distance, d)


def test_one_grid_numbers_cells_with_z_fastest_and_keeps_index_order_within_a_cell() -> None:
    from teleop_vf.field.grid import UniformGrid

    rng = np.random.default_rng(4)
    points = rng.uniform(0.0, 1.0, (500, 3))
    grid = UniformGrid.build(points, 0.25)
    assert grid.dims.tolist() == [4, 4, 4]
    ijk = np.minimum((points - grid.origin) // 0.25, grid.dims - 1).astype(int)
    number = (ijk[:, 0] * grid.dims[1] + ijk[:, 1]) * grid.dims[2] + ijk[:, 2]
    for c in range(int(np.prod(grid.dims))):
        members = grid.order[grid.start[c] : grid.start[c + 1]]
        assert np.array_equal(members, np.flatnonzero(number == c))
