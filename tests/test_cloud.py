"""Point clouds: real files of every format, bad inputs, cleaning, normals, spacing, components."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from plyfile import PlyData, PlyElement
from scipy import sparse
from scipy.sparse import csgraph

from teleop_vf.field.cleaning import clean
from teleop_vf.field.cloud import CloudError, PointCloud
from teleop_vf.field.cloud_io import read_cloud, write_cloud_ply
from teleop_vf.field.components import connected_components
from teleop_vf.field.neighbors import knn, local_spacing, mean_spacing
from teleop_vf.field.normals import _kruskal_signs as kruskal_signs
from teleop_vf.field.normals import estimate_normals
from teleop_vf.field.surface import surface_rank_check

RNG = np.random.default_rng(12345)


def _sphere(n: int, seed: int = 0, center=(0.0, 0.0, 0.0), radius: float = 1.0) -> np.ndarray:
    """Nearly uniform points on a sphere (Fibonacci lattice, slightly jittered)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i + np.random.default_rng(seed).uniform(0, 1e-3, n)
    r = np.sqrt(1 - z**2)
    points = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return radius * points + np.asarray(center)


def _grid(m: int, spacing: float) -> np.ndarray:
    u, v = np.meshgrid(np.arange(m) * spacing, np.arange(m) * spacing)
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(m * m)])


def _cloud(n: int = 200) -> PointCloud:
    return PointCloud(
        points=RNG.normal(size=(n, 3)),
        colors=RNG.integers(0, 256, size=(n, 3), dtype=np.uint8),
        labels=RNG.integers(-3, 7, size=n),
        viewpoint=np.array([0.5, -1.0, 2.0]),
    )


def _kNN_signs_agree(normals: np.ndarray, k: int, points: np.ndarray) -> float:
    neighbors = knn(points, k)
    rows = np.repeat(np.arange(len(points)), neighbors.k)
    return float(
        (np.einsum("ij,ij->i", normals[rows], normals[neighbors.index.ravel()]) > 0).mean()
    )


def _assert_one_line(error: pytest.ExceptionInfo, *parts: str) -> None:
    message = str(error.value)
    assert "\n" not in message, message
    for part in parts:
        assert part in message, message


# ------------------------------------------------------------------------------------- value


def test_point_cloud_is_read_only_and_does_not_freeze_the_callers_arrays():
    points = RNG.normal(size=(10, 3))
    cloud = PointCloud(points, labels=np.arange(10, dtype=np.int32))
    assert points.flags.writeable
    assert not cloud.points.flags.writeable and not cloud.labels.flags.writeable
    assert cloud.labels.dtype == np.int64 and cloud.points.dtype == np.float64
    with pytest.raises(ValueError):
        cloud.points[0, 0] = 1.0
    assert len(cloud) == 10
    # A read-only view of a writable array is copied: writing the base leaves the cloud alone.
    view = points.view()
    view.setflags(write=False)
    held = PointCloud(view)
    points[0, 0] = 123.0
    assert held.points[0, 0] != 123.0
    # A cloud's own arrays are shared, not copied, by a new cloud.
    assert PointCloud(cloud.points).points is cloud.points


@pytest.mark.parametrize(
    "kwargs",
    [
        {"points": np.zeros((5, 2))},
        {"points": np.zeros((5, 3)), "colors": np.zeros((4, 3), np.uint8)},
        {"points": np.zeros((5, 3)), "colors": np.full((5, 3), 300)},
        {"points": np.zeros((5, 3)), "labels": np.zeros(6, int)},
        {"points": np.zeros((5, 3)), "labels": np.zeros(5) + 0.5},
        {"points": np.zeros((5, 3)), "viewpoint": np.zeros(2)},
    ],
)
def test_point_cloud_validates_shapes(kwargs):
    with pytest.raises(CloudError):
        PointCloud(**kwargs)


def test_subset_by_mask_and_index_keeps_everything_aligned():
    cloud = _cloud(50)
    mask = np.arange(50) % 3 == 0
    by_mask = cloud.subset(mask)
    by_index = cloud.subset(np.flatnonzero(mask))
    for part in (by_mask, by_index):
        np.testing.assert_array_equal(part.points, cloud.points[mask])
        np.testing.assert_array_equal(part.colors, cloud.colors[mask])
        np.testing.assert_array_equal(part.labels, cloud.labels[mask])
        np.testing.assert_array_equal(part.viewpoint, cloud.viewpoint)
    with pytest.raises(CloudError):
        cloud.subset(mask[:-1])


