"""A barrier on the guidance flow itself: outside an obstacle, within a band around it, the flow
never heads into an obstacle, whatever the noise (:func:`flow_barrier`).

For a free point p with unit normal n and every obstacle point q within the band B (those lying
mostly along n, across a thin part such as an ear, are not neighbours along the surface and are
skipped), let q_t be q's offset from p in the tangent plane, t = |q_t| and u = q_t / t. The
flow f (unit or zero) becomes the unit tangent vector f′ nearest to it in angle whose straight
run of length L = B − ρ keeps the clearance ρ from every such q:

    dist(q_t, {s f′ : 0 ≤ s ≤ L}) ≥ ρ   where t > ρ,      f′ · u ≤ 0   where t ≤ ρ.      (*)

Each q forbids the open arc of directions around u of half-width asin(ρ / t) (ρ < t ≤
√(L² + ρ²): the run's nearest point to q is inside it), arccos((L² + t² − ρ²) / (2 L t))
(beyond: it is the run's end) or π/2 (t ≤ ρ: no component toward it). f′ = f when f lies outside every arc, else the end of an arc
nearest to f that lies outside all the others. Where every direction is forbidden (p in a pocket
of the obstacle, or between obstacle points less than 2ρ apart) f′ is the direction whose
largest component toward the q, weighted by w = 1 − d / B with d = |q − p|, is the least, and
the point is marked. Zero flow (targets, unreached points) stays zero.

A clear run rather than "no component toward the nearest obstacle points": entering a passage
narrower than 2B means coming nearer the obstacle on both sides, which that rule forbids; (*)
lets the flow approach an obstacle only at a slant that stays clear for L, ever flatter as it
comes nearer, and never closer than ρ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.field.tangent import tangent_frames

#: The band around obstacles, in spacings h.
BAND_SPACINGS = 3.0
#: The clearance ρ the flow's straight run keeps from obstacle points, in spacings h: beyond
#: the obstacle's border, which lies about h/2 past its outermost points.
CLEARANCE_SPACINGS = 0.75
#: An obstacle point whose offset lies more than this fraction along the normal is across a thin
#: part, not a neighbour along the surface.
ACROSS = 0.7
#: Obstacle points first looked up per free point (more where all of them lie in the band).
FIRST_LOOKUP = 32


@dataclass(frozen=True)
class BarrierStats:
    """What :func:`flow_barrier` did: the band and the clearance (m), the free points within the
    band, the points whose flow it turned, and ``pocket`` (N,) the points where no direction
    meets every constraint."""

    band: float
    clearance: float
    in_band: int
    turned: int
    pocket: np.ndarray

    def __post_init__(self) -> None:
        freeze_fields(self)


@numba.njit(cache=True)
def _forbidden(t, run, clearance):  # pragma: no cover - compiled
    """The half-width of the arc of directions an obstacle point at tangent distance ``t``
    forbids (0: none), from (*) of the module docstring."""
    if t <= clearance:
        return 0.5 * np.pi
    if t * t <= run * run + clearance * clearance:  # nearest the run inside it
        return np.arcsin(clearance / t)
    if t < run + clearance:  # nearest the run's end
        c = (run * run + t * t - clearance * clearance) / (2.0 * run * t)
        return np.arccos(min(1.0, c))
    return 0.0


@numba.njit(cache=True)
def _outside(theta, centre, half, count):  # pragma: no cover - compiled
    """Whether direction ``theta`` lies outside every open arc (centre ± half)."""
    two_pi = 2.0 * np.pi
    for j in range(count):
        a = theta - centre[j]
        a -= two_pi * np.round(a / two_pi)
        if abs(a) < half[j]:
            return False
    return True


@numba.njit(cache=True, parallel=True)
def _barrier(
    points, normals, e1, e2, flow, rows, near, distance, obstacle_points, band, clearance, across
):  # pragma: no cover - compiled
    """The flow with (*) of the module docstring on ``rows``; per row 0 untouched, 1 turned,
    3 a pocket."""
    n_rows, m = near.shape
    out = flow.copy()
    status = np.zeros(n_rows, np.int64)
    two_pi = 2.0 * np.pi
    run = band - clearance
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
        half = np.empty(m)
        weight = np.empty(m)
        count = 0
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
            w = _forbidden(t, run, clearance)
            if t == 0.0 or w == 0.0:
                continue
            ux[count] = x / t
            uy[count] = y / t
            centre[count] = np.arctan2(y, x)
            half[count] = w
            weight[count] = 1.0 - d / band
            count += 1
        th = np.arctan2(f2, f1)
        if _outside(th, centre, half, count):
            continue
        best = np.inf
        g = 0.0
        for k in range(2 * count):  # the arcs' ends, just outside them
            j = k // 2
            side = 1.0 if k % 2 == 0 else -1.0
            cand = centre[j] + side * (half[j] * (1.0 + 1e-12) + 1e-12)
            if _outside(cand, centre, half, count):
                dth = cand - th
                dth -= two_pi * np.round(dth / two_pi)
                if abs(dth) < best:
                    best = abs(dth)
                    g = cand
        if best < np.inf:
            g1 = np.cos(g)
            g2 = np.sin(g)
            status[r] = 1
        else:
            # A pocket: the direction whose largest weighted component toward the obstacle
            # points is the least (ties to the one nearest the flow).
            top = -np.inf
            g1 = 0.0
            g2 = 0.0
            for a in range(scan):
                c = np.cos(two_pi * a / scan)
                s = np.sin(two_pi * a / scan)
                worst = np.inf
                for j in range(count):
                    worst = min(worst, -(c * ux[j] + s * uy[j]) * weight[j])
                score = worst + 1e-6 * (c * f1 + s * f2)
                if score > top:
                    top = score
                    g1 = c
                    g2 = s
            status[r] = 3
        for a in range(3):
            out[i, a] = g1 * e1[i, a] + g2 * e2[i, a]
    return out, status


def _obstacle_neighbours(
    points: np.ndarray, obstacle: np.ndarray, rows: np.ndarray, band: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The obstacle points, and for ``rows``: those with one within ``band``, and the indices
    (into the obstacle points) and distances of every obstacle point within ``band``, nearest
    first (padded with index 0 at distance inf)."""
    from scipy.spatial import cKDTree

    obstacle_points = np.ascontiguousarray(points[obstacle])
    tree = cKDTree(obstacle_points)
    n = len(obstacle_points)
    d1, _ = tree.query(points[rows], k=1, distance_upper_bound=band, workers=-1)
    rows = rows[np.isfinite(d1)]
    k = min(FIRST_LOOKUP, n)
    d, j = tree.query(points[rows], k=k, distance_upper_bound=band, workers=-1)
    d = d.reshape(len(rows), k)
    j = j.reshape(len(rows), k)
    while k < n:  # rows whose every neighbour found lies in the band may have more
        full = np.flatnonzero(np.isfinite(d[:, -1]))
        if not len(full):
            break
        k = min(2 * k, n)
        d2, j2 = tree.query(points[rows[full]], k=k, distance_upper_bound=band, workers=-1)
        d = np.hstack([d, np.full((len(d), k - d.shape[1]), np.inf)])
        j = np.hstack([j, np.full((len(j), k - j.shape[1]), n)])
        d[full], j[full] = d2.reshape(len(full), k), j2.reshape(len(full), k)
    j = np.where(np.isfinite(d), j, 0).astype(np.int64)
    return obstacle_points, rows, j, np.ascontiguousarray(d)


