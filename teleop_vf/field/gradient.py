"""The tangent-plane gradient of a function on a cloud: Gaussian-weighted least squares of a
linear function in each point's tangent plane, as one sparse (3N × N) operator
(:func:`tangent_gradient`)."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from teleop_vf.arrays import readonly_contiguous
from teleop_vf.field.neighbors import Neighbors
from teleop_vf.field.tangent import TangentFrames, in_tangent_plane, tangent_frames


@dataclass(frozen=True)
class TangentGradient:
    """Sparse tangent-plane gradient: ``grad(u)`` gives (N, 3) tangent vectors.

    Built once per cloud by Gaussian-weighted least squares of a linear function in each tangent
    plane (exact for linear functions). ``C`` holds the neighbour coefficients; the gradient at i
    is Σ_j c_ij (u_j − u_i). Within a sub-domain, the differences to outside neighbours are taken
    as zero — a ghost value equal to u_i, i.e. zero Neumann.
    """

    C: sp.csr_matrix  # (3N, N), rows [x-block; y-block; z-block]
    row_sums: np.ndarray  # (3N,) = C @ 1

    @property
    def n(self) -> int:
        return self.C.shape[1]

    def grad(self, u: np.ndarray, domain: np.ndarray | None = None) -> np.ndarray:
        """Tangent gradient (N, 3) of the point values ``u``; optionally within ``domain`` only."""
        u = np.asarray(u, dtype=np.float64)
        if domain is None:
            g = self.C @ u - self.row_sums * np.tile(u, 3)
        else:
            g = self.C @ np.where(domain, u, 0.0) - (self.C @ domain.astype(np.float64)) * np.tile(
                u, 3
            )
        return g.reshape(3, self.n).T


def tangent_gradient(
    points: np.ndarray,
    normals: np.ndarray,
    neighbors: Neighbors,
    k: int = 8,
    *,
    frames: TangentFrames | None = None,
) -> TangentGradient:
    """The least-squares tangent gradient over the ``k`` nearest neighbours of each point
    (``frames``: the tangent bases of ``normals``, when already at hand)."""
    points = readonly_contiguous(points, np.float64)
    nb = neighbors.first(min(k, neighbors.k))
    n, kk = nb.index.shape
    frames = tangent_frames(normals) if frames is None else frames
    data, row_sums = _gradient_coefficients(
        points,
        frames.e1,
        frames.e2,
        readonly_contiguous(nb.index, np.int64),
        readonly_contiguous(nb.distance, np.float64),
    )
    # Rows of the three blocks share the neighbour pattern: build the CSR arrays directly, with
    # the 32-bit indices scipy would otherwise convert them to (a copy of 3·N·k entries).
    index_type = np.int32 if 3 * n * kk < 2**31 else np.int64
    indices = np.tile(nb.index.astype(index_type).ravel(), 3)
    indptr = np.arange(0, 3 * n * kk + 1, kk, dtype=index_type)
    C = sp.csr_matrix((data.ravel(), indices, indptr), shape=(3 * n, n))
    return TangentGradient(C=C, row_sums=row_sums.ravel())


@numba.njit(cache=True, parallel=True)
def _gradient_coefficients(points, e1, e2, index, distance):  # pragma: no cover - compiled
    """Per point, the weighted least-squares fit of a linear function in the tangent plane
    (Gaussian weights of width the RMS neighbour distance): (AᵀWA)⁻¹AᵀW per neighbour, in 3-D.

    Returns the coefficients (3, n, k) of the x, y, z blocks and their row sums (3, n).
    """
    n, k = index.shape
    data = np.empty((3, n, k))
    sums = np.zeros((3, n))
    for i in numba.prange(n):
        s2 = 0.0
        for j in range(k):
            s2 += distance[i, j] * distance[i, j]
        s2 /= k
        if not s2 > 0:
            s2 = 1.0
        x = np.empty(k)
        y = np.empty(k)
        w = np.empty(k)
        axx = 0.0
        axy = 0.0
        ayy = 0.0
        for j in range(k):
            q = index[i, j]
            xj, yj = in_tangent_plane(points, e1, e2, i, q)
            wj = np.exp(-(xj * xj + yj * yj) / (2.0 * s2))
            x[j] = xj
            y[j] = yj
            w[j] = wj
            axx += wj * xj * xj
            axy += wj * xj * yj
            ayy += wj * yj * yj
        # A Tikhonov guard for degenerate neighbourhoods.
        reg = 1e-9 * (axx + ayy) + 1e-300
        axx += reg
        ayy += reg
        det = axx * ayy - axy * axy
        for j in range(k):
            cx = w[j] * (ayy * x[j] - axy * y[j]) / det
            cy = w[j] * (axx * y[j] - axy * x[j]) / det
            for a in range(3):
                c = cx * e1[i, a] + cy * e2[i, a]
                data[a, i, j] = c
                sums[a, i] += c
    return data, sums