# --------------------------------------------------------------------------------- round trips


def test_binary_ply_round_trip_with_colour_label_and_viewpoint(tmp_path):
    cloud = _cloud()
    path = tmp_path / "cloud.ply"
    write_cloud_ply(
        path,
        cloud.points,
        viewpoint=cloud.viewpoint,
        double=True,
        colors=cloud.colors,
        label=cloud.labels,
    )
    assert PlyData.read(str(path)).text is False
    back = read_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_array_equal(back.labels, cloud.labels)
    np.testing.assert_array_equal(back.viewpoint, cloud.viewpoint)


def test_binary_ply_is_float32_by_default(tmp_path):
    cloud = _cloud()
    write_cloud_ply(tmp_path / "c.ply", cloud.points)
    back = read_cloud(tmp_path / "c.ply")
    np.testing.assert_allclose(back.points, cloud.points, rtol=1e-6, atol=1e-7)
    assert back.colors is None and back.labels is None and back.viewpoint is None


@pytest.mark.parametrize(
    ("color_names", "label_name", "coordinate"),
    [
        (("red", "green", "blue"), "label", "f4"),
        (("r", "g", "b"), "class", "f8"),
        (("diffuse_red", "diffuse_green", "diffuse_blue"), "labels", "f8"),
    ],
)
def test_ascii_ply_round_trip_with_alternative_property_names(
    tmp_path, color_names, label_name, coordinate
):
    cloud = _cloud(60)
    dtype = [(axis, coordinate) for axis in "xyz"]
    dtype += [(name, "u1") for name in color_names] + [(label_name, "i4")]
    table = np.empty(len(cloud), dtype=dtype)
    for i, axis in enumerate("xyz"):
        table[axis] = cloud.points[:, i]
    for i, name in enumerate(color_names):
        table[name] = cloud.colors[:, i]
    table[label_name] = cloud.labels
    path = tmp_path / "ascii.ply"
    PlyData([PlyElement.describe(table, "vertex")], text=True, comments=["viewpoint 1 2 3"]).write(
        str(path)
    )
    back = read_cloud(path)
    expected = cloud.points.astype(coordinate).astype(np.float64)
    np.testing.assert_allclose(back.points, expected, rtol=1e-6)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_array_equal(back.labels, cloud.labels)
    np.testing.assert_array_equal(back.viewpoint, [1.0, 2.0, 3.0])


def test_ply_float_scalar_label_is_accepted_when_integral(tmp_path):
    table = np.zeros(5, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("scalar_label", "f4")])
    table["x"] = np.arange(5)
    table["scalar_label"] = [0, 1, 1, 2, 7]
    PlyData([PlyElement.describe(table, "vertex")]).write(str(tmp_path / "s.ply"))
    np.testing.assert_array_equal(read_cloud(tmp_path / "s.ply").labels, [0, 1, 1, 2, 7])
    table["scalar_label"][0] = 0.5
    PlyData([PlyElement.describe(table, "vertex")]).write(str(tmp_path / "bad.ply"))
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / "bad.ply")
    _assert_one_line(error, "bad.ply", "labels")


def test_write_cloud_ply_splits_vectors_and_types_scalars(tmp_path):
    n = 30
    points = RNG.normal(size=(n, 3))
    path = tmp_path / "fields.ply"
    write_cloud_ply(
        path,
        points,
        colors=RNG.random((n, 3)),  # 0..1 floats become uchar
        normal=RNG.normal(size=(n, 3)),
        u=RNG.random(n),
        region=np.arange(n),
        boundary=np.arange(n) % 2 == 0,
        skipped=None,
    )
    vertex = PlyData.read(str(path))["vertex"]
    types = {prop.name: prop.val_dtype for prop in vertex.properties}
    assert list(types) == [
        "x", "y", "z", "red", "green", "blue",
        "normal_x", "normal_y", "normal_z", "u", "region", "boundary",
    ]  # fmt: skip
    assert types["x"].endswith("f4") and types["u"].endswith("f4")
    assert types["red"].endswith("u1") and types["boundary"].endswith("u1")
    assert types["region"].endswith("i4")
    np.testing.assert_array_equal(vertex["boundary"], np.arange(n) % 2 == 0)
    with pytest.raises(CloudError):
        write_cloud_ply(path, points, bad=np.zeros((n, 2)))
    with pytest.raises(CloudError):
        write_cloud_ply(path, points, short=np.zeros(n - 1))


