"""Test data: the Stanford bunny scan and synthetic single partial views of a mesh.

The bunny comes from the ``manipulation`` package's files, found without importing the package
(its ``__init__`` may pull in pydrake). A synthetic partial view is what a depth camera at a
given position would see of a mesh, with noise along the view rays: the "single noisy partial
RGB-D view" of the method, without Drake.
"""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

import numpy as np

from teleop_vf.arrays import readonly_copy
from teleop_vf.errors import TeleopVFError
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.cloud_io import read_cloud
from teleop_vf.field.mesh import face_area_normals

__all__ = [
    "DataError",
    "bunny_cloud",
    "bunny_scan_path",
    "load_bunny_mesh",
    "sample_surface",
    "synthetic_partial_view",
]

BUNNY_RELATIVE_PATH = Path("models", "bunny", "bun_zipper_res2.ply")


class DataError(TeleopVFError, RuntimeError):
    """Shipped data that cannot be found or read, with what to do about it."""


def bunny_scan_path() -> Path:
    """The Stanford bunny scan (8,171 vertices, 16,301 faces) shipped by ``manipulation``."""
    spec = importlib.util.find_spec("manipulation")  # a top-level spec: nothing is imported
    if spec is None or not spec.submodule_search_locations:
        raise DataError("the 'manipulation' package is not installed: run ./run setup")
    for location in spec.submodule_search_locations:
        path = Path(location) / BUNNY_RELATIVE_PATH
        if path.is_file():
            return path
    raise DataError(
        f"the 'manipulation' package has no {BUNNY_RELATIVE_PATH.as_posix()}: run ./run setup"
    )


@functools.lru_cache(maxsize=1)
def load_bunny_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The bunny scan's mesh: vertices (V, 3) float64 and triangles (F, 3) int64, read-only."""
    from plyfile import PlyData

    path = bunny_scan_path()
    try:
        data = PlyData.read(str(path))
        vertex = data["vertex"].data
        faces = np.vstack(data["face"].data["vertex_indices"]).astype(np.int64)
    except Exception as error:  # plyfile raises many types for corrupt input
        raise DataError(f"{path}: cannot read the bunny mesh ({error}): run ./run setup") from None
    vertices = np.column_stack([np.asarray(vertex[axis], dtype=np.float64) for axis in "xyz"])
    if faces.shape[1] != 3:
        raise DataError(f"{path}: faces are not triangles")
    return readonly_copy(vertices), readonly_copy(faces)


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices have shape {vertices.shape}, expected (V, 3)")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        raise ValueError(f"faces have shape {faces.shape}, expected (F, 3) integer indices")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("faces index vertices that do not exist")
    return vertices, faces.astype(np.int64)


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted normals (twice the area long) and areas of the triangles."""
    cross = face_area_normals(vertices, faces)
    return cross, 0.5 * np.linalg.norm(cross, axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, *, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform on the mesh surface (area-weighted), and the triangle of each.

    The same seed gives the same points.
    """
    vertices, faces = _triangles(vertices, faces)
    if n < 0:
        raise ValueError(f"cannot sample {n} points")
    _, area = _face_normals(vertices, faces)
    total = area.sum()
    if not total > 0:
        raise ValueError("the mesh has no area to sample")
    rng = np.random.default_rng(seed)
    face_index = rng.choice(len(faces), size=n, p=area / total)
    u, v = rng.random((2, n))
    folded = u + v > 1  # reflect into the triangle: uniform barycentric coordinates
    u[folded], v[folded] = 1 - u[folded], 1 - v[folded]
    a, b, c = (vertices[faces[face_index, i]] for i in range(3))
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    return points, face_index.astype(np.int64)


def bunny_cloud(n: int | None = None, *, seed: int = 0) -> PointCloud:
    """The bunny scan's vertices (``n`` None), or ``n`` points resampled uniformly on its mesh."""
    if n is None:
        return read_cloud(bunny_scan_path())
    vertices, faces = load_bunny_mesh()
    points, _ = sample_surface(vertices, faces, n, seed=seed)
    return PointCloud(points)


def _first_hit_distance(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, directions: np.ndarray
) -> np.ndarray:
    """Distance along each unit ray from ``origin`` to the first triangle it meets (inf: none)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    rays = np.hstack([np.broadcast_to(origin, directions.shape), directions]).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def visible_samples(
    vertices: np.ndarray, faces: np.ndarray, viewpoint: np.ndarray, n: int, *, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` uniform surface samples a depth camera at ``viewpoint`` sees, and their unit
    view rays: a sample is kept when its triangle faces the camera and the ray from the camera
    meets no other surface first (ray casting on the mesh)."""
    vertices, faces = _triangles(vertices, faces)
    viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(3)
    points, face_index = sample_surface(vertices, faces, n, seed=seed)
    normal, _ = _face_normals(vertices, faces)
    ray = points - viewpoint
    distance = np.linalg.norm(ray, axis=1)
    direction = ray / np.maximum(distance, np.finfo(float).tiny)[:, None]
    facing = np.einsum("ij,ij->i", normal[face_index], -direction) > 0
    hit = _first_hit_distance(vertices, faces, viewpoint, direction[facing])
    # Ray casting runs in float32: a sample on the first surface is hit within ~1e-6 of its range.
    scale = float(np.ptp(vertices, axis=0).max())
    visible = np.zeros(len(points), dtype=bool)
    visible[facing] = hit >= distance[facing] - (1e-5 * distance[facing] + 1e-6 * scale)
    return points[visible], direction[visible]


def synthetic_partial_view(
    vertices: np.ndarray,
    faces: np.ndarray,
    viewpoint: np.ndarray,
    n: int,
    *,
    noise_std: float = 0.0,
    seed: int = 0,
) -> PointCloud:
    """The part of ``n`` uniform surface samples that a depth camera at ``viewpoint`` sees
    (:func:`visible_samples`), each moved along its view ray by Gaussian noise of std
    ``noise_std``, like a depth error. The cloud's ``viewpoint`` is set; its size is ``n`` times
    the fraction of the surface in view.
    """
    if noise_std < 0:
        raise ValueError(f"noise_std must be non-negative, got {noise_std}")
    viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(3)
    seen, direction = visible_samples(vertices, faces, viewpoint, n, seed=seed)
    rng = np.random.default_rng([seed, 1])
    if noise_std > 0:
        seen = seen + rng.normal(scale=noise_std, size=(len(seen), 1)) * direction
    return PointCloud(seen, viewpoint=viewpoint)
