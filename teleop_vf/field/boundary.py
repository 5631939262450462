"""The scan's open boundary: points where the surface the camera saw ends (PCL's boundary
criterion: an angular gap wider than π/2 between consecutive neighbours in the tangent plane),
with the outward tangent direction toward the gap there (:func:`open_boundary`)."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.field.neighbors import Neighbors, Search, knn_of
from teleop_vf.field.tangent import TangentFrames, in_tangent_plane, pseudo_angle, tangent_frames

#: A gap between consecutive neighbours (by angle in the tangent plane) wider than this marks the
#: scan's open boundary (PCL BoundaryEstimation's default criterion).
OPEN_GAP_ANGLE = 0.5 * np.pi


@dataclass(frozen=True)
class OpenBoundary:
    """The scan's open boundary and, there, the outward tangent direction (toward the gap)."""

    mask: np.ndarray  # (N,) bool
    outward: np.ndarray  # (N, 3), zero where not on the boundary

    def __post_init__(self) -> None:
        freeze_fields(self)


def open_boundary(
    points: np.ndarray,
    normals: np.ndarray,
    neighbors: Neighbors,
    max_gap: float = OPEN_GAP_ANGLE,
    *,
    tree: Search | None = None,
    confirm_neighbors: int = 48,
    frames: TangentFrames | None = None,
) -> OpenBoundary:
    """PCL's BoundaryEstimation criterion: a point is on the boundary when the neighbours
    projected to its tangent plane leave an angular gap wider than ``max_gap``.

    The wrap-around gap counts, the point is never its own neighbour, and the tangent basis is
    well defined on exactly planar clouds. On irregular (random) samples a few neighbours leave
    such gaps by chance (one point in five with 16), so points flagged with the given neighbours
    are checked again with ``confirm_neighbors`` from ``tree`` (when given); grid-like
    depth-camera clouds rarely need it. The check doubles the neighbours on the way (16, 32,
    48): more neighbours only split gaps, so a point cleared with fewer is cleared with all, and
    only the few still flagged are asked for the full count. ``frames``: the tangent bases of
    ``normals``, when already at hand.
    """
    points = readonly_contiguous(points, np.float64)
    frames = tangent_frames(normals) if frames is None else frames
    rows = np.arange(len(points))
    mask, outward = _widest_gap(points, frames, rows, neighbors, max_gap)
    k = neighbors.k
    while tree is not None and k < confirm_neighbors and mask[rows].any():
        rows = rows[mask[rows]]
        k = min(2 * k, confirm_neighbors)
        m2, o2 = _widest_gap(points, frames, rows, knn_of(tree, points, rows, k), max_gap)
        mask[rows] = m2
        outward[rows] = o2
    return OpenBoundary(mask=mask, outward=outward)


def _widest_gap(
    points: np.ndarray,
    frames: TangentFrames,
    rows: np.ndarray,
    neighbors: Neighbors,
    max_gap: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Whether the widest angular gap of each of ``rows`` exceeds ``max_gap``, and its outward
    direction (zero where not)."""
    return _gap_kernel(
        points,
        frames.e1,
        frames.e2,
        np.ascontiguousarray(rows, dtype=np.int64),
        readonly_contiguous(neighbors.index, np.int64),
        float(max_gap),
    )


@numba.njit(cache=True, parallel=True)
def _gap_kernel(points, e1, e2, rows, index, max_gap):  # pragma: no cover - compiled
    """Per row: the neighbours' angles in the tangent plane (e1, e2), sorted, the widest gap
    between consecutive ones (wrap-around included; the first on ties) and its bisector.

    A row is first screened without arctangents: directions sorted by a pseudo-angle, a gap
    wider than ``max_gap`` (< π) shows as consecutive directions with cos(gap) < cos(max_gap),
    or turning clockwise (gap > π). Only rows that pass (with a margin for rounding) get the
    exact angles.
    """
    m, k = index.shape
    mask = np.zeros(m, np.bool_)
    out = np.zeros((m, 3))
    screen = k >= 2 and max_gap < np.pi
    limit = np.cos(max_gap) + 1e-9
    chunk = 64
    for c in numba.prange((m + chunk - 1) // chunk):
        x = np.empty(k)
        y = np.empty(k)
        key = np.empty(k)
        ang = np.empty(k)
        for q in range(c * chunk, min(m, (c + 1) * chunk)):
            i = rows[q]
            degenerate = False
            for j in range(k):
                p = index[q, j]
                xj, yj = in_tangent_plane(points, e1, e2, i, p)
                degenerate |= xj == 0.0 and yj == 0.0
                a = pseudo_angle(xj, yj)
                s = j  # insertion sort: k is small
                while s > 0 and key[s - 1] > a:
                    key[s] = key[s - 1]
                    x[s] = x[s - 1]
                    y[s] = y[s - 1]
                    s -= 1
                key[s] = a
                x[s] = xj
                y[s] = yj
            if screen and not degenerate:
                wide = False
                for j in range(k):
                    b = j + 1 if j + 1 < k else 0
                    cross = x[j] * y[b] - y[j] * x[b]
                    dot = x[j] * x[b] + y[j] * y[b]
                    norm = np.sqrt((x[j] * x[j] + y[j] * y[j]) * (x[b] * x[b] + y[b] * y[b]))
                    if cross < 0.0 or dot < limit * norm:
                        wide = True
                        break
                if not wide:
                    continue
            for j in range(k):
                a = np.arctan2(y[j], x[j])
                s = j
                while s > 0 and ang[s - 1] > a:
                    ang[s] = ang[s - 1]
                    s -= 1
                ang[s] = a
            # The first widest gap in the order (gaps after ang[0], …, ang[k-2], then the wrap).
            widest = -1.0
            at = 0.0
            for j in range(k):
                g = ang[j + 1] - ang[j] if j + 1 < k else 2.0 * np.pi - (ang[k - 1] - ang[0])
                if g > widest:
                    widest = g
                    at = ang[j]
            if widest > max_gap:
                mask[q] = True
                mid = at + 0.5 * widest
                cm = np.cos(mid)
                sm = np.sin(mid)
                for a3 in range(3):
                    out[q, a3] = cm * e1[i, a3] + sm * e2[i, a3]
    return mask, out