@pytest.mark.parametrize("ascii_", [True, False])
def test_pcd_round_trip_via_open3d(tmp_path, ascii_):
    points = RNG.normal(size=(100, 3))
    colors = RNG.integers(0, 256, size=(100, 3)).astype(np.uint8)
    o3d_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    o3d_cloud.colors = o3d.utility.Vector3dVector(colors / 255.0)
    path = tmp_path / "cloud.pcd"
    assert o3d.io.write_point_cloud(str(path), o3d_cloud, write_ascii=ascii_)
    back = read_cloud(path)
    np.testing.assert_allclose(back.points, points, rtol=1e-6, atol=1e-6)  # PCD stores float32
    np.testing.assert_array_equal(back.colors, colors)
    assert back.viewpoint is None  # open3d writes the default VIEWPOINT 0 0 0 1 0 0 0


def test_pcd_label_field_is_read(tmp_path):
    points = RNG.normal(size=(40, 3)).astype(np.float32)
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points))
    cloud.point.label = o3d.core.Tensor(np.arange(40, dtype=np.int32)[:, None])
    assert o3d.t.io.write_point_cloud(str(tmp_path / "l.pcd"), cloud)
    back = read_cloud(tmp_path / "l.pcd")
    np.testing.assert_array_equal(back.labels, np.arange(40))
    assert back.colors is None


def test_xyz_with_and_without_colour(tmp_path):
    points = RNG.normal(size=(20, 3))
    colors = RNG.integers(0, 256, size=(20, 3))
    plain = tmp_path / "plain.xyz"
    np.savetxt(plain, points, header="x y z", comments="# ")
    back = read_cloud(plain)
    np.testing.assert_allclose(back.points, points)
    assert back.colors is None
    coloured = tmp_path / "coloured.xyz"
    np.savetxt(coloured, np.hstack([points, colors]), fmt="%.17g")
    back = read_cloud(coloured)
    np.testing.assert_array_equal(back.points, points)
    np.testing.assert_array_equal(back.colors, colors)
    floats = tmp_path / "floats.xyz"
    np.savetxt(floats, np.hstack([points, colors / 255.0]), fmt="%.17g")
    np.testing.assert_array_equal(read_cloud(floats).colors, colors)


@pytest.mark.parametrize("scale", ["bytes", "unit"])
def test_npz_with_colours_labels_and_viewpoint(tmp_path, scale):
    cloud = _cloud()
    colors = cloud.colors if scale == "bytes" else cloud.colors / 255.0
    path = tmp_path / "cloud.npz"
    np.savez(
        path,
        points=cloud.points,
        colors=colors.astype(np.int64 if scale == "bytes" else np.float32),
        labels=cloud.labels,
        viewpoint=cloud.viewpoint,
    )
    back = read_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_array_equal(back.labels, cloud.labels)
    np.testing.assert_array_equal(back.viewpoint, cloud.viewpoint)


def test_npz_points_only(tmp_path):
    np.savez(tmp_path / "p.npz", points=np.eye(3))
    back = read_cloud(tmp_path / "p.npz")
    assert back.colors is None and back.labels is None and back.viewpoint is None


def test_read_keeps_some_non_finite_rows_for_clean(tmp_path):
    points = RNG.normal(size=(10, 3))
    points[3] = np.nan
    np.savez(tmp_path / "p.npz", points=points)
    assert len(read_cloud(tmp_path / "p.npz")) == 10


# ---------------------------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / "missing.ply")
    _assert_one_line(error, "missing.ply", "no such file")


def test_unknown_extension(tmp_path):
    (tmp_path / "a.txt").write_text("1 2 3\n")
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / "a.txt")
    _assert_one_line(error, "a.txt", "unsupported cloud format '.txt'", ".ply, .pcd, .xyz or .npz")


def test_directory_is_refused(tmp_path):
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / "d.ply")
    _assert_one_line(error, "d.ply", "directory")


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz", ".npz"])
def test_garbage_bytes_are_refused(tmp_path, suffix):
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(CloudError) as error:
        read_cloud(path)
    _assert_one_line(error, f"garbage{suffix}")


