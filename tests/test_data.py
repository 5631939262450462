"""Test data: the shipped bunny scan, surface sampling and synthetic partial views."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest

from teleop_vf.experiments.data import (
    bunny_cloud,
    bunny_scan_path,
    load_bunny_mesh,
    sample_surface,
    synthetic_partial_view,
)
from teleop_vf.field.components import connected_components
from teleop_vf.field.neighbors import knn, mean_spacing
from teleop_vf.field.normals import estimate_normals


def _unit_sphere_mesh() -> tuple[np.ndarray, np.ndarray]:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=30)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _square(z: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles spanning [-half, half]² at height z, facing +z."""
    vertices = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


def test_bunny_scan_is_shipped_with_8171_points():
    path = bunny_scan_path()
    assert path.is_file() and path.name == "bun_zipper_res2.ply"
    cloud = bunny_cloud()
    assert len(cloud) == 8171
    assert np.isfinite(cloud.points).all()


def test_loading_the_bunny_does_not_import_pydrake_or_manipulation():
    code = (
        "import sys\n"
        "from teleop_vf.experiments.data import bunny_cloud, load_bunny_mesh\n"
        "assert len(bunny_cloud()) == 8171\n"
        "assert load_bunny_mesh()[1].shape == (16301, 3)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pydrake', 'manipulation')))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert result.stdout.strip() == "[]"


def test_bunny_mesh_shape_and_orientation():
    vertices, faces = load_bunny_mesh()
    assert vertices.shape == (8171, 3) and faces.shape == (16301, 3)
    assert not vertices.flags.writeable and not faces.flags.writeable
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    signed_volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert signed_volume > 0  # triangles wind outward


def test_bunny_scan_is_one_component_with_oriented_normals():
    cloud = bunny_cloud()
    neighbors = knn(cloud.points, 16)
    count, _ = connected_components(neighbors, len(cloud))
    assert count == 1
    assert 0.002 < mean_spacing(neighbors) < 0.004
    # Against the mesh's area-weighted vertex normals (vertices in no triangle have none).
    vertices, faces = load_bunny_mesh()
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normal = np.cross(b - a, c - a)
    vertex_normal = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(vertex_normal, faces[:, i], face_normal)
    used = np.linalg.norm(vertex_normal, axis=1) > 0
    normals = estimate_normals(cloud.points, neighbors)
    agree = np.einsum("ij,ij->i", normals[used], vertex_normal[used]) > 0
    assert agree.mean() > 0.995


def test_sample_surface_counts_and_seeded_determinism():
    vertices, faces = load_bunny_mesh()
    points, face_index = sample_surface(vertices, faces, 5000, seed=7)
    assert points.shape == (5000, 3) and face_index.shape == (5000,)
    again, again_faces = sample_surface(vertices, faces, 5000, seed=7)
    np.testing.assert_array_equal(points, again)
    np.testing.assert_array_equal(face_index, again_faces)
    other, _ = sample_surface(vertices, faces, 5000, seed=8)
    assert not np.array_equal(points, other)
    assert sample_surface(vertices, faces, 0)[0].shape == (0, 3)


def test_samples_lie_on_their_triangles_and_follow_area():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 1.5
    points, face_index = sample_surface(vertices, faces, 40000, seed=1)
    assert abs((face_index == 1).mean() - 0.75) < 0.01
    first = points[face_index == 0]
    assert (first[:, 2] == 0).all() and (first[:, :2] >= 0).all()
    assert (first[:, 0] + first[:, 1] <= 1 + 1e-12).all()
    second = points[face_index == 1]
    assert (second[:, 2] == 1).all() and (second[:, 0] / 3 + second[:, 1] <= 1 + 1e-12).all()
    # Uniform inside a triangle: the mean is the centroid.
    np.testing.assert_allclose(first.mean(axis=0), [1 / 3, 1 / 3, 0], atol=0.01)


def test_bunny_cloud_resampled():
    cloud = bunny_cloud(3000, seed=2)
    assert len(cloud) == 3000
    np.testing.assert_array_equal(cloud.points, bunny_cloud(3000, seed=2).points)


def test_partial_view_of_a_sphere_is_the_visible_cap():
    vertices, faces = _unit_sphere_mesh()
    viewpoint = np.array([0.0, 0.0, 5.0])
    view = synthetic_partial_view(vertices, faces, viewpoint, 20000, seed=3)
    np.testing.assert_array_equal(view.viewpoint, viewpoint)
    # From distance 5 a unit sphere shows the cap z > 1/5: 40 % of the area.
    assert 0.37 < len(view) / 20000 < 0.41
    assert (np.einsum("ij,ij->i", view.points, viewpoint - view.points) > 0).all()
    assert view.points[:, 2].min() > 0.15


def test_partial_view_hides_what_is_behind():
    front_v, front_f = _square(1.0, 0.5)
    back_v, back_f = _square(0.0, 1.0)
    vertices = np.vstack([front_v, back_v])
    faces = np.vstack([front_f, back_f + 4])
    view = synthetic_partial_view(vertices, faces, np.array([0.0, 0.0, 3.0]), 20000, seed=4)
    back = view.points[view.points[:, 2] < 0.5]
    # The front square's shadow on the back one, seen from z = 3, is |x|, |y| < 0.75.
    assert len(back) > 0
    assert (np.abs(back[:, :2]).max(axis=1) > 0.75 - 1e-9).all()
    front = view.points[view.points[:, 2] > 0.5]
    assert len(front) > 0.15 * 20000  # the front square is a fifth of the area, all in view
    # Seen from below, only the back square's underside would face the camera: nothing does.
    below = synthetic_partial_view(vertices, faces, np.array([0.0, 0.0, -3.0]), 2000)
    assert len(below) == 0


def test_noise_moves_points_along_the_view_rays():
    vertices, faces = _unit_sphere_mesh()
    viewpoint = np.array([0.0, 0.0, 5.0])
    clean_view = synthetic_partial_view(vertices, faces, viewpoint, 5000, seed=5)
    noisy = synthetic_partial_view(vertices, faces, viewpoint, 5000, noise_std=0.01, seed=5)
    np.testing.assert_array_equal(len(clean_view), len(noisy))
    shift = noisy.points - clean_view.points
    ray = clean_view.points - viewpoint
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(np.cross(shift, ray), axis=1), 0, atol=1e-12)
    assert np.std(np.einsum("ij,ij->i", shift, ray)) == pytest.approx(0.01, rel=0.1)


def test_partial_bunny_view_is_smaller_and_faces_the_camera():
    vertices, faces = load_bunny_mesh()
    viewpoint = vertices.mean(axis=0) + np.array([0.0, 0.05, 0.4])
    view = synthetic_partial_view(vertices, faces, viewpoint, 20000, noise_std=0.0003, seed=6)
    assert 0.2 * 20000 < len(view) < 0.6 * 20000
    neighbors = knn(view.points, 12)
    toward = estimate_normals(view.points, neighbors, viewpoint=viewpoint)
    propagated = estimate_normals(view.points, neighbors)
    assert (np.einsum("ij,ij->i", toward, propagated) > 0).mean() > 0.99
