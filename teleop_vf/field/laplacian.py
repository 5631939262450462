"""The point-cloud Laplace–Beltrami operator: stiffness L and lumped mass M (the tangent-plane
gradient is :mod:`teleop_vf.field.gradient`).

The Laplacian is the cotangent Laplacian of the *local Delaunay triangulation* in each point's
tangent plane, computed through its dual, the local Voronoi cell: for a point i with neighbours
p_j projected to its tangent plane, the cell is the intersection of the half-planes
{x : x·p_j ≤ |p_j|²/2}. A neighbour whose half-plane bounds the cell is a Delaunay neighbour, and
the cotangent weight of edge ij equals (length of the Voronoi edge) / |p_j| (the classical
identity behind the cotan formula, e.g. Meyer et al. 2003, "Discrete differential-geometry
operators"). The cell's area is the lumped mass. Weights are symmetrised, w_ij = (w_ij + w_ji)/2,
as in the point-cloud Laplacian of Sharp & Crane (2020) whose local triangulations do not agree
between neighbours either. All weights are non-negative, so L is an M-matrix-generating graph
Laplacian: the maximum principle holds and M + tL is an M-matrix for every t > 0.

Where the neighbours leave an angular gap wider than π/2 (the scan's open edge, PCL's boundary
criterion) the cell is closed by the line through the point across the gap, the way a mesh's
boundary closes the dual cell of a boundary vertex; this keeps the natural zero-Neumann condition
at the edge of a partial view.

The cell of every point is found at once for the whole cloud: its half-planes are points
q_j = 2 p_j/|p_j|² of the polar dual, and the cell's edges are the vertices of their convex hull.
With the q_j sorted by angle around the origin the hull is found by removing, in vectorised passes,
every vertex that is not convex with respect to its current neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.field.boundary import OPEN_GAP_ANGLE
from teleop_vf.field.neighbors import Neighbors, Search, knn_of, search_index
from teleop_vf.field.sparse import symmetric_laplacian
from teleop_vf.field.tangent import TangentFrames, in_tangent_plane, pseudo_angle, tangent_frames

_SAFETY_DIRECTIONS = 6  # far half-planes that keep every cell bounded, whatever the neighbours
_OPEN_REACH = 2.0  # a cell reaching farther than this (local spacings) lies on the scan's edge
_GAP_CLIP_OFFSET = 0.01  # the clip line across a gap, in local spacings from the point


@dataclass(frozen=True)
class LaplaceBeltrami:
    """Stiffness and lumped mass of the Laplace–Beltrami operator, Δu ≈ −M⁻¹ L u.

    ``L`` is symmetric positive semi-definite with non-positive off-diagonals (``L = D − W``);
    ``mass`` holds the diagonal of M (cell areas). ``open_boundary`` marks the points whose cell
    was closed across the scan's open edge, and ``open_direction`` the unit tangent direction
    toward that edge (zero elsewhere).
    """

    L: sp.csr_matrix
    mass: np.ndarray
    weights: sp.csr_matrix  # W, symmetric, non-negative, zero diagonal
    open_boundary: np.ndarray  # (N,) bool
    open_direction: np.ndarray  # (N, 3)

    def __post_init__(self) -> None:
        freeze_fields(self)

    @property
    def M(self) -> sp.dia_matrix:
        return sp.diags(self.mass)

    def restricted(self, domain: np.ndarray) -> sp.csr_matrix:
        """The stiffness of the subgraph on ``domain`` (bool mask): zero Neumann at its border.

        Couplings to points outside the domain are dropped together with their share of the
        diagonal, so no flux leaves through the border (unlike ``L[domain][:, domain]``, which
        would hold the outside at zero).
        """
        idx = np.flatnonzero(domain)
        w = self.weights[idx][:, idx]
        return (sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w).tocsr()


def laplace_beltrami(
    points: np.ndarray,
    normals: np.ndarray,
    neighbors: Neighbors,
    *,
    tree: Search | None = None,
    first: int | None = None,
    open_edge: np.ndarray | None = None,
    frames: TangentFrames | None = None,
) -> LaplaceBeltrami:
    """The point-cloud Laplace–Beltrami operator from local Voronoi cells (see module docstring).

    A cell is certain once every candidate that could still cut it has been seen: a neighbour
    farther than twice the cell's farthest vertex cannot. Uncertain cells (sparse or irregular
    sampling) are recomputed with more candidates: the ``first`` nearest, then all of
    ``neighbors``, then twice as many again (queried from ``tree``, a grid or kd-tree of the points).

    The cells of points on the scan's open edge (``open_edge``, e.g. from
    :func:`teleop_vf.field.boundary.open_boundary`) are closed across their widest gap, as a mesh's
    boundary closes the dual cell of a boundary vertex; a cell that no candidate bounds in some
    direction is open too. ``frames``: the tangent bases of ``normals``, when already at hand.
    """
    points = readonly_contiguous(points, np.float64)
    n, k = neighbors.index.shape
    frames = tangent_frames(normals) if frames is None else frames
    spacing = np.mean(neighbors.distance[:, : min(6, k)], axis=1)
    spacing = np.where(spacing > 0, spacing, np.max(spacing))
    tree = search_index(points) if tree is None else tree
    clip = np.zeros(n, dtype=bool) if open_edge is None else np.asarray(open_edge, dtype=bool)

    rows = np.arange(n)
    first = k if first is None else max(3, min(first, k))
    nb = neighbors.first(first)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    area = np.zeros(n)
    used = np.full(n, np.nan)
    for attempt in range(3):
        last = attempt == 2 or nb.k >= n - 1
        index = readonly_contiguous(nb.index, np.int64)
        w, a, reach, far, clip_used = _voronoi_cells(
            points,
            frames.e1,
            frames.e2,
            rows,
            index,
            spacing,
            clip[rows],
            last,
            _SAFETY_DIRECTIONS,
            OPEN_GAP_ANGLE,
            _GAP_CLIP_OFFSET,
            _OPEN_REACH,
        )
        certain = ~far & (2.0 * reach <= nb.distance[:, -1])
        done = np.ones(len(rows), dtype=bool) if last else certain
        parts.append(_triplets(rows, index, w, done))
        area[rows[done]] = a[done]
        used[rows[done]] = clip_used[done]
        rows = rows[~done]
        if len(rows) == 0:
            break
        if nb.k < k:
            nb = Neighbors(neighbors.index[rows], neighbors.distance[rows])
        else:
            nb = knn_of(tree, points, rows, 2 * nb.k)
    W, L = symmetric_laplacian(n, *(np.concatenate([p[i] for p in parts]) for i in range(3)))
    is_open = ~np.isnan(used)
    direction = np.zeros((n, 3))
    u = np.where(is_open, used, 0.0)
    direction[is_open] = (np.cos(u)[:, None] * frames.e1 + np.sin(u)[:, None] * frames.e2)[is_open]
    return LaplaceBeltrami(
        L=L, mass=area, weights=W, open_boundary=is_open, open_direction=direction
    )


@numba.njit(cache=True)
def _triplets(rows, index, w, done):  # pragma: no cover - compiled
    """(row, column, weight) of the positive weights of the finished rows."""
    m, k = w.shape
    count = 0
    for i in range(m):
        if done[i]:
            for j in range(k):
                if w[i, j] > 0:
                    count += 1
    r = np.empty(count, np.int64)
    c = np.empty(count, np.int64)
    v = np.empty(count)
    t = 0
    for i in range(m):
        if done[i]:
            for j in range(k):
                if w[i, j] > 0:
                    r[t] = rows[i]
                    c[t] = index[i, j]
                    v[t] = w[i, j]
                    t += 1
    return r, c, v


@numba.njit(cache=True)
def _cell(qx, qy, tag, m, r, w_out, ang, order, px, py, pt, hull, vx, vy):  # pragma: no cover
    """Voronoi cell of the origin bounded by the lines q·v = 1 (polar points q, m of them).

    Writes the cotangent weight (Voronoi edge length / distance) of every real neighbour on the
    cell into ``w_out``; returns (area, farthest vertex distance, whether a far safety line
    bounds the cell). The remaining arguments are scratch buffers of at least m entries.
    """
    for j in range(m):
        a = pseudo_angle(qx[j], qy[j])
        t = j  # insertion sort by angle: m is small
        while t > 0 and ang[t - 1] > a:
            ang[t] = ang[t - 1]
            order[t] = order[t - 1]
            t -= 1
        ang[t] = a
        order[t] = j
    # Of several constraints in the same direction only the nearest line (largest |q|) counts.
    mm = 0
    for t in range(m):
        j = order[t]
        q2 = qx[j] * qx[j] + qy[j] * qy[j]
        if mm > 0:
            b2 = px[mm - 1] * px[mm - 1] + py[mm - 1] * py[mm - 1]
            dot = qx[j] * px[mm - 1] + qy[j] * py[mm - 1]
            cross = qx[j] * py[mm - 1] - qy[j] * px[mm - 1]
            if dot > 0.0 and cross * cross <= 1e-24 * q2 * b2:
                if q2 > b2:
                    px[mm - 1] = qx[j]
                    py[mm - 1] = qy[j]
                    pt[mm - 1] = tag[j]
                continue
        px[mm] = qx[j]
        py[mm] = qy[j]
        pt[mm] = tag[j]
        mm += 1
    m = mm
    # Convex hull of a polygon that is star-shaped around the origin (Graham's scan around an
    # interior point): start at the farthest point, which is on the hull, and drop every vertex
    # that is not convex with respect to its neighbours (it lies inside the triangle of its
    # neighbours and the origin).
    first = 0
    for j in range(1, m):
        if px[j] * px[j] + py[j] * py[j] > px[first] * px[first] + py[first] * py[first]:
            first = j
    top = 0
    for step in range(m + 1):
        j = (first + step) % m
        while top >= 2 and _reflex(px, py, hull[top - 2], hull[top - 1], j):
            top -= 1
        if step < m:
            hull[top] = j
            top += 1
    area = 0.0
    reach = 0.0
    far = False
    for h in range(top):
        j = hull[h]
        b = hull[(h + 1) % top]
        det = px[j] * py[b] - py[j] * px[b]
        vx[h] = (py[b] - py[j]) / det if det != 0.0 else 0.0
        vy[h] = (px[j] - px[b]) / det if det != 0.0 else 0.0
    for h in range(top):
        j = hull[h]
        a = (h - 1) % top
        area += 0.5 * abs(vx[a] * vy[h] - vy[a] * vx[h])
        reach = max(reach, np.sqrt(vx[h] * vx[h] + vy[h] * vy[h]))
        if pt[j] >= 0:
            ex = vx[h] - vx[a]
            ey = vy[h] - vy[a]
            w_out[pt[j]] = np.sqrt(ex * ex + ey * ey) / r[pt[j]]
        elif pt[j] == -2:
            far = True
    return area, reach, far


@numba.njit(cache=True, inline="always")
def _reflex(px, py, a, j, b):  # pragma: no cover - compiled
    """Whether vertex j is not convex between a and b (collinear counts as not convex)."""
    cross = (px[j] - px[a]) * (py[b] - py[j]) - (py[j] - py[a]) * (px[b] - px[j])
    scale = px[j] * px[j] + py[j] * py[j] + px[a] * px[a] + py[a] * py[a]
    return cross <= 1e-12 * scale


@numba.njit(cache=True, parallel=True)
def _voronoi_cells(
    points, e1, e2, rows, index, spacing, clip, last, n_far, gap_angle, clip_offset, open_reach
):  # pragma: no cover - compiled
    """Local Voronoi cells of points[rows] among their neighbours points[index], projected to
    the tangent planes spanned by e1, e2.

    Far safety lines at twice the farthest candidate keep every cell bounded; a cell they bound
    is not determined by its candidates. Rows marked in ``clip`` are on the scan's open edge, and
    so is, on the ``last`` attempt, a cell still bounded by the far lines: such a cell is closed
    across its widest gap, if wider than ``gap_angle`` — by the lines to the two neighbours that
    bound the gap when it exceeds π (a convex edge), else by the line across the gap.

    Returns the cotangent weights (n, k) (zero for neighbours that are not Delaunay neighbours),
    the cell areas (n,), the farthest vertex distance (n,), whether the far lines bound the cell
    (n,), and the tangent angle toward the open edge (n,) (NaN: not on it).
    """
    n, k = index.shape
    weights = np.zeros((n, k))
    area = np.zeros(n)
    reach = np.zeros(n)
    far_out = np.zeros(n, np.bool_)
    used = np.full(n, np.nan)
    cap = k + 2 + n_far
    far_cos = np.empty(n_far)
    far_sin = np.empty(n_far)
    for f in range(n_far):
        far_cos[f] = np.cos(2.0 * np.pi * f / n_far)
        far_sin[f] = np.sin(2.0 * np.pi * f / n_far)
    chunk = 64
    for c in numba.prange((n + chunk - 1) // chunk):
        # Scratch buffers per chunk of rows, not per cell.
        qx = np.empty(cap)
        qy = np.empty(cap)
        tag = np.empty(cap, np.int64)
        r = np.empty(k)
        ang = np.empty(cap)
        order = np.empty(cap, np.int64)
        px = np.empty(cap)
        py = np.empty(cap)
        pt = np.empty(cap, np.int64)
        hull = np.empty(cap, np.int64)
        vx = np.empty(cap)
        vy = np.empty(cap)
        for i in range(c * chunk, min(n, (c + 1) * chunk)):
            p = rows[i]
            m = np.int64(0)  # not the literal 0: _cell would first be compiled for Literal[int]
            s = spacing[p]
            rmax = 0.0
            for j in range(k):
                q = index[i, j]
                x, y = in_tangent_plane(points, e1, e2, p, q)
                r2 = x * x + y * y
                r[j] = np.sqrt(r2)
                if r2 > 1e-12 * s * s:
                    qx[m] = 2.0 * x / r2
                    qy[m] = 2.0 * y / r2
                    tag[m] = j
                    m += 1
                    rmax = max(rmax, r[j])
            n_real = m
            far_radius = max(2.0 * rmax, 3.0 * s)
            for f in range(n_far):
                qx[m] = far_cos[f] / far_radius
                qy[m] = far_sin[f] / far_radius
                tag[m] = -2
                m += 1
            open_cell = clip[i]
            if not open_cell and last and n_real > 0:
                _, rho, far = _cell(
                    qx, qy, tag, m, r, weights[i], ang, order, px, py, pt, hull, vx, vy
                )
                # Unbounded by real points, or reaching far beyond them: the scan's edge.
                open_cell = far or rho > open_reach * s
            if open_cell and n_real > 1:
                for j in range(n_real):
                    a = np.arctan2(qy[j], qx[j])
                    t = j
                    while t > 0 and ang[t - 1] > a:
                        ang[t] = ang[t - 1]
                        t -= 1
                    ang[t] = a
                widest = 0.0
                start = 0.0
                stop = 0.0
                for t in range(n_real):
                    a0 = ang[t]
                    a1 = ang[t + 1] if t + 1 < n_real else ang[0] + 2 * np.pi
                    if a1 - a0 > widest:
                        widest = a1 - a0
                        start = a0
                        stop = a1
                if widest > gap_angle:
                    weights[i, :] = 0.0
                    inv = 1.0 / (clip_offset * s)
                    if widest >= np.pi:
                        # A convex edge: the cell stays inside the wedge of the two edge
                        # neighbours that bound the gap, as a mesh's boundary edges bound a
                        # dual cell.
                        qx[m] = -np.sin(start) * inv
                        qy[m] = np.cos(start) * inv
                        qx[m + 1] = np.sin(stop) * inv
                        qy[m + 1] = -np.cos(stop) * inv
                        tag[m] = -1
                        tag[m + 1] = -1
                        m += 2
                    else:
                        mid = 0.5 * (start + stop)
                        qx[m] = np.cos(mid) * inv
                        qy[m] = np.sin(mid) * inv
                        tag[m] = -1
                        m += 1
                    used[i] = 0.5 * (start + stop)
            a, rho, far = _cell(qx, qy, tag, m, r, weights[i], ang, order, px, py, pt, hull, vx, vy)
            area[i] = a
            reach[i] = rho
            far_out[i] = far
    return weights, area, reach, far_out, used