def test_truncated_binary_ply_is_refused(tmp_path):
    path = tmp_path / "cut.ply"
    write_cloud_ply(path, RNG.normal(size=(100, 3)))
    path.write_bytes(path.read_bytes()[:-50])
    with pytest.raises(CloudError) as error:
        read_cloud(path)
    _assert_one_line(error, "cut.ply", "not a readable PLY file")


def test_ply_without_coordinates_is_refused(tmp_path):
    table = np.zeros(4, dtype=[("x", "f4"), ("y", "f4")])
    PlyData([PlyElement.describe(table, "vertex")]).write(str(tmp_path / "xy.ply"))
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / "xy.ply")
    _assert_one_line(error, "xy.ply", "z coordinate")


def _write_empty(path):
    if path.suffix == ".ply":
        write_cloud_ply(path, np.zeros((0, 3)))
    elif path.suffix == ".xyz":
        path.write_text("# only a comment\n")
    elif path.suffix == ".npz":
        np.savez(path, points=np.zeros((0, 3)))
    else:
        path.write_text(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            "WIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA ascii\n"
        )


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz", ".npz"])
def test_empty_file(tmp_path, suffix):
    (tmp_path / f"empty{suffix}").write_bytes(b"")
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / f"empty{suffix}")
    _assert_one_line(error, f"empty{suffix}", "empty file, no points")


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz", ".npz"])
def test_zero_points(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    _write_empty(path)
    with pytest.raises(CloudError) as error:
        read_cloud(path)
    _assert_one_line(error, f"empty{suffix}", "no points")


@pytest.mark.parametrize("suffix", [".ply", ".xyz", ".npz"])
def test_only_non_finite_points(tmp_path, suffix):
    points = np.full((120, 3), np.nan)
    points[::2, 0] = np.inf
    path = tmp_path / f"x{suffix}"
    if suffix == ".ply":
        write_cloud_ply(path, points)
    elif suffix == ".xyz":
        np.savetxt(path, points)
    else:
        np.savez(path, points=points)
    with pytest.raises(CloudError) as error:
        read_cloud(path)
    _assert_one_line(error, f"x{suffix}", "all 120 points are non-finite")


def test_npz_problems(tmp_path):
    np.save(tmp_path / "single.npy", np.eye(3))
    (tmp_path / "single.npy").rename(tmp_path / "single.npz")
    cases = {
        "single.npz": "not an NPZ file (not a zip archive)",
        "nopoints.npz": "no 'points' array (found colors)",
        "flat.npz": "'points' has shape (4, 2)",
        "colors.npz": "'colors' has shape",
        "range.npz": "colours span",
    }
    np.savez(tmp_path / "nopoints.npz", colors=np.zeros((3, 3)))
    np.savez(tmp_path / "flat.npz", points=np.zeros((4, 2)))
    np.savez(tmp_path / "colors.npz", points=np.eye(3), colors=np.zeros((2, 3)))
    np.savez(tmp_path / "range.npz", points=np.eye(3), colors=np.full((3, 3), 400))
    for name, expected in cases.items():
        with pytest.raises(CloudError) as error:
            read_cloud(tmp_path / name)
        _assert_one_line(error, name, expected)


def test_xyz_wrong_column_count(tmp_path):
    np.savetxt(tmp_path / "four.xyz", np.zeros((3, 4)))
    with pytest.raises(CloudError) as error:
        read_cloud(tmp_path / "four.xyz")
    _assert_one_line(error, "four.xyz", "4 columns")


def test_points_on_a_line_have_no_surface(tmp_path):
    t = np.linspace(0, 1, 50)[:, None]
    np.savez(tmp_path / "line.npz", points=np.array([1.0, 2.0, 3.0]) * t + 5.0)
    cloud = read_cloud(tmp_path / "line.npz")
    with pytest.raises(CloudError) as error:
        surface_rank_check(cloud.points, name="line.npz")
    _assert_one_line(error, "line.npz", "points lie on a line: no surface")


def test_surface_rank_check_tiny_coincident_and_planar():
    with pytest.raises(CloudError, match="fewer than 4 points"):
        surface_rank_check(np.eye(3))
    with pytest.raises(CloudError, match="coincide"):
        surface_rank_check(np.ones((10, 3)))
    surface_rank_check(_grid(5, 0.1))  # exactly planar is fine
    surface_rank_check(_sphere(20))


# ----------------------------------------------------------------------------------- cleaning


def test_clean_drops_non_finite_and_duplicates_with_index_map():
    points = RNG.normal(size=(12, 3))
    points[2, 1] = np.nan
    points[5] = np.inf
    points[7] = points[3]  # duplicate of 3: keep the first
    points[9] = points[0]
    labels = np.arange(12)
    cleaned, index = clean(PointCloud(points, labels=labels))
    np.testing.assert_array_equal(index, [0, 1, 3, 4, 6, 8, 10, 11])
    np.testing.assert_array_equal(cleaned.points, points[index])
    np.testing.assert_array_equal(cleaned.labels, index)


def test_clean_all_non_finite():
    with pytest.raises(CloudError, match="all 7 points are non-finite"):
        clean(PointCloud(np.full((7, 3), np.nan)))


def test_voxel_downsampling_counts_means_colours_and_majority_labels():
    # Six unit voxels holding 5 points each, plus an anchor at (0, 0, -1) that puts the grid
    # (which starts at the cloud's minimum) on integer coordinates and is a voxel of its own.
    centres = np.array([[i + 0.5, j + 0.5, 0.5] for i in range(3) for j in range(2)])
    offsets = RNG.uniform(-0.25, 0.25, size=(6, 5, 3))
    points = np.vstack([(centres[:, None, :] + offsets).reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    labels = np.append(np.array([[v, v, v, 9, 8] for v in range(6)]).reshape(-1), 100)
    grey = np.append(np.repeat(np.arange(6) * 40, 5), 255)
    grey[:30:5] += 10  # one point per voxel brighter by 10: the mean is 40 v + 2
    order = RNG.permutation(len(points))
    cloud = PointCloud(
        points[order], colors=np.repeat(grey[order, None], 3, axis=1), labels=labels[order]
    )
    cleaned, index = clean(cloud, voxel_size=1.0)
    assert len(cleaned) == 7 and len(index) == 7
    sort = np.argsort(cleaned.labels)
    np.testing.assert_array_equal(cleaned.labels[sort], [0, 1, 2, 3, 4, 5, 100])
    expected = np.vstack([centres + offsets.mean(axis=1), [[0.0, 0.0, -1.0]]])
    np.testing.assert_allclose(cleaned.points[sort], expected, atol=1e-12)
    np.testing.assert_array_equal(cleaned.colors[sort][:, 0], [*(np.arange(6) * 40 + 2), 255])
    # Each representative is the input point of its voxel nearest to the voxel's mean.
    np.testing.assert_array_equal(np.floor(cloud.points[index]), np.floor(cleaned.points))
    for row, rep in enumerate(index):
        same = (np.floor(cloud.points) == np.floor(cleaned.points[row])).all(axis=1)
        distance = np.linalg.norm(cloud.points - cleaned.points[row], axis=1)
        assert rep == np.flatnonzero(same)[np.argmin(distance[same])]


def test_voxel_majority_ties_go_to_the_smallest_label():
    points = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.1, 0.2], [0.1, 0.3, 0.3]])
    cleaned, _ = clean(PointCloud(points, labels=[5, 5, 2, 2]), voxel_size=1.0)
    np.testing.assert_array_equal(cleaned.labels, [2])


