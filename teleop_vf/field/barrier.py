"""A barrier on the guidance flow itself: outside an obstacle, within a band around it, the flow
never has a component toward any nearby obstacle point, whatever the noise (:func:`flow_barrier`).

For a free point p with unit normal n and its obstacle points q_j within the band B (the
:data:`BARRIER_POINTS` nearest; those lying mostly along n, across a thin part such as an ear,
are not neighbours along the surface and are skipped), let u_j be the unit tangent direction of
q_j − p, d_j = |q_j − p| and β_j = β₀ (1 − d_j / B). The flow f (unit or zero) becomes the unit
tangent vector f′ nearest to it in angle with

    f′ · u_j ≤ −β_j   for every j.                                   (*)

In the tangent plane each constraint is an arc of directions centred on −u_j of half-width
arccos β_j ≤ π/2; such arcs meet in one arc or not at all. f′ = f when f lies in it, else the
nearer end of the arc. Where the arcs do not meet (p sits in a pocket of the obstacle),
f′ = −Σ w_j u_j / |·| with w_j = 1 − d_j / B, out of the pocket. Zero flow (targets, unreached
points) stays zero. As the flow is tangent, f′ · (q_j − p) = |(q_j − p)_t| f′ · u_j < 0: no
component toward any of them, strictly away within the band.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.field.tangent import tangent_frames

#: Obstacle points per free point the barrier considers.
BARRIER_POINTS = 8
#: The band around obstacles, in spacings h.
BAND_SPACINGS = 3.0
#: The margin β₀ at an obstacle point's own position (the constraint fades to 0 at the band).
MARGIN = 0.5
#: An obstacle point whose offset lies more than this fraction along the normal is across a thin
#: part, not a neighbour along the surface.
ACROSS = 0.7


@dataclass(frozen=True)
class BarrierStats:
    """What :func:`flow_barrier` did: the band (m), the free points within it, the points whose
    flow it turned, and ``pocket`` (N,) the points it pointed out of an obstacle's pocket."""

    band: float
    in_band: int
    turned: int
    pocket: np.ndarray

    def __post_init__(self) -> None:
        freeze_fields(self)


@numba.njit(cache=True, parallel=True)
def _barrier(
    points, normals, e1, e2, flow, rows, near, distance, obstacle_points, band, beta0, across
):  # pragma: no cover
    """The flow with (*) of the module docstring on ``rows``; per row 0 untouched, 1 turned,
    2 pointed out of a pocket."""
    n_rows, m = near.shape
    out = flow.copy()
    status = np.zeros(n_rows, np.int64)
    two_pi = 2.0 * np.pi
    for r in numba.prange(n_rows):
        i = rows[r]
        fx, fy, fz = flow[i, 0], flow[i, 1], flow[i, 2]
        if fx == 0.0 and fy == 0.0 and fz == 0.0:
            continue
        f1 = fx * e1[i, 0] + fy * e1[i, 1] + fz * e1[i, 2]
        f2 = fx * e2[i, 0] + fy * e2[i, 1] + fz * e2[i, 2]
        lo = 0.0
        hi = 0.0
        have = False
        empty = False
        feasible = True
        ax = 0.0
        ay = 0.0
        for j in range(m):
            d = distance[r, j]
            if not d < band:
                break
            q = near[r, j]
            vx = obstacle_points[q, 0] - points[i, 0]
            vy = obstacle_points[q, 1] - points[i, 1]
            vz = obstacle_points[q, 2] - points[i, 2]
            vn = vx * normals[i, 0] + vy * normals[i, 1] + vz * normals[i, 2]
            if abs(vn) > across * d:
                continue
            x = vx * e1[i, 0] + vy * e1[i, 1] + vz * e1[i, 2]
            y = vx * e2[i, 0] + vy * e2[i, 1] + vz * e2[i, 2]
            t = np.sqrt(x * x + y * y)
            if t == 0.0:
                continue
            weight = 1.0 - d / band
            beta = beta0 * weight
            ax += weight * x / t
            ay += weight * y / t
            if (f1 * x + f2 * y) / t > -beta:
                feasible = False
            centre = np.arctan2(-y, -x)
            half = np.arccos(beta)
            if not have:
                lo = centre - half
                hi = centre + half
                have = True
            elif not empty:
                mid = 0.5 * (lo + hi)
                c = centre + two_pi * np.round((mid - centre) / two_pi)
                lo = max(lo, c - half)
                hi = min(hi, c + half)
                if lo > hi:
                    empty = True
        if not have or feasible:
            continue
        if empty:
            an = np.sqrt(ax * ax + ay * ay)
            if an == 0.0:
                continue
            g1 = -ax / an
            g2 = -ay / an
            status[r] = 2
        else:
            th = np.arctan2(f2, f1)
            mid = 0.5 * (lo + hi)
            th = th + two_pi * np.round((mid - th) / two_pi)
            if th < lo:
                th = lo if (lo - th) <= (th + two_pi - hi) else hi
            elif th > hi:
                th = hi if (th - hi) <= (lo + two_pi - th) else lo
            g1 = np.cos(th)
            g2 = np.sin(th)
            status[r] = 1
        for a in range(3):
            out[i, a] = g1 * e1[i, a] + g2 * e2[i, a]
    return out, status


