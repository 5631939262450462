"""Oriented unit normals of a cloud (:func:`estimate_normals`): PCA of each point's neighbours
(a 3 × 3 Jacobi per point), turned toward the camera when its position is known, else oriented
by sign propagation along a minimum spanning tree of the kNN graph (Hoppe et al. 1992)."""

from __future__ import annotations

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous
from teleop_vf.field.cloud import CloudError
from teleop_vf.field.neighbors import Neighbors

#: Neighbours whose edges the orientation's spanning tree may use.
ORIENT_NEIGHBORS = 8


def _pca_normals(points: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Unit normals: smallest-eigenvalue eigenvector of each point's neighbourhood covariance."""
    return _pca_kernel(
        readonly_contiguous(points, np.float64), readonly_contiguous(index, np.int64)
    )


@numba.njit(cache=True)
def _jacobi_smallest(a: np.ndarray, v: np.ndarray) -> int:  # pragma: no cover - compiled
    """Cyclic Jacobi rotations on the symmetric 3×3 ``a`` (overwritten by its eigenvalues on
    the diagonal) accumulating the eigenvectors in ``v``; returns the column of the smallest
    eigenvalue (Golub & Van Loan, "Matrix Computations", §8.5)."""
    for r in range(3):
        for c in range(3):
            v[r, c] = 1.0 if r == c else 0.0
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        scale = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-36 * scale or off == 0.0:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            if abs(theta) > 1e150:
                t = 0.5 / theta
            else:
                t = np.sign(theta) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta == 0.0:
                    t = 1.0
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # columns p, q of a·P
                akp = a[k, p]
                akq = a[k, q]
                a[k, p] = c * akp - s * akq
                a[k, q] = s * akp + c * akq
            for k in range(3):  # rows p, q of Pᵀ·a
                apk = a[p, k]
                aqk = a[q, k]
                a[p, k] = c * apk - s * aqk
                a[q, k] = s * apk + c * aqk
            a[p, q] = 0.0
            a[q, p] = 0.0
            for k in range(3):
                vkp = v[k, p]
                vkq = v[k, q]
                v[k, p] = c * vkp - s * vkq
                v[k, q] = s * vkp + c * vkq
    best = 0
    for r in range(1, 3):
        if a[r, r] < a[best, best]:
            best = r
    return best


@numba.njit(cache=True, parallel=True)
def _pca_kernel(points: np.ndarray, index: np.ndarray) -> np.ndarray:  # pragma: no cover
    """Per point, the covariance of the point and its neighbours and its smallest eigenvector
    (PCA normals, Hoppe et al. 1992), in chunks with their own 3×3 scratch matrices."""
    n, k = index.shape
    normals = np.empty((n, 3))
    chunk = 256
    for start in numba.prange((n + chunk - 1) // chunk):
        a = np.empty((3, 3))
        v = np.empty((3, 3))
        for i in range(start * chunk, min(n, (start + 1) * chunk)):
            mx = points[i, 0]
            my = points[i, 1]
            mz = points[i, 2]
            for j in range(k):
                q = index[i, j]
                mx += points[q, 0]
                my += points[q, 1]
                mz += points[q, 2]
            mx /= k + 1
            my /= k + 1
            mz /= k + 1
            for r in range(3):
                for c in range(3):
                    a[r, c] = 0.0
            for j in range(-1, k):
                q = i if j < 0 else index[i, j]
                dx = points[q, 0] - mx
                dy = points[q, 1] - my
                dz = points[q, 2] - mz
                a[0, 0] += dx * dx
                a[0, 1] += dx * dy
                a[0, 2] += dx * dz
                a[1, 1] += dy * dy
                a[1, 2] += dy * dz
                a[2, 2] += dz * dz
            a[1, 0] = a[0, 1]
            a[2, 0] = a[0, 2]
            a[2, 1] = a[1, 2]
            best = _jacobi_smallest(a, v)
            norm = np.sqrt(v[0, best] ** 2 + v[1, best] ** 2 + v[2, best] ** 2)
            for c in range(3):
                normals[i, c] = v[c, best] / norm
    return normals


def _orient_by_propagation(
    points: np.ndarray, normals: np.ndarray, neighbors: Neighbors
) -> np.ndarray:
    """Signs propagated along the minimum spanning forest of the symmetric kNN graph, by
    Kruskal's algorithm with a parity union-find (each node keeps whether it is flipped relative
    to its set's root, so no tree is walked afterwards); then one global sign per component."""
    points = readonly_contiguous(points, np.float64)
    normals = readonly_contiguous(normals, np.float64)
    index = readonly_contiguous(neighbors.index, np.int64)
    weight, flip = _edge_weights(points, normals, index)
    sign, component, count = _kruskal_signs(index, flip, _bucket_order(weight.ravel(), 1 << 16))
    normals = normals * sign[:, None]
    # Per component, the global sign that makes most normals point away from its centroid.
    sizes = np.bincount(component, minlength=count).astype(np.float64)
    centroid = (
        np.column_stack(
            [np.bincount(component, weights=points[:, i], minlength=count) for i in range(3)]
        )
        / sizes[:, None]
    )
    outward = np.sign(np.einsum("ij,ij->i", normals, points - centroid[component]))
    votes = np.bincount(component, weights=outward, minlength=count)
    flip_component = np.where(votes < 0, -1.0, 1.0)
    return normals * flip_component[component][:, None]


@numba.njit(cache=True, parallel=True)
def _edge_weights(points, normals, index):  # pragma: no cover - compiled
    """Per kNN edge: Hoppe's 1 − |n_i·n_j|, plus how far the edge leaves the tangent planes (an
    edge across a thin part, such as the two sides of the bunny's ear, has parallel normals but
    runs along them), and whether the two normals disagree in sign."""
    n, k = index.shape
    weight = np.empty((n, k))
    flip = np.empty((n, k), np.bool_)
    tiny = np.finfo(np.float64).tiny
    for i in numba.prange(n):
        for j in range(k):
            q = index[i, j]
            dot = (
                normals[i, 0] * normals[q, 0]
                + normals[i, 1] * normals[q, 1]
                + normals[i, 2] * normals[q, 2]
            )
            dx = points[q, 0] - points[i, 0]
            dy = points[q, 1] - points[i, 1]
            dz = points[q, 2] - points[i, 2]
            norm = max(np.sqrt(dx * dx + dy * dy + dz * dz), tiny)
            dx /= norm
            dy /= norm
            dz /= norm
            leaving = 0.5 * (
                abs(normals[i, 0] * dx + normals[i, 1] * dy + normals[i, 2] * dz)
                + abs(normals[q, 0] * dx + normals[q, 1] * dy + normals[q, 2] * dz)
            )
            weight[i, j] = 1.0 - min(abs(dot), 1.0) + leaving + 1e-6
            flip[i, j] = dot < 0
    return weight, flip


@numba.njit(cache=True)
def _bucket_order(weight, buckets):  # pragma: no cover - compiled
    """Indices of ``weight`` (finite, ≥ 0) in increasing order to within 1/``buckets`` of its
    range: a counting sort, linear where an exact sort is N log N — Kruskal's forest needs no
    finer order to propagate signs along the smoothest edges."""
    n = len(weight)
    hi = 0.0
    for e in range(n):
        hi = max(hi, weight[e])
    scale = (buckets - 1) / hi if hi > 0 else 0.0
    key = np.empty(n, np.int64)
    start = np.zeros(buckets + 1, np.int64)
    for e in range(n):
        b = int(weight[e] * scale)
        key[e] = b
        start[b + 1] += 1
    for b in range(buckets):
        start[b + 1] += start[b]
    order = np.empty(n, np.int64)
    for e in range(n):
        b = key[e]
        order[start[b]] = e
        start[b] += 1
    return order


@numba.njit(cache=True)
def _find(parent, parity, x):  # pragma: no cover - compiled
    """Root of x and x's parity relative to it, compressing the path (parities composed)."""
    root = x
    p = 0
    while parent[root] != root:
        p ^= parity[root]
        root = parent[root]
    # Second pass: point every node on the path at the root, with its parity to the root.
    while parent[x] != root and x != root:
        nxt = parent[x]
        px = parity[x]
        parent[x] = root
        parity[x] = p
        p ^= px
        x = nxt
    return root


@numba.njit(cache=True)
def _kruskal_signs(index, flip, order):  # pragma: no cover - compiled
    """Kruskal's minimum spanning forest over the kNN edges in ``order`` (by weight), each edge
    joining two sets with the parity that makes its endpoints agree. Returns the sign per node
    (the lowest-numbered node of each component keeps its own), the component labels (by their
    lowest-numbered node) and their count."""
    n, k = index.shape
    parent = np.arange(n)
    parity = np.zeros(n, np.int64)
    size = np.ones(n, np.int64)
    for e in order:
        i = e // k
        q = index[i, e % k]
        ri = _find(parent, parity, i)
        rq = _find(parent, parity, q)
        if ri == rq:
            continue
        # After _find, parity[i] is i's parity to its root (or 0 at the root itself).
        pi = parity[i] if i != ri else 0
        pq = parity[q] if q != rq else 0
        rel = pi ^ pq ^ (1 if flip[i, e % k] else 0)
        if size[ri] < size[rq]:
            ri, rq = rq, ri
        parent[rq] = ri
        parity[rq] = rel
        size[ri] += size[rq]
    sign = np.empty(n)
    component = np.empty(n, np.int64)
    label = np.full(n, -1, np.int64)
    reference = np.zeros(n)
    count = 0
    for x in range(n):
        r = _find(parent, parity, x)
        s = -1.0 if (x != r and parity[x] == 1) else 1.0
        if label[r] < 0:
            label[r] = count
            reference[r] = s
            count += 1
        sign[x] = s * reference[r]
        component[x] = label[r]
    return sign, component, count


def estimate_normals(
    points: np.ndarray, neighbors: Neighbors, *, viewpoint: np.ndarray | None = None
) -> np.ndarray:
    """Unit normals (N, 3) by PCA over each point and its neighbours, consistently oriented.

    With a ``viewpoint`` (camera position) each normal faces it. Without, signs are propagated
    along a minimum spanning tree of the symmetric kNN graph weighted by 1 − |n_i·n_j| plus the
    mean |n·e| of the edge direction e (so the tree avoids edges that cross thin parts), and each
    connected component is then turned so that most of its normals point away from its centroid.
    """
    points = np.asarray(points, dtype=np.float64)
    if neighbors.index.shape[0] != len(points):
        raise CloudError(
            f"estimate_normals: {len(points)} points but {neighbors.index.shape[0]} neighbour rows"
        )
    if neighbors.k < 2:
        raise CloudError("estimate_normals: needs at least 2 neighbours per point")
    normals = _pca_normals(points, neighbors.index)
    if viewpoint is not None:
        viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(3)
        facing = np.einsum("ij,ij->i", normals, viewpoint - points)
        return normals * np.where(facing < 0, -1.0, 1.0)[:, None]
    # The tree needs only short edges; eight neighbours keep it connected at half the edges.
    return _orient_by_propagation(
        points, normals, neighbors.first(min(ORIENT_NEIGHBORS, neighbors.k))
    )