def test_outlier_removal_drops_planted_outliers_only():
    surface = _sphere(2000)
    outliers = np.array([[5.0, 0, 0], [0, -6.0, 0], [0, 0, 7.0], [4.0, 4.0, 4.0]])
    points = np.vstack([surface[:1000], outliers, surface[1000:]])
    cleaned, index = clean(PointCloud(points), outlier_neighbors=10, outlier_std_ratio=2.0)
    assert set(range(1000, 1004)).isdisjoint(index)
    assert len(cleaned) >= 0.97 * len(surface)


def test_clean_composes_all_steps_index_map():
    points = np.vstack([_sphere(3000), [[9.0, 9.0, 9.0]], [[np.nan, 0, 0]]])
    cleaned, index = clean(PointCloud(points), voxel_size=0.05, outlier_neighbors=8)
    assert len(cleaned) < 3000 and 3000 not in index and 3001 not in index
    assert np.linalg.norm(points[index] - cleaned.points, axis=1).max() < 0.05 * np.sqrt(3)


# ------------------------------------------------------------------------------------ normals


def test_kruskal_signs_match_walking_the_minimum_spanning_tree():
    """Random weights and sign flips per undirected edge, so the answer depends on the tree:
    the parity union-find must give the signs of walking scipy's minimum spanning tree from the
    lowest-numbered node of each component."""
    rng = np.random.default_rng(3)
    points = np.vstack([rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 50.0])
    neighbors = knn(points, 6)
    n, k = neighbors.index.shape
    rows = np.repeat(np.arange(n), k)
    cols = neighbors.index.ravel()
    low, high = np.minimum(rows, cols), np.maximum(rows, cols)
    pair_weight = rng.random((n, n))
    pair_flip = rng.random((n, n)) < 0.5
    weight, flip = pair_weight[low, high], pair_flip[low, high]
    sign, component, count = kruskal_signs(
        neighbors.index, flip.reshape(n, k), np.argsort(weight, kind="stable")
    )
    pairs = np.unique(low * n + high)  # mutual neighbours: one edge, not a summed pair
    a, b = pairs // n, pairs % n
    graph = csgraph.minimum_spanning_tree(
        sparse.csr_matrix((pair_weight[a, b], (a, b)), shape=(n, n))
    )
    ncomp, labels = csgraph.connected_components(graph, directed=False)
    assert count == ncomp == 2
    expected = np.zeros(n)
    for root in [int(np.flatnonzero(labels == c).min()) for c in range(ncomp)]:
        order, parent = csgraph.breadth_first_order(graph, root, directed=False)
        expected[root] = 1.0
        for node in order[1:]:  # the reference walks the tree; the code must not
            p = parent[node]
            expected[node] = expected[p] * (-1.0 if pair_flip[min(p, node), max(p, node)] else 1.0)
    np.testing.assert_array_equal(sign, expected)
    assert np.array_equal(component[:300], np.zeros(300)) and np.all(component[300:] == 1)


