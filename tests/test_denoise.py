"""Depth noise: its estimate against the spacing, the moving-least-squares projection that removes
it, and what the pipeline and its files say was applied."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData

from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.denoise import (
    MAX_SUPPORT,
    MIN_SUPPORT,
    NOISE_RATIO_THRESHOLD,
    denoise,
    noise_level,
    support_for,
)
from teleop_vf.field.pipeline import compute_field, write_result
from tests.helpers import fibonacci_sphere, noisy

RADIUS = 0.08
VIEWPOINT = np.array([0.45, 0.0, 0.0])


def _sphere(n: int = 12_000):
    return fibonacci_sphere(n, RADIUS)


def _camera_cap(n: int, sigma: float, seed: int = 0):
    """The part of a Fibonacci sphere a camera at VIEWPOINT sees, with depth noise along the
    view rays, and the noise-free points."""
    s = _sphere(n)
    seen = s.points[np.einsum("ij,ij->i", s.normals, VIEWPOINT - s.points) > 0]
    ray = seen - VIEWPOINT
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    return seen + rng.normal(scale=sigma, size=(len(seen), 1)) * ray, seen


def _off_sphere(points: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(points, axis=1) - RADIUS)


def test_the_noise_estimate_matches_the_noise_and_ignores_curvature():
    clean = _sphere()
    level = noise_level(clean.points)
    assert level.sigma < 0.02 * clean.h, level
    assert 0.8 * clean.h < level.spacing < 1.3 * clean.h, level
    for scale in (0.3, 0.6, 1.2):
        level = noise_level(noisy(clean, seed=1, scale=scale).points)
        assert level.sigma == pytest.approx(scale * clean.h, rel=0.25), (scale, level)


def test_auto_leaves_a_clean_cloud_alone():
    clean = _sphere()
    moved, done = denoise(clean.points, method="auto")
    assert done.method == "none" and done.noise is not None
    assert done.noise.ratio < NOISE_RATIO_THRESHOLD
    np.testing.assert_array_equal(moved, clean.points)
    assert denoise(clean.points, method="none")[1].noise is None


@pytest.mark.parametrize("scale", [0.4, 1.0])
def test_auto_projects_a_noisy_cloud_closer_to_the_surface(scale):
    cloud = noisy(_sphere(), seed=2, scale=scale)
    moved, done = denoise(cloud.points, method="auto")
    assert done.method == "mls" and not done.along_ray
    assert done.neighbors == support_for(done.noise.ratio)
    assert moved.shape == cloud.points.shape
    before = np.sqrt(np.mean(_off_sphere(cloud.points) ** 2))
    after = np.sqrt(np.mean(_off_sphere(moved) ** 2))
    assert after < 0.4 * before, (before, after)


def test_along_the_rays_a_point_returns_near_where_the_camera_saw_it():
    h = _sphere().h
    points, seen = _camera_cap(24_000, 1.0 * h)
    moved, done = denoise(points, VIEWPOINT, method="auto")
    assert done.method == "mls" and done.along_ray
    before = np.linalg.norm(points - seen, axis=1)
    after = np.linalg.norm(moved - seen, axis=1)
    # The noise lies along the rays: the ray meets the fitted surface near the noise-free point.
    assert np.median(after) < 0.35 * np.median(before), (np.median(before), np.median(after))
    assert np.sqrt(np.mean(_off_sphere(moved) ** 2)) < 0.35 * np.sqrt(
        np.mean(_off_sphere(points) ** 2)
    )


def test_a_spec_fixes_the_support_and_the_passes():
    cloud = noisy(_sphere(4000), seed=3, scale=0.5)
    _, done = denoise(cloud.points, method="mls", neighbors=30, passes=1)
    assert (done.method, done.neighbors, done.passes) == ("mls", 30, 1)
    assert done.describe().startswith("mls k=30 x1 normal (noise ")


def test_the_support_grows_with_the_noise_within_its_bounds():
    ks = [support_for(r) for r in np.linspace(0.0, 2.0, 41)]
    assert ks == sorted(ks)
    assert ks[0] == MIN_SUPPORT and ks[-1] == MAX_SUPPORT


def test_the_pipeline_and_its_files_say_what_was_applied(tmp_path):
    points, seen = _camera_cap(24_000, 1.5e-3)
    labels = np.zeros(len(points), np.int64)
    labels[seen[:, 2] > 0.03] = 1
    labels[seen[:, 2] < -0.03] = 2
    cloud = PointCloud(points, labels=labels, viewpoint=VIEWPOINT)
    spec = {
        "field": "laplace",
        "regions": [
            {"name": "a", "select": {"label": 1}, "value": 1.0},
            {"name": "b", "select": {"label": 2}, "value": 2.0},
        ],
    }
    result = compute_field(cloud, spec)
    text = result.denoising.describe()
    assert result.denoising.method == "mls" and text.startswith("mls k=") and " ray " in text
    # The surface is built on the projected points, and they map back to the input's.
    assert not np.array_equal(result.surface.points, points)
    np.testing.assert_array_equal(result.source_index, np.arange(len(points)))
    npz = write_result(result, tmp_path / "f.npz")
    assert str(np.load(npz)["denoising"]) == text
    ply = write_result(result, tmp_path / "f.ply")
    assert f"denoising {text}" in PlyData.read(str(ply)).comments
    fixed = compute_field(cloud, {**spec, "cleaning": {"denoise": "none"}})
    assert fixed.denoising.describe() == "none"
    np.testing.assert_array_equal(fixed.surface.points, points)
