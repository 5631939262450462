"""Query a computed field at any 3-D point near the surface: the nearest surface point, normal,
region, values, gradient and flow, interpolated between the nearest cloud points.

A controller asks one point per control step, so single queries go through a uniform grid and a
compiled search (a few microseconds, where a kd-tree costs more than that in call overhead
alone); batches go through the kd-tree on all cores.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from teleop_vf.arrays import readonly_copy, set_state_readonly
from teleop_vf.field.grid import UniformGrid

if TYPE_CHECKING:
    from teleop_vf.field.pipeline import FieldResult

#: Neighbours interpolated per query.
QUERY_NEIGHBORS = 4


@dataclass(frozen=True)
class SurfaceSample:
    """The field at one query point. ``point`` is the query projected onto the local surface
    (the tangent plane of the interpolated normal through the nearest cloud point); ``distance``
    is the query's distance to the nearest cloud point."""

    index: int
    point: np.ndarray
    normal: np.ndarray
    region: int
    value: float
    gradient: np.ndarray
    flow: np.ndarray
    distance: float


def query_grid(points: np.ndarray, spacing: float) -> UniformGrid:
    """The grid a single-point search uses: cells of at least 2·``spacing`` (so the nearest
    points of a query near the surface lie within one cell of its own), enlarged until there
    are at most 16 cells per point."""
    lo = points.min(axis=0)
    extent = np.maximum(points.max(axis=0) - lo, 1e-12)
    cell = max(2.0 * spacing, float(np.prod(extent) / (8.0 * len(points))) ** (1.0 / 3.0))
    dims = np.maximum(1, np.ceil(extent / cell).astype(np.int64) + 1)
    while np.prod(dims) > 16 * len(points) + 1024:
        cell *= 1.5
        dims = np.maximum(1, np.ceil(extent / cell).astype(np.int64) + 1)
    return UniformGrid.build(points, cell, dims)


@numba.njit(cache=True)
def grid_knn(x, points, origin, cell, dims, order, start, k, idx, d2):  # pragma: no cover
    """The k nearest points within one cell of x's grid cell; returns False when the result may
    not be exact (fewer than k found, or the k-th farther than one cell)."""
    for j in range(k):
        idx[j] = -1
        d2[j] = np.inf
    c = np.empty(3, np.int64)
    for a in range(3):
        v = int((x[a] - origin[a]) / cell)
        c[a] = min(max(v, 0), dims[a] - 1)
    for i in range(max(c[0] - 1, 0), min(c[0] + 2, dims[0])):
        for j in range(max(c[1] - 1, 0), min(c[1] + 2, dims[1])):
            for m in range(max(c[2] - 1, 0), min(c[2] + 2, dims[2])):
                lin = (i * dims[1] + j) * dims[2] + m
                for s in range(start[lin], start[lin + 1]):
                    p = order[s]
                    dx = points[p, 0] - x[0]
                    dy = points[p, 1] - x[1]
                    dz = points[p, 2] - x[2]
                    dd = dx * dx + dy * dy + dz * dz
                    if dd < d2[k - 1]:
                        q = k - 1
                        while q > 0 and d2[q - 1] > dd:
                            d2[q] = d2[q - 1]
                            idx[q] = idx[q - 1]
                            q -= 1
                        d2[q] = dd
                        idx[q] = p
    return idx[k - 1] >= 0 and d2[k - 1] <= cell * cell


@numba.njit(cache=True)
def interpolate_neighbors(
    x, idx, d2, points, normals, value, gradient, flow, spacing, out
):  # pragma: no cover
    """Inverse-square-distance interpolation (regularised at 0.1·h) of the neighbours ``idx``
    into ``out``: projected point (3), normal (3), value, gradient (3), unit flow (3), distance."""
    k = len(idx)
    eps = (0.1 * spacing) ** 2
    wsum = 0.0
    for j in range(k):
        wsum += 1.0 / (d2[j] + eps)
    for a in range(16):
        out[a] = 0.0
    for j in range(k):
        w = 1.0 / (d2[j] + eps) / wsum
        p = idx[j]
        for a in range(3):
            out[3 + a] += w * normals[p, a]
            out[7 + a] += w * gradient[p, a]
            out[10 + a] += w * flow[p, a]
        out[6] += w * value[p]
    nn = np.sqrt(out[3] ** 2 + out[4] ** 2 + out[5] ** 2)
    fn = np.sqrt(out[10] ** 2 + out[11] ** 2 + out[12] ** 2)
    for a in range(3):
        out[3 + a] /= nn
        out[10 + a] = out[10 + a] / fn if fn > 1e-12 else 0.0
    p0 = idx[0]
    rn = 0.0
    for a in range(3):
        rn += (x[a] - points[p0, a]) * out[3 + a]
    for a in range(3):
        out[a] = x[a] - rn * out[3 + a]
    out[13] = np.sqrt(d2[0])