def flow_barrier(
    points: np.ndarray,
    normals: np.ndarray,
    flow: np.ndarray,
    obstacle: np.ndarray,
    free: np.ndarray,
    band: float,
    *,
    clearance: float | None = None,
    across: float = ACROSS,
) -> tuple[np.ndarray, BarrierStats]:
    """The flow with the barrier (*) of the module docstring on the ``free`` points within
    ``band`` (m) of an ``obstacle`` point, with the clearance ρ (m; by default the band's
    :data:`CLEARANCE_SPACINGS` / :data:`BAND_SPACINGS`), and what it did."""
    flow = np.ascontiguousarray(flow, dtype=np.float64)
    if clearance is None:
        clearance = band * CLEARANCE_SPACINGS / BAND_SPACINGS
    pocket = np.zeros(len(points), dtype=bool)
    if not obstacle.any() or not band > 0:
        return flow.copy(), BarrierStats(float(band), float(clearance), 0, 0, pocket)
    if not 0 < clearance < band:
        raise ValueError(f"the clearance {clearance} must lie within the band (0, {band})")
    obstacle_points, rows, near, distance = _obstacle_neighbours(
        points, obstacle, np.flatnonzero(free), band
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
        float(clearance),
        float(across),
    )
    pocket[rows[status == 3]] = True
    stats = BarrierStats(float(band), float(clearance), len(rows), int((status == 1).sum()), pocket)
    return out, stats


def clearance_shortfall(
    points: np.ndarray,
    normals: np.ndarray,
    flow: np.ndarray,
    obstacle: np.ndarray,
    free: np.ndarray,
    band: float,
    clearance: float,
    *,
    across: float = ACROSS,
) -> np.ndarray:
    """The check of the guarantee (*), computed directly from the geometry: for every pair (free
    point p, obstacle point q within ``band`` not across a thin part), with q_t the tangent
    offset, t = |q_t| and f p's flow, ρ − dist(q_t, {s f : 0 ≤ s ≤ B − ρ}) where t > ρ and
    f · q_t where t ≤ ρ (m). The barrier makes them all ≤ 0 outside pockets."""
    if not obstacle.any() or not free.any():
        return np.zeros(0)
    obstacle_points, rows, near, distance = _obstacle_neighbours(
        points, obstacle, np.flatnonzero(free), band
    )
    ok = np.isfinite(distance)
    r = np.repeat(rows, distance.shape[1]).reshape(distance.shape)[ok]
    v = obstacle_points[near[ok]] - points[r]
    n = normals[r]
    dist = np.linalg.norm(v, axis=1)
    keep = np.abs(np.einsum("ij,ij->i", v, n)) <= across * dist
    v, n, f = v[keep], n[keep], flow[r[keep]]
    q = v - np.einsum("ij,ij->i", v, n)[:, None] * n
    t = np.linalg.norm(q, axis=1)
    run = band - clearance
    s = np.clip(np.einsum("ij,ij->i", q, f), 0.0, run)  # the run's point nearest q (|f| = 1)
    gap = np.linalg.norm(q - s[:, None] * f, axis=1)
    return np.where(t > clearance, clearance - gap, np.einsum("ij,ij->i", f, q))
