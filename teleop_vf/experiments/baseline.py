"""The Euclidean baseline: the same behaviours interpolated with the metric of R³.

Existing virtual fixtures work in the robot's workspace with the Euclidean metric (the seed's
introduction): a value set on a region reaches every point by straight-line distance, however
far the way along the surface, and guidance points straight at the target, through obstacles and
off the surface. These functions build that baseline on the same cloud and regions as ours, so
the demo can show where the two differ.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["euclidean_behaviour", "euclidean_flow", "off_surface_share", "surface_slope"]


def _distances(points: np.ndarray, region: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(N, R) Euclidean distance from every point to the nearest point of each region id."""
    return np.column_stack([cKDTree(points[region == r]).query(points)[0] for r in ids])


def euclidean_behaviour(
    points: np.ndarray, region: np.ndarray, values: np.ndarray, power: float = 2.0
) -> np.ndarray:
    """Shepard interpolation in R³ of per-region values (``values[r-1]`` on region r ≥ 1):
    u(p) = Σ_r v_r d_r(p)^−power / Σ_r d_r(p)^−power with d_r the straight-line distance to
    region r; a region's own points keep its value."""
    ids = np.arange(1, len(values) + 1)
    d = _distances(points, region, ids)
    w = np.power(np.maximum(d, 1e-12), -power)
    u = (w @ np.asarray(values, float)) / w.sum(axis=1)
    inside = region > 0
    u[inside] = np.asarray(values, float)[region[inside] - 1]
    return u


def euclidean_flow(points: np.ndarray, region: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors straight at the nearest target point (zero on the targets): a
    Euclidean guidance fixture, blind to obstacles on the surface and to the surface itself."""
    target = np.isin(region, targets)
    tpts = points[target]
    _, j = cKDTree(tpts).query(points)
    d = tpts[j] - points
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    flow = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
    flow[target] = 0.0
    return flow


def off_surface_share(flow: np.ndarray, normals: np.ndarray) -> float:
    """Mean |f·n| over points with a flow: how much of the commanded direction leaves the
    tangent plane (0 for a tangent field, 1 for one along the normal)."""
    norm = np.linalg.norm(flow, axis=1)
    moving = norm > 0
    if not moving.any():
        return 0.0
    cos = np.abs(np.einsum("nc,nc->n", flow[moving], normals[moving])) / norm[moving]
    return float(cos.mean())


def surface_slope(gradient, values: np.ndarray, where: np.ndarray) -> np.ndarray:
    """|∇_S u| at the points ``where`` (a :class:`teleop_vf.field.gradient.TangentGradient`): how
    fast a value changes per metre of travel along the surface."""
    return np.linalg.norm(gradient.grad(values), axis=1)[where]