def _weights(d2: np.ndarray, spacing: float) -> np.ndarray:
    """Inverse-square-distance weights, regularised at 0.1·h so a query on a point is finite."""
    w = 1.0 / (d2 + (0.1 * spacing) ** 2)
    return w / w.sum(axis=-1, keepdims=True)


class FieldQuery:
    """A computed field, queryable at any 3-D point near the surface. Immutable after
    construction (every array is read-only), so it can be shared across threads."""

    def __init__(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        region: np.ndarray,
        value: np.ndarray,
        gradient: np.ndarray,
        spacing: float,
        flow: np.ndarray | None = None,
    ) -> None:
        self.points = readonly_copy(points, np.float64)
        self.normals = readonly_copy(normals, np.float64)
        self.region = readonly_copy(region, np.int64)
        self.value = readonly_copy(value, np.float64)
        self.gradient = readonly_copy(gradient, np.float64)
        self.flow = readonly_copy(np.zeros_like(self.points) if flow is None else flow, np.float64)
        self.spacing = float(spacing)
        from scipy.spatial import cKDTree  # (imported where used: its import is dear)

        self._tree = cKDTree(self.points)
        self._grid = query_grid(self.points, self.spacing)

    def __setstate__(self, state: dict) -> None:
        set_state_readonly(self, state)

    @classmethod
    def from_result(cls, result: FieldResult) -> FieldQuery:
        """The query of a :class:`teleop_vf.field.pipeline.FieldResult`."""
        return cls(
            result.surface.points,
            result.surface.normals,
            result.segmentation.region,
            result.value,
            result.gradient,
            result.surface.spacing,
            result.flow,
        )

    @property
    def grid(self) -> UniformGrid:
        """The uniform grid of the single-point searches (:func:`query_grid`)."""
        return self._grid

    def neighbors(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The :data:`QUERY_NEIGHBORS` nearest cloud points of x (float64, shape 3, finite) and
        their squared distances, nearest first."""
        g = self._grid
        # Buffers per call keep concurrent callers independent.
        idx = np.empty(QUERY_NEIGHBORS, np.int64)
        d2 = np.empty(QUERY_NEIGHBORS)
        if grid_knn(
            x, self.points, g.origin, g.cell, g.dims, g.order, g.start, QUERY_NEIGHBORS, idx, d2
        ):
            return idx, d2
        d, i = self._tree.query(x, k=QUERY_NEIGHBORS)
        return np.asarray(i, np.int64), np.asarray(d) ** 2

    def nearest_index(self, x: np.ndarray) -> int:
        """The index of the cloud point nearest to x (finite)."""
        x = np.array(x, dtype=np.float64).reshape(3)
        return int(self.neighbors(x)[0][0])

    def at(self, x: np.ndarray) -> SurfaceSample:
        """The field at one point (a controller's per-step query)."""
        x = np.array(x, dtype=np.float64).reshape(3)  # a copy: one type for the kernels
        if not np.isfinite(x).all():
            raise ValueError("query point must be finite")
        idx, d2 = self.neighbors(x)
        out = np.empty(16)
        interpolate_neighbors(
            x,
            idx,
            d2,
            self.points,
            self.normals,
            self.value,
            self.gradient,
            self.flow,
            self.spacing,
            out,
        )
        return SurfaceSample(
            index=int(idx[0]),
            point=out[0:3],
            normal=out[3:6],
            region=int(self.region[idx[0]]),
            value=float(out[6]),
            gradient=out[7:10],
            flow=out[10:13],
            distance=float(out[13]),
        )

    def many(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        """The field at many points at once: arrays keyed like :class:`SurfaceSample`'s fields."""
        xs = np.asarray(xs, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(xs)):
            raise ValueError("query points must be finite")
        d, idx = self._tree.query(xs, k=QUERY_NEIGHBORS, workers=-1)
        w = _weights(d**2, self.spacing)
        n = np.einsum("qk,qkc->qc", w, self.normals[idx])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        f = np.einsum("qk,qkc->qc", w, self.flow[idx])
        fn = np.linalg.norm(f, axis=1, keepdims=True)
        r = xs - self.points[idx[:, 0]]
        return {
            "index": idx[:, 0],
            "point": xs - np.einsum("qc,qc->q", r, n)[:, None] * n,
            "normal": n,
            "region": self.region[idx[:, 0]],
            "value": np.einsum("qk,qk->q", w, self.value[idx]),
            "gradient": np.einsum("qk,qkc->qc", w, self.gradient[idx]),
            "flow": np.divide(f, fn, out=np.zeros_like(f), where=fn > 1e-12),
            "distance": d[:, 0],
        }