def _obstacle_neighbours(
    points: np.ndarray, obstacle: np.ndarray, rows: np.ndarray, band: float, count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The obstacle points, and for ``rows``: those with one within ``band``, and the indices
    (into the obstacle points) and distances of their ``count`` nearest (inf beyond the band)."""
    from scipy.spatial import cKDTree

    obstacle_points = np.ascontiguousarray(points[obstacle])
    tree = cKDTree(obstacle_points)
    k = min(count, len(obstacle_points))
    d, j = tree.query(points[rows], k=k, distance_upper_bound=band, workers=-1)
    d = d.reshape(len(rows), k)
    j = j.reshape(len(rows), k)
    near = np.isfinite(d[:, 0])
    d = np.ascontiguousarray(d[near])
    j = np.where(np.isfinite(d), j[near], 0).astype(np.int64)
    return obstacle_points, rows[near], j, d


def flow_barrier(
    points: np.ndarray,
    normals: np.ndarray,
    flow: np.ndarray,
    obstacle: np.ndarray,
    free: np.ndarray,
    band: float,
    *,
    margin: float = MARGIN,
    count: int = BARRIER_POINTS,
    across: float = ACROSS,
) -> tuple[np.ndarray, BarrierStats]:
    """The flow with the barrier (*) of the module docstring on the ``free`` points within
    ``band`` (m) of an ``obstacle`` point, and what it did."""
    flow = np.ascontiguousarray(flow, dtype=np.float64)
    pocket = np.zeros(len(points), dtype=bool)
    if not obstacle.any() or not band > 0:
        return flow.copy(), BarrierStats(float(band), 0, 0, pocket)
    obstacle_points, rows, near, distance = _obstacle_neighbours(
        points, obstacle, np.flatnonzero(free), band, count
    )
    frames = tangent_frames(normals)
    f64 = np.float64
    out, status = _barrier(
        readonly_contiguous(points, f64),
        readonly_contiguous(normals, f64),
        readonly_contiguous(frames.e1, f64),
        readonly_contiguous(frames.e2, f64),
        readonly_contiguous(flow, f64),
        readonly_contiguous(rows, np.int64),
        readonly_contiguous(near, np.int64),
        readonly_contiguous(distance, f64),
        readonly_contiguous(obstacle_points, f64),
        float(band),
        float(margin),
        float(across),
    )
    pocket[rows[status == 2]] = True
    return out, BarrierStats(float(band), len(rows), int((status == 1).sum()), pocket)


def flow_toward_obstacles(
    points: np.ndarray,
    normals: np.ndarray,
    flow: np.ndarray,
    obstacle: np.ndarray,
    free: np.ndarray,
    band: float,
    *,
    count: int = BARRIER_POINTS,
    across: float = ACROSS,
) -> np.ndarray:
    """For every pair (free point, one of its ``count`` nearest obstacle points within ``band``
    that is not across a thin part): the flow's component toward the obstacle point, f · v/|v|.
    The barrier makes them all negative; the check of the guarantee."""
    if not obstacle.any() or not free.any():
        return np.zeros(0)
    obstacle_points, rows, near, distance = _obstacle_neighbours(
        points, obstacle, np.flatnonzero(free), band, count
    )
    ok = np.isfinite(distance)
    r = np.repeat(rows, distance.shape[1]).reshape(distance.shape)[ok]
    v = obstacle_points[near[ok]] - points[r]
    dist = np.linalg.norm(v, axis=1)
    keep = np.abs(np.einsum("ij,ij->i", v, normals[r])) <= across * dist
    return np.einsum("ij,ij->i", flow[r], v)[keep] / dist[keep]
