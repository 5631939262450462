"""The authors' reference stack (idiap/diffused_fields), for comparison only.

The same pipeline as ours, run with the tools the authors' code uses: Open3D for cleaning and
normals (``estimate_normals`` over the 20 nearest, ``orient_normals_consistent_tangent_plane(20)``),
a PCL-style open boundary (angular gap > π/2 among the 20 nearest), robust_laplacian's
``point_cloud_laplacian`` with its defaults, pcdiff's least-squares gradient (k = 20), scipy's
``spsolve`` for the steady Dirichlet problem and ``splu`` with its default options (COLAMD) for
each backward-Euler heat step, t = h² with h the authors' mean edge length (mean distance to the
2 nearest). Dirichlet values are imposed by elimination and the operator is restricted to each
field's domain (zero Neumann at its border), so the equations are those of
:mod:`teleop_vf.field.scalar_fields`; only the tools differ.

Three traps of the original code are not reproduced, since they change results, not cost: the
boundary test keeps the wrap-around gap, never counts a point as its own neighbour and uses a
tangent basis that exists for every normal; gradients are not normalised into NaN.

robust_laplacian and pcdiff are optional (the ``reference`` extra): they are imported when used and a
missing one raises :class:`ReferenceUnavailable`.

For the direction fields, :func:`transport_tangent_vectors` is potpourri3d's point-cloud vector
heat method (geometry-central's ``PointCloudHeatSolver``, by the method's authors; also in the
``reference`` extra).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu, spsolve
from scipy.spatial import cKDTree

from teleop_vf.errors import TeleopVFError
from teleop_vf.timing import Stopwatch

__all__ = [
    "ReferenceFields",
    "ReferenceGradient",
    "ReferenceResult",
    "ReferenceUnavailable",
    "behaviour_laplace",
    "clean_cloud",
    "dirichlet_solve",
    "edge_weights",
    "estimate_normals",
    "gradient_operator",
    "label_points",
    "laplacian",
    "mean_edge_length",
    "open_boundary",
    "run_pipeline",
    "transport_tangent_vectors",
]

#: Neighbours used throughout the authors' code (normals, orientation, pcdiff, boundary).
K = 20
#: PCL BoundaryEstimation's default angle criterion.
GAP_ANGLE = 0.5 * np.pi


class ReferenceUnavailable(TeleopVFError, ImportError):
    """A package of the reference stack is not installed."""


def _require(name: str) -> ModuleType:
    """Import an optional package of the reference stack, or say how to install it."""
    try:
        return importlib.import_module(name)
    except ImportError as error:
        raise ReferenceUnavailable(
            f"the reference stack needs '{name}' ({error}): install the 'reference' extra "
            "(pip install -e '.[reference]', or ./run setup)"
        ) from None


# ----------------------------------------------------------------------------------------------
# Geometry


def clean_cloud(points: np.ndarray) -> np.ndarray:
    """Open3D's cleaning: drop non-finite and duplicated points."""
    o3d = _require("open3d")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(points, np.float64)))
    cloud = cloud.remove_non_finite_points(remove_nan=True, remove_infinite=True)
    cloud = cloud.remove_duplicated_points()
    return np.asarray(cloud.points).copy()


def estimate_normals(points: np.ndarray, k: int = K) -> np.ndarray:
    """Open3D normals over the ``k`` nearest, oriented by ``orient_normals_consistent_tangent_plane``."""
    o3d = _require("open3d")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamKNN(knn=k))
    cloud.orient_normals_consistent_tangent_plane(k)
    return np.asarray(cloud.normals).copy()


def _tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An orthonormal tangent basis from the axis least aligned with each normal."""
    axis = np.zeros_like(normals)
    axis[np.arange(len(normals)), np.argmin(np.abs(normals), axis=1)] = 1.0
    u = np.cross(normals, axis)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)


def open_boundary(
    points: np.ndarray, normals: np.ndarray, k: int = K, max_gap: float = GAP_ANGLE
) -> np.ndarray:
    """PCL-style open boundary: the ``k`` nearest (self excluded), projected to the tangent plane,
    leave an angular gap wider than ``max_gap`` (wrap-around included). Vectorised."""
    _, index = cKDTree(points).query(points, k=k + 1, workers=-1)
    offset = points[index[:, 1:]] - points[:, None, :]
    u, v = _tangent_basis(normals)
    angle = np.sort(
        np.arctan2(np.einsum("nkc,nc->nk", offset, v), np.einsum("nkc,nc->nk", offset, u)), axis=1
    )
    gaps = np.diff(angle, axis=1, append=angle[:, :1] + 2.0 * np.pi)
    return gaps.max(axis=1) > max_gap


def mean_edge_length(points: np.ndarray) -> float:
    """The authors' h: mean distance to the 2 nearest neighbours."""
    distance, _ = cKDTree(points).query(points, k=3, workers=-1)
    return float(distance[:, 1:].mean())


