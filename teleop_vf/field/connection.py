"""The discrete Levi-Civita connection of a cloud: how a tangent vector at one point is carried
to a neighbour, on the edges of the Laplace–Beltrami operator.

A tangent vector v at point i is the complex number z = v·e1_i + i v·e2_i in the point's
tangent frame (:mod:`teleop_vf.field.tangent`, e1 × e2 = n). It is carried from q to a neighbour
p by the smallest rotation R_pq that takes n_q to n_p (about n_q × n_p): R_pq maps q's frame to
p's frame turned by some angle, so in coordinates the transport is a multiplication by one unit
complex number ρ_pq, and ρ_qp = conj(ρ_pq) since R_qp = R_pq⁻¹. This is the transport of
geometry-central's point clouds and of the vector heat method (Sharp, Soliman & Crane 2019,
"The Vector Heat Method", §5; Sharp & Crane 2020 for point clouds), here on the operator's own
Voronoi-cell weights; with them the connection Laplacian (L∇ z)_i = Σ_j w_ij (z_i − ρ_ij z_j)
is Hermitian positive semi-definite, z^H L∇ z = ½ Σ_ij w_ij |z_i − ρ_ij z_j|², and its solves
are :mod:`teleop_vf.field.diffusion`'s with ``phase``.

Edges whose normals face against each other (n_p·n_q ≤ :data:`SHEET_COS`) carry no transport:
they join two sheets of the surface (a thin part scanned from both sides), not a tangent plane
and the next, and the smallest rotation between nearly opposite normals is not defined. They
are dropped, from the scalar operator of the connection too, so that a vector field and the
scalar field that normalises it see the same edges.

Transport normals: noise of half a spacing along the normals tilts k = 16 PCA normals by about
8° (median) and the differences between neighbouring normals read as curvature, which turns
transported vectors at random. :func:`smoothed_normals` are the normals after one heat step of
t = 4 h² (normalised): they keep the shape and drop that noise, and carry the transport; the
tangent data and results are then expressed against the surface's own normals again by the
direction fields (:mod:`teleop_vf.field.vector_fields`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from teleop_vf.arrays import freeze_fields
from teleop_vf.field.diffusion import DiffusionProblem, SolverCache
from teleop_vf.field.laplacian import LaplaceBeltrami
from teleop_vf.field.surface import Surface
from teleop_vf.field.tangent import TangentFrames, tangent_frames

#: Edges whose normals have a smaller cosine than this join two sheets and are dropped.
SHEET_COS = 0.0
#: Heat time of :func:`smoothed_normals`, in units of h².
NORMAL_SMOOTHING = 4.0
#: A smoothed normal shorter than this (before normalising) averages normals that disagree
#: (both sides of a sheet thinner than the spacing): the point keeps its own normal.
SMOOTHED_FLOOR = 0.5


@dataclass(frozen=True)
class Connection:
    """The transport on a surface's edges.

    ``operator`` is the scalar Laplace–Beltrami operator on the edges that carry a transport
    (the surface's own where none is dropped, else a copy whose weights are zero on the dropped
    edges); ``phase`` holds ρ_pq at each stored entry (p, q) of ``operator.weights`` (0 on
    dropped edges). ``normals`` and ``frames`` are the transport normals and their tangent
    frames, in which complex tangent coordinates are read (:func:`to_complex`). ``dropped``
    counts the edges (pairs) left out as joining two sheets.
    """

    operator: LaplaceBeltrami
    phase: np.ndarray  # (nnz,) complex128
    normals: np.ndarray  # (N, 3)
    frames: TangentFrames
    dropped: int

    def __post_init__(self) -> None:
        freeze_fields(self)


def to_complex(v: np.ndarray, frames: TangentFrames) -> np.ndarray:
    """Complex tangent coordinates (N,) of (N, 3) vectors in ``frames`` (their normal part is
    dropped)."""
    v = np.asarray(v, dtype=np.float64)
    return np.einsum("nc,nc->n", v, frames.e1) + 1j * np.einsum("nc,nc->n", v, frames.e2)


def to_world(z: np.ndarray, frames: TangentFrames) -> np.ndarray:
    """(N, 3) vectors of complex tangent coordinates in ``frames``."""
    z = np.asarray(z)
    return z.real[:, None] * frames.e1 + z.imag[:, None] * frames.e2


def smoothed_normals(
    surface: Surface,
    time_factor: float = NORMAL_SMOOTHING,
    cache: SolverCache | None = None,
) -> np.ndarray:
    """The surface's normals after one heat step on the whole cloud, (M + τL) ñ = M n with
    τ = ``time_factor``·h², normalised (unit, (N, 3)); where the step leaves a normal shorter
    than :data:`SMOOTHED_FLOOR` the point keeps its own. ``cache`` shares the factorization
    with the other fields of the cloud."""
    n = len(surface)
    cache = cache if cache is not None else SolverCache(capacity=1)
    problem = DiffusionProblem(
        np.ones(n, dtype=bool), np.zeros(n, dtype=bool), time_factor * surface.spacing**2
    )
    smooth = cache.get(surface.operator, problem).solve(initial=surface.normals)
    length = np.linalg.norm(smooth, axis=1)
    keep = length >= SMOOTHED_FLOOR
    out = np.array(surface.normals, dtype=np.float64)
    out[keep] = smooth[keep] / length[keep, None]
    return out


def connection(surface: Surface, normals: np.ndarray | None = None) -> Connection:
    """The connection of ``surface`` with transport ``normals`` (unit, (N, 3); default the
    surface's own; :func:`smoothed_normals` on noisy clouds)."""
    normals = np.ascontiguousarray(
        surface.normals if normals is None else normals, dtype=np.float64
    )
    if normals.shape != surface.points.shape:
        raise ValueError(f"transport normals must be (N, 3), got {normals.shape}")
    frames = tangent_frames(normals)
    op = surface.operator
    w = op.weights if sp.isspmatrix_csr(op.weights) else sp.csr_matrix(op.weights)
    if not w.has_sorted_indices:
        w = w.sorted_indices()
    if w is not op.weights:  # the phases are aligned with the weights the solvers read
        op = dataclasses.replace(op, weights=w)
    phase, kept = _phases(
        w.indptr, w.indices, w.data, normals, frames.e1, frames.e2, float(SHEET_COS)
    )
    dropped = ~kept & (w.data != 0)
    if dropped.any():
        data = np.where(kept, w.data, 0.0)
        weights = sp.csr_matrix((data, w.indices.copy(), w.indptr.copy()), shape=w.shape)
        weights.has_sorted_indices = True
        degree = np.asarray(weights.sum(axis=1)).ravel()
        stiffness = (sp.diags(degree) - weights).tocsr()
        op = dataclasses.replace(op, L=stiffness, weights=weights)
    return Connection(
        operator=op,
        phase=phase,
        normals=normals,
        frames=frames,
        dropped=int(np.count_nonzero(dropped)) // 2,
    )


@numba.njit(cache=True, parallel=True)
def _phases(indptr, indices, weights, normals, e1, e2, sheet_cos):  # pragma: no cover - compiled
    """ρ_pq for every stored entry (p, q) of a symmetric CSR pattern with sorted rows: computed
    once per pair from the row of the smaller index and written conjugated at the mirror entry,
    so the connection is Hermitian to the last bit. R e1_q = e1_q + c × e1_q + c × (c × e1_q) /
    (1 + d) with c = n_q × n_p, d = n_q·n_p (Rodrigues' formula for the smallest rotation), read
    in p's frame. Also returns which entries carry a transport (non-zero weight, d > sheet_cos)."""
    n = len(indptr) - 1
    phase = np.zeros(len(indices), np.complex128)
    kept = np.zeros(len(indices), np.bool_)
    for p in numba.prange(n):
        for e in range(indptr[p], indptr[p + 1]):
            q = indices[e]
            if q <= p or weights[e] == 0.0:
                continue
            lo = indptr[q]
            hi = indptr[q + 1]
            while lo < hi:  # the mirror entry (q, p)
                mid = (lo + hi) // 2
                if indices[mid] < p:
                    lo = mid + 1
                else:
                    hi = mid
            d = normals[q, 0] * normals[p, 0] + normals[q, 1] * normals[p, 1]
            d += normals[q, 2] * normals[p, 2]
            if not d > sheet_cos:
                continue
            cx = normals[q, 1] * normals[p, 2] - normals[q, 2] * normals[p, 1]
            cy = normals[q, 2] * normals[p, 0] - normals[q, 0] * normals[p, 2]
            cz = normals[q, 0] * normals[p, 1] - normals[q, 1] * normals[p, 0]
            vx, vy, vz = e1[q, 0], e1[q, 1], e1[q, 2]
            ux = cy * vz - cz * vy
            uy = cz * vx - cx * vz
            uz = cx * vy - cy * vx
            s = 1.0 / (1.0 + d)
            rx = vx + ux + (cy * uz - cz * uy) * s
            ry = vy + uy + (cz * ux - cx * uz) * s
            rz = vz + uz + (cx * uy - cy * ux) * s
            re = rx * e1[p, 0] + ry * e1[p, 1] + rz * e1[p, 2]
            im = rx * e2[p, 0] + ry * e2[p, 1] + rz * e2[p, 2]
            size = np.sqrt(re * re + im * im)
            rho = complex(re / size, im / size)
            phase[e] = rho
            kept[e] = True
            if lo < indptr[q + 1] and indices[lo] == p:
                phase[lo] = rho.conjugate()
                kept[lo] = True
    return phase, kept
