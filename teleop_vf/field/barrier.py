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
nearer end of the arc. Where the arcs do not meet (a narrow passage between obstacle points on
either side) the margin is halved, quartered, then 0: with β = 0 the arcs are half-circles,
which still meet along a passage. Where even those do not meet (p sits in a pocket of the
obstacle) f′ is the direction whose largest component toward the q_j, weighted by
w_j = 1 − d_j / B, is the least, and the point is marked. Zero flow (targets, unreached points) stays zero. As f′ is tangent,
f′ · (q_j − p) = |(q_j − p)_t| f′ · u_j ≤ 0 outside pockets: no component toward any of them,
strictly away with the full margin unless in a passage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.field.tangent import tangent_frames

#: Obstacle points per free point the barrier considers (its nearest): more would forbid moving
#: along an obstacle's edge and into a passage, as points ahead along it would count too.
BARRIER_POINTS = 2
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
    flow it turned, those of them where only a smaller margin was possible (narrow passages),
    and ``pocket`` (N,) the points where no direction meets every constraint."""

    band: float
    in_band: int
    turned: int
    relaxed: int
    pocket: np.ndarray

    def __post_init__(self) -> None:
        freeze_fields(self)


@numba.njit(cache=True)
def _arc(centre, weight, count, margin):  # pragma: no cover - compiled
    """The intersection [lo, hi] of the arcs of (*) with β_j = margin·weight_j (empty: lo > hi)."""
    lo = -1e300
    hi = 1e300
    two_pi = 2.0 * np.pi
    for j in range(count):
        half = np.arccos(margin * weight[j])
        c = centre[j]
        if j > 0:
            c += two_pi * np.round((0.5 * (lo + hi) - c) / two_pi)
            lo = max(lo, c - half)
            hi = min(hi, c + half)
        else:
            lo = c - half
            hi = c + half
        if lo > hi:
            break
    return lo, hi


@numba.njit(cache=True, parallel=True)
def _barrier(
    points, normals, e1, e2, flow, rows, near, distance, obstacle_points, band, beta0, across
):  # pragma: no cover - compiled
    """The flow with (*) of the module docstring on ``rows``; per row 0 untouched, 1 turned,
    2 turned with a smaller margin (a passage), 3 a pocket."""
    n_rows, m = near.shape
    out = flow.copy()
    status = np.zeros(n_rows, np.int64)
    two_pi = 2.0 * np.pi
    scan = 180
    for r in numba.prange(n_rows):
        i = rows[r]
        fx, fy, fz = flow[i, 0], flow[i, 1], flow[i, 2]
        if fx == 0.0 and fy == 0.0 and fz == 0.0:
            continue
        f1 = fx * e1[i, 0] + fy * e1[i, 1] + fz * e1[i, 2]
        f2 = fx * e2[i, 0] + fy * e2[i, 1] + fz * e2[i, 2]
        ux = np.empty(m)
        uy = np.empty(m)
        centre = np.empty(m)
        weight = np.empty(m)
        count = 0
        feasible = True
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
            ux[count] = x / t
            uy[count] = y / t
            centre[count] = np.arctan2(-y, -x)
            weight[count] = 1.0 - d / band
            if f1 * ux[count] + f2 * uy[count] > -beta0 * weight[count]:
                feasible = False
            count += 1
        if count == 0 or feasible:
            continue
        g1 = 0.0
        g2 = 0.0
        for level in range(4):  # the margin β₀, then β₀/2, β₀/4 and 0 (a passage)
            margin = 0.0 if level == 3 else beta0 / 2.0**level
            lo, hi = _arc(centre, weight, count, margin)
            if lo <= hi:
                th = np.arctan2(f2, f1)
                th += two_pi * np.round((0.5 * (lo + hi) - th) / two_pi)
                if th < lo:
                    th = lo if (lo - th) <= (th + two_pi - hi) else hi
                elif th > hi:
                    th = hi if (th - hi) <= (lo + two_pi - th) else lo
                g1 = np.cos(th)
                g2 = np.sin(th)
                status[r] = 1 if level == 0 else 2
                break
        if status[r] == 0:
            # A pocket: the direction whose largest weighted component toward the obstacle
            # points is the least (ties to the one nearest the flow).
            best = -1e300
            for a in range(scan):
                c = np.cos(two_pi * a / scan)
                s = np.sin(two_pi * a / scan)
                worst = 1e300
                for j in range(count):
                    worst = min(worst, -(c * ux[j] + s * uy[j]) * weight[j])
                score = worst + 1e-6 * (c * f1 + s * f2)
                if score > best:
                    best = score
                    g1 = c
                    g2 = s
            status[r] = 3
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
        return flow.copy(), BarrierStats(float(band), 0, 0, 0, pocket)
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
    pocket[rows[status == 3]] = True
    turned = int(((status == 1) | (status == 2)).sum())
    return out, BarrierStats(float(band), len(rows), turned, int((status == 2).sum()), pocket)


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