def test_normals_on_a_sphere_point_outward():
    points = _sphere(1000)
    normals = estimate_normals(points, knn(points, 10))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    outward = np.einsum("ij,ij->i", normals, points)
    assert outward.mean() > 0.99 and outward.min() > 0.9


def test_normals_face_the_viewpoint():
    points = _sphere(1000)
    viewpoint = np.array([0.0, 0.0, 0.2])  # inside: every normal turns inward
    normals = estimate_normals(points, knn(points, 10), viewpoint=viewpoint)
    assert (np.einsum("ij,ij->i", normals, viewpoint - points) > 0).all()


def test_normals_of_a_plane_are_consistent():
    points = _grid(30, 0.01) + np.array([0.3, -0.2, 1.0])
    normals = estimate_normals(points, knn(points, 8))
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-9)
    assert np.unique(np.sign(normals[:, 2])).size == 1
    up = estimate_normals(points, knn(points, 8), viewpoint=np.array([0.0, 0.0, 5.0]))
    assert (up[:, 2] > 0.999).all()


def test_normals_of_a_noisy_hemisphere_are_consistent():
    points = _sphere(4000, seed=1)
    points = points[points[:, 2] > 0]
    points = points + np.random.default_rng(2).normal(scale=0.01, size=points.shape)
    normals = estimate_normals(points, knn(points, 12))
    assert _kNN_signs_agree(normals, 12, points) == 1.0
    assert (np.einsum("ij,ij->i", normals, points) > 0).mean() > 0.99


def test_normals_of_two_separate_spheres_point_out_of_each():
    a = _sphere(800, center=(0, 0, 0))
    b = _sphere(600, center=(5, 0, 0), radius=0.5, seed=1)
    points = np.vstack([a, b])
    normals = estimate_normals(points, knn(points, 10))
    assert (np.einsum("ij,ij->i", normals[:800], a) > 0.9).all()
    assert (np.einsum("ij,ij->i", normals[800:], b - [5, 0, 0]) > 0.45).all()


def test_normals_refuse_mismatched_neighbours():
    points = _sphere(50)
    with pytest.raises(CloudError):
        estimate_normals(points[:40], knn(points, 5))


# -------------------------------------------------------------------- spacing and components


def test_mean_spacing_of_a_square_grid_is_the_grid_step():
    a = 0.02
    neighbors = knn(_grid(40, a), 8)
    assert mean_spacing(neighbors, k=4) == pytest.approx(a, rel=0.02)
    spacing = local_spacing(neighbors, k=4)
    interior = spacing[(np.arange(1600) % 40 > 0) & (np.arange(1600) % 40 < 39)][40:-40]
    np.testing.assert_allclose(interior, a, rtol=1e-12)
    with pytest.raises(ValueError):
        mean_spacing(neighbors, k=9)


