"""Shared cloud generators for the numerics tests.

Every generator is deterministic (seeded) and returns a :class:`Cloud`: the points, their exact
unit normals (outward on spheres, +z on planes) and the nominal spacing ``h`` of the sampling, so
tests can derive their tolerances from h.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True)
class Cloud:
    points: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3), exact unit normals of the underlying surface
    h: float  # nominal spacing: sqrt(area per point)

    def __len__(self) -> int:
        return len(self.points)


def _sphere_cloud(points: np.ndarray, radius: float) -> Cloud:
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    return Cloud(radius * normals, normals, radius * np.sqrt(4.0 * np.pi / len(points)))


def fibonacci_sphere(n: int, radius: float = 1.0) -> Cloud:
    """n points on the sphere by the Fibonacci (golden-angle) spiral: near-uniform spacing."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = GOLDEN_ANGLE * i
    return _sphere_cloud(np.column_stack([r * np.cos(phi), r * np.sin(phi), z]), radius)


def random_sphere(n: int, seed: int = 0, radius: float = 1.0) -> Cloud:
    """n points uniformly at random on the sphere (irregular sampling, no minimum distance)."""
    rng = np.random.default_rng(seed)
    return _sphere_cloud(rng.normal(size=(n, 3)), radius)


def noisy(cloud: Cloud, seed: int = 0, scale: float = 0.5) -> Cloud:
    """The cloud moved along its normals by Gaussian noise of standard deviation scale·h.

    The normals stay those of the clean surface (they are the reference for gradients)."""
    rng = np.random.default_rng(seed)
    shift = rng.normal(scale=scale * cloud.h, size=len(cloud))
    return Cloud(cloud.points + shift[:, None] * cloud.normals, cloud.normals, cloud.h)


def hemisphere(n_full: int, radius: float = 1.0) -> Cloud:
    """The upper half z ≥ 0 of a Fibonacci sphere of ``n_full`` points: a partial cloud with an
    open edge on the equator (about n_full/2 points)."""
    full = fibonacci_sphere(n_full, radius)
    keep = full.points[:, 2] >= 0.0
    return Cloud(full.points[keep], full.normals[keep], full.h)


def planar_grid(nx: int, ny: int, spacing: float = 1.0) -> Cloud:
    """A regular nx × ny grid in the plane z = 0 (exactly planar), corner at the origin."""
    x, y = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    points = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    return Cloud(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), spacing)


def random_plane(n: int, size: float = 1.0, seed: int = 0) -> Cloud:
    """n points uniformly at random in the square [0, size]² of the plane z = 0 (exactly planar)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, size, size=(n, 2))
    points = np.column_stack([xy, np.zeros(n)])
    return Cloud(points, np.tile([0.0, 0.0, 1.0], (n, 1)), size / np.sqrt(n))


def jittered_grid(nx: int, ny: int, spacing: float = 1.0, jitter: float = 0.25, seed: int = 0):
    """A planar grid (z = 0) whose points are moved in-plane by uniform noise of ±jitter·spacing:
    irregular but without near-coincident points."""
    grid = planar_grid(nx, ny, spacing)
    rng = np.random.default_rng(seed)
    points = grid.points.copy()
    points[:, :2] += rng.uniform(-jitter, jitter, size=(len(points), 2)) * spacing
    return Cloud(points, grid.normals, spacing)


def plane_with_hole(n: int = 41, spacing: float = 1.0, hole_radius: float = 6.0) -> Cloud:
    """An n × n planar grid (z = 0) without the points closer than ``hole_radius`` to its centre."""
    grid = planar_grid(n, n, spacing)
    centre = hole_centre(n, spacing)
    keep = np.linalg.norm(grid.points - centre, axis=1) >= hole_radius
    return Cloud(grid.points[keep], grid.normals[keep], spacing)


def hole_centre(n: int = 41, spacing: float = 1.0) -> np.ndarray:
    """The centre of :func:`plane_with_hole`'s hole."""
    return np.array([0.5 * (n - 1) * spacing, 0.5 * (n - 1) * spacing, 0.0])


def strip(length: int, width: int = 3, spacing: float = 1.0) -> Cloud:
    """A long planar grid strip: ``length`` × ``width`` points along x (z = 0)."""
    return planar_grid(length, width, spacing)


def sphere_theta(points: np.ndarray) -> np.ndarray:
    """Polar angle θ ∈ [0, π] of points about the +z axis."""
    r = np.linalg.norm(points, axis=1)
    return np.arccos(np.clip(points[:, 2] / r, -1.0, 1.0))


def two_patches(n: int = 20, spacing: float = 1.0, gap: float = 10.0) -> Cloud:
    """Two n × n planar grids (z = 0) side by side along x, ``gap`` spacings apart: two separate
    components. The first n² points are the left patch."""
    left = planar_grid(n, n, spacing)
    right = left.points + np.array([(n - 1 + gap) * spacing, 0.0, 0.0])
    return Cloud(np.vstack([left.points, right]), np.vstack([left.normals, left.normals]), spacing)


def convex_hull_area_perimeter(points: np.ndarray) -> tuple[float, float]:
    """Area and perimeter of the convex hull of planar points (x, y columns)."""
    hull = ConvexHull(np.asarray(points)[:, :2])
    return float(hull.volume), float(hull.area)


def random_cylinder(n: int, radius: float = 1.0, height: float = 2.0 * np.pi, seed: int = 0):
    """n points uniformly at random on an open cylinder about the z axis (z in [0, height]):
    a flat surface (zero Gaussian curvature) with exact outward normals."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 2.0 * np.pi, n)
    z = rng.uniform(0.0, height, n)
    normals = np.column_stack([np.cos(theta), np.sin(theta), np.zeros(n)])
    points = radius * normals + np.column_stack([np.zeros((n, 2)), z])
    return Cloud(points, normals, np.sqrt(2.0 * np.pi * radius * height / n))


def cylinder_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit tangents around (e_θ) and along (e_z) a cylinder about the z axis: both parallel
    fields of the flat cylinder."""
    theta = np.arctan2(points[:, 1], points[:, 0])
    around = np.column_stack([-np.sin(theta), np.cos(theta), np.zeros(len(points))])
    along = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    return around, along


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (degrees) between the rows of two (N, 3) arrays of vectors."""
    c = np.einsum("nc,nc->n", a, b)
    c = c / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def in_tangent_planes(v: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The vectors v projected onto the planes of the unit ``normals``."""
    return v - np.einsum("nc,nc->n", v, normals)[:, None] * normals
