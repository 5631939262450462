"""Tangent planes of a cloud: one orthonormal basis (e1, e2) per point's normal, and the compiled
helpers that put a neighbour into a point's tangent-plane coordinates and order neighbours by
angle around it (shared by the Voronoi cells, the gradient and the open-boundary test)."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from teleop_vf.arrays import freeze_fields


@dataclass(frozen=True)
class TangentFrames:
    """Per-point orthonormal tangent bases (e1, e2) with e1 × e2 = n."""

    e1: np.ndarray  # (N, 3)
    e2: np.ndarray  # (N, 3)

    def __post_init__(self) -> None:
        freeze_fields(self)


def tangent_frames(normals: np.ndarray) -> TangentFrames:
    """An orthonormal tangent basis per point, built from the axis least aligned with the normal.

    Unlike a basis built from (n_y, −n_x, 0), this never degenerates (e.g. on an exactly planar,
    z-facing cloud).
    """
    n = np.asarray(normals, dtype=np.float64)
    axis = np.zeros_like(n)
    axis[np.arange(len(n)), np.argmin(np.abs(n), axis=1)] = 1.0
    e1 = np.cross(n, axis)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return TangentFrames(e1, e2)


@numba.njit(cache=True)
def tangent_basis(n):  # pragma: no cover - compiled
    """:func:`tangent_frames`' basis (e1, e2) of one unit normal n, for compiled callers."""
    i = (
        0
        if abs(n[0]) <= abs(n[1]) and abs(n[0]) <= abs(n[2])
        else (1 if abs(n[1]) <= abs(n[2]) else 2)
    )
    axis = np.zeros(3)
    axis[i] = 1.0
    e1 = np.cross(n, axis)
    e1 /= np.sqrt(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)
    return e1, np.cross(n, e1)


@numba.njit(cache=True, inline="always")
def in_tangent_plane(points, e1, e2, i, q):  # pragma: no cover - compiled
    """Coordinates (x, y) of points[q] − points[i] in point i's tangent basis (e1, e2)."""
    dx = points[q, 0] - points[i, 0]
    dy = points[q, 1] - points[i, 1]
    dz = points[q, 2] - points[i, 2]
    x = dx * e1[i, 0] + dy * e1[i, 1] + dz * e1[i, 2]
    y = dx * e2[i, 0] + dy * e2[i, 1] + dz * e2[i, 2]
    return x, y


@numba.njit(cache=True, inline="always")
def pseudo_angle(x, y):  # pragma: no cover - compiled
    """A number in [0, 4) increasing with the angle of (x, y) from +x (the "diamond angle"):
    sorts directions as the angle does, without an arctangent."""
    if y >= 0.0:
        return y / (x + y) if x >= 0.0 else 1.0 - x / (y - x)
    return 2.0 - y / (-x - y) if x < 0.0 else 3.0 + x / (x - y)