def transport_tangent_vectors(
    points: np.ndarray, source: np.ndarray, vectors: np.ndarray
) -> np.ndarray:
    """potpourri3d's ``PointCloudHeatSolver(points).transport_tangent_vectors``: the tangent
    ``vectors`` (world frame, at the points ``source``) carried over the cloud by the vector heat
    method, with potpourri3d's own normals, frames and Laplacian; returned as (N, 3) world
    vectors, unit where defined. The world vectors are given in its frames by their components
    along its tangent basis."""
    pp3d = _require("potpourri3d")
    solver = pp3d.PointCloudHeatSolver(np.ascontiguousarray(points, np.float64))
    bx, by, _ = solver.get_tangent_frames()
    source = np.asarray(source, dtype=np.int64)
    coords = np.column_stack(
        [np.einsum("nc,nc->n", vectors, bx[source]), np.einsum("nc,nc->n", vectors, by[source])]
    )
    out = solver.transport_tangent_vectors(source.tolist(), coords)
    return out[:, :1] * bx + out[:, 1:] * by


def laplacian(points: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """robust_laplacian's point-cloud Laplacian with defaults: stiffness L (csr) and lumped mass."""
    robust_laplacian = _require("robust_laplacian")
    L, M = robust_laplacian.point_cloud_laplacian(np.ascontiguousarray(points, np.float64))
    return sp.csr_matrix(L), np.asarray(M.diagonal()).ravel()


@dataclass(frozen=True)
class ReferenceGradient:
    """pcdiff's gradient: ``G`` (2N, N) in the tangent bases (x_basis, y_basis)."""

    G: sp.csr_matrix
    x_basis: np.ndarray
    y_basis: np.ndarray

    def grad(self, u: np.ndarray) -> np.ndarray:
        """Tangent gradient (N, 3) of point values ``u`` (N,)."""
        g = (self.G @ u).reshape(-1, 2)
        return g[:, :1] * self.x_basis + g[:, 1:] * self.y_basis


def gradient_operator(points: np.ndarray, k: int = K) -> ReferenceGradient:
    """pcdiff: ``knn_graph``, ``estimate_basis`` and ``build_grad_div`` over ``k`` neighbours."""
    pcdiff = _require("pcdiff")
    edge_index = pcdiff.knn_graph(points, k)
    normal, x_basis, y_basis = pcdiff.estimate_basis(points, edge_index, k=k)
    grad, _ = pcdiff.build_grad_div(points, normal, x_basis, y_basis, edge_index)
    return ReferenceGradient(G=sp.csr_matrix(grad), x_basis=x_basis, y_basis=y_basis)


# ----------------------------------------------------------------------------------------------
# Solves


def edge_weights(L: sp.csr_matrix) -> sp.csr_matrix:
    """W = −offdiag(L), the edge weights."""
    W = -(L - sp.diags(L.diagonal())).tocsr()
    W.eliminate_zeros()
    return W


def _restricted(W: sp.csr_matrix, idx: np.ndarray) -> sp.csr_matrix:
    """Stiffness of the subgraph on ``idx``: zero Neumann at its border."""
    w = W[idx][:, idx]
    return (sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w).tocsr()


def _border(inside: np.ndarray, W: sp.csr_matrix) -> np.ndarray:
    """Points of ``inside`` with a neighbour outside it."""
    a = W.tocoo()
    crossing = inside[a.row] & ~inside[a.col]
    out = np.zeros(len(inside), dtype=bool)
    out[a.row[crossing]] = True
    return out


def _region_borders(region: np.ndarray, W: sp.csr_matrix) -> np.ndarray:
    """Points of a marked region (label > 0) next to a point of another region."""
    a = W.tocoo()
    differ = (region[a.row] != region[a.col]) & (region[a.row] > 0)
    out = np.zeros(len(region), dtype=bool)
    out[a.row[differ]] = True
    return out


def dirichlet_solve(L: sp.spmatrix, fixed: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Steady Dirichlet problem L_II u = −L_IB g by ``spsolve``; u = g on ``fixed``."""
    L = sp.csr_matrix(L)
    free, known = np.flatnonzero(~fixed), np.flatnonzero(fixed)
    u = np.array(g, dtype=np.float64)
    u[free] = spsolve(L[free][:, free].tocsc(), -(L[free][:, known] @ u[known]))
    return u


def _heat_step(
    W: sp.csr_matrix,
    mass: np.ndarray,
    domain: np.ndarray,
    fixed: np.ndarray,
    g: np.ndarray,
    time_step: float,
) -> np.ndarray:
    """One backward-Euler step (M + tL) u = M u0 on ``domain``, u0 = 0, u = g (N, m) on ``fixed``,
    by elimination and ``splu`` with default options. Zero outside the domain."""
    idx = np.flatnonzero(domain)
    A = (sp.diags(mass[idx]) + time_step * _restricted(W, idx)).tocsr()
    free, known = np.flatnonzero(~fixed[idx]), np.flatnonzero(fixed[idx])
    rhs = -(A[free][:, known] @ g[idx[known]])
    u = np.zeros(g.shape)
    u[idx[known]] = g[idx[known]]
    u[idx[free]] = splu(A[free][:, free].tocsc()).solve(np.ascontiguousarray(rhs))
    return u


def _unit(v: np.ndarray) -> np.ndarray:
    """Unit rows, zero where the row is zero (no NaN)."""
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


# ----------------------------------------------------------------------------------------------
# The pipeline


@dataclass(frozen=True)
class ReferenceFields:
    """The four fields (N,) and their tangent gradients (N, 3) and unit directions (N, 3)."""

    laplace: np.ndarray
    heat: np.ndarray
    obstacle: np.ndarray
    target: np.ndarray
    gradients: dict[str, np.ndarray]
    directions: dict[str, np.ndarray]


@dataclass(frozen=True)
class ReferenceResult:
    """The cleaned cloud, its region labels (0 free, 1 obstacle, 2 target), open boundary, h, the
    fields, and the seconds spent in each stage (in pipeline order)."""

    points: np.ndarray
    region: np.ndarray
    boundary: np.ndarray
    spacing: float
    fields: ReferenceFields
    stages: dict[str, float]


def label_points(points: np.ndarray, spheres: Sequence[tuple[np.ndarray, float]]) -> np.ndarray:
    """Region r (1-based) for points within sphere r; later spheres do not overwrite earlier."""
    region = np.zeros(len(points), dtype=np.int64)
    for r, (center, radius) in enumerate(spheres, start=1):
        d = points - np.asarray(center, dtype=np.float64)
        region[(np.einsum("nc,nc->n", d, d) <= radius**2) & (region == 0)] = r
    return region


def behaviour_laplace(W: sp.csr_matrix, region: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Region values on the marked regions, Laplace's equation on Ω0 ∪ ∂Ω (Dirichlet on ∂Ω)."""
    dirichlet = _region_borders(region, W)
    inside = region > 0
    idx = np.flatnonzero(~inside | dirichlet)
    u = np.where(inside, values[np.maximum(region, 1) - 1], 0.0)
    u[idx] = dirichlet_solve(_restricted(W, idx), dirichlet[idx], u[idx])
    return u


def _behaviour_heat(
    W: sp.csr_matrix, mass: np.ndarray, region: np.ndarray, values: np.ndarray, time_step: float
) -> np.ndarray:
    """One heat step per region border (u_r = 1 on ∂Ω_r, 0 on the others, one factorisation),
    combined as Σ_r g_r u_r / Σ_r u_r; region values inside the regions."""
    dirichlet = _region_borders(region, W)
    inside = region > 0
    columns = np.zeros((len(region), len(values)))
    columns[dirichlet, region[dirichlet] - 1] = 1.0
    u = _heat_step(W, mass, ~inside | dirichlet, dirichlet, columns, time_step)
    total = u.sum(axis=1)
    heat = np.divide(u @ values, total, out=np.full(len(region), values.min()), where=total > 0)
    return np.where(inside, values[np.maximum(region, 1) - 1], heat)


def _potential(
    W: sp.csr_matrix, mass: np.ndarray, domain: np.ndarray, source: np.ndarray, time_step: float
) -> np.ndarray:
    """One heat step on ``domain`` from u = 1 on ``source`` (u0 = 0)."""
    return _heat_step(W, mass, domain, source, source * 1.0, time_step)


def run_pipeline(
    points: np.ndarray,
    spheres: Sequence[tuple[np.ndarray, float]],
    values: Sequence[float] = (5.0, 20.0),
    *,
    clock: Callable[[], float] = time.perf_counter,
) -> ReferenceResult:
    """Cleaning → normals → open boundary → Laplacian → gradient operator → the four fields →
    their gradients, with the reference tools. ``spheres`` are (center, radius) of the obstacle
    (Ω1) and the target (Ω2); ``values`` the behaviour of each."""
    watch = Stopwatch(clock)
    stages, lap = watch.stages, watch.lap

    points = clean_cloud(points)
    lap("clean")
    normals = estimate_normals(points)
    lap("normals")
    boundary = open_boundary(points, normals)
    lap("boundary")
    L, mass = laplacian(points)
    lap("laplacian")
    gradient = gradient_operator(points)
    lap("gradient operator")
    region = label_points(points, spheres)
    h = mean_edge_length(points)
    W = edge_weights(L)
    lap("regions")
    g = np.asarray(values, dtype=np.float64)
    fields = {"laplace": behaviour_laplace(W, region, g)}
    lap("laplace field")
    fields["heat"] = _behaviour_heat(W, mass, region, g, h * h)
    lap("heat field")
    obstacle = region == 1
    fields["obstacle"] = _potential(W, mass, obstacle, _border(obstacle, W), h * h)
    lap("obstacle field")
    target = region == 2
    target_border = _border(target, W)
    fields["target"] = _potential(W, mass, (region == 0) | target_border, target_border, h * h)
    lap("target field")
    gradients = {name: gradient.grad(u) for name, u in fields.items()}
    directions = {name: _unit(v) for name, v in gradients.items()}
    lap("gradients")
    return ReferenceResult(
        points=points,
        region=region,
        boundary=boundary,
        spacing=h,
        fields=ReferenceFields(**fields, gradients=gradients, directions=directions),
        stages=stages,
    )