def test_two_separated_clusters_are_two_components():
    points = np.vstack([_sphere(300), _sphere(200, center=(10, 0, 0), seed=1)])
    count, labels = connected_components(knn(points, 8), len(points))
    assert count == 2
    np.testing.assert_array_equal(labels, [0] * 300 + [1] * 200)  # largest first


def test_long_edges_are_cut_even_when_knn_links_the_pieces():
    # 12 points a little off a big grid: with k = 16 each must take neighbours on the grid.
    big = _grid(30, 0.01)
    small = _grid(4, 0.01)[:12] + np.array([0.5, 0.0, 0.0])
    points = np.vstack([big, small])
    neighbors = knn(points, 16)
    assert connected_components(neighbors, len(points), max_edge_factor=None)[0] == 1
    count, labels = connected_components(neighbors, len(points))
    assert count == 2
    assert (labels[-12:] == 1).all() and (labels[:-12] == 0).all()


# ---------------------------------------------------------------------------------------------
# Selecting points by colour: RGB distance, or chromaticity, which shading leaves unchanged


def _shaded(rgb, brightness: np.ndarray) -> np.ndarray:
    return np.clip(np.outer(brightness, rgb), 0, 255).round().astype(np.uint8)


def test_chroma_colour_selection_ignores_shading_where_rgb_distance_does_not():
    from teleop_vf.field.regions import CHROMA_MIN_SUM, ColorSelector, chromaticity

    brightness = np.linspace(0.2, 1.0, 9)
    red, beige = (220, 40, 40), (217, 199, 168)
    colors = np.concatenate([_shaded(red, brightness), _shaded(beige, brightness), [[0, 0, 0]]])
    cloud = PointCloud(RNG.normal(size=(len(colors), 3)), colors)
    by_chroma = ColorSelector((220.0, 40.0, 40.0), 0.2, "chroma").mask(cloud)
    np.testing.assert_array_equal(by_chroma, [True] * 9 + [False] * 10)
    by_rgb = ColorSelector((220.0, 40.0, 40.0), 60.0).mask(cloud)
    assert by_rgb[:9].sum() < 4  # the darker reds are far in RGB
    np.testing.assert_allclose(
        chromaticity(colors[:9]), np.tile([0.733, 0.133, 0.133], (9, 1)), atol=0.01
    )
    np.testing.assert_array_equal(chromaticity(np.zeros((2, 3))), np.zeros((2, 3)))
    # Too dark to tell: never selected, whatever its chromaticity.
    dim = PointCloud(np.zeros((1, 3)), np.array([[int(CHROMA_MIN_SUM) - 10, 3, 3]], np.uint8))
    assert not ColorSelector((220.0, 40.0, 40.0), 0.5, "chroma").mask(dim).any()
    with pytest.raises(ValueError, match="unknown space"):
        ColorSelector((1.0, 2.0, 3.0), 0.1, "hsv").mask(cloud)


def test_spec_reads_the_colour_space_and_a_regions_paint_colour():
    from teleop_vf.field.regions import ColorSelector, SphereSelector
    from teleop_vf.field.spec import SpecError, parse_spec

    def spec(select, **region):
        return {"regions": [{"name": "a", "select": select, "value": 1.0, **region}]}

    (region,) = parse_spec(spec({"color": [220, 40, 40], "space": "chroma"})).regions
    assert region.select == ColorSelector((220.0, 40.0, 40.0), 0.2, "chroma")
    (region,) = parse_spec(spec({"color": [220, 40, 40], "space": "rgb", "tol": 9})).regions
    assert region.select == ColorSelector((220.0, 40.0, 40.0), 9.0) and region.color is None
    ball = {"sphere": {"center": [0, 0, 0], "radius": 0.1}}
    (region,) = parse_spec(spec(ball, color=[30, 190, 50])).regions
    assert region.select == SphereSelector((0.0, 0.0, 0.0), 0.1)
    assert region.color == (30.0, 190.0, 50.0)
    with pytest.raises(SpecError, match="space must be rgb or chroma"):
        parse_spec(spec({"color": [1, 2, 3], "space": "hue"}))
    with pytest.raises(SpecError, match="color must be RGB in 0–255"):
        parse_spec(spec(ball, color=[300, 0, 0]))
    with pytest.raises(SpecError, match="color"):
        parse_spec(spec(ball, color="red"))
