"""The discrete surface of a cloud: everything the fields need that depends on geometry only,
computed once per cloud and shared by every field (one kNN graph, normals, spacing h, the
Laplace–Beltrami operator, the tangent gradient, the scan's open boundary, components)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.field.boundary import OpenBoundary, open_boundary
from teleop_vf.field.cloud import CloudError
from teleop_vf.field.components import connected_components
from teleop_vf.field.gradient import TangentGradient, tangent_gradient
from teleop_vf.field.laplacian import LaplaceBeltrami, laplace_beltrami
from teleop_vf.field.neighbors import Neighbors, Search, knn, mean_spacing, search_index
from teleop_vf.field.normals import estimate_normals
from teleop_vf.field.tangent import tangent_frames
from teleop_vf.timing import Stopwatch

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

#: Neighbours queried once per cloud and shared by normals, operator, gradient and boundary;
#: the operator and the boundary test ask the tree for more only where these do not suffice.
#: More than the 16 each stage starts with: on random samples a quarter of the cells and a
#: fifth of the gap tests need more than 16, and most of them are settled by 24 without a
#: second query.
NEIGHBORS = 24
NORMAL_NEIGHBORS = 16
OPERATOR_NEIGHBORS = 16
GRADIENT_NEIGHBORS = 16


@dataclass(frozen=True)
class Surface:
    """Geometry of one cloud. ``spacing`` is h, the mean distance between neighbouring points
    (mean distance to the 6 nearest), the length scale of t_D = h²."""

    points: np.ndarray
    normals: np.ndarray
    neighbors: Neighbors
    search: Search  # what the neighbours were found with (grid or kd-tree)
    spacing: float
    operator: LaplaceBeltrami
    gradient: TangentGradient
    edge: OpenBoundary
    components: np.ndarray  # (N,) component label
    n_components: int

    def __post_init__(self) -> None:
        freeze_fields(self)

    def __len__(self) -> int:
        return len(self.points)

    @cached_property
    def tree(self) -> cKDTree:
        """A kd-tree of the points, for nearest-point queries of arbitrary positions (built on
        first use: the surface itself needs only ``search``)."""
        from scipy.spatial import cKDTree

        return cKDTree(self.points)


def build_surface(
    points: np.ndarray,
    *,
    viewpoint: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    name: str = "cloud",
    timings: dict[str, float] | None = None,
) -> Surface:
    """Neighbours, normals (toward ``viewpoint`` when known, else by propagation), spacing,
    operators, open boundary and connected components of a cleaned cloud, all from one kNN
    query on a grid of the points (:mod:`teleop_vf.field.neighbors`).

    ``timings``, when given, receives the seconds each step took (for benchmarks).
    """
    lap = Stopwatch(stages=timings).lap

    points = readonly_contiguous(points, np.float64)
    surface_rank_check(points, name=name)
    lap("rank check")
    search = search_index(points)
    nb = knn(points, NEIGHBORS, tree=search)
    lap("kNN")
    if normals is None:
        normals = estimate_normals(
            points, nb.first(min(NORMAL_NEIGHBORS, nb.k)), viewpoint=viewpoint
        )
    normals = readonly_contiguous(normals, np.float64)
    frames = tangent_frames(normals)
    lap("normals")
    op = laplace_beltrami(points, normals, nb, tree=search, first=OPERATOR_NEIGHBORS, frames=frames)
    lap("Laplace–Beltrami")
    # The scan's open edge by PCL's criterion, and the cells the operator found open.
    detected = open_boundary(points, normals, nb, tree=search, frames=frames)
    on_edge = detected.mask | op.open_boundary
    outward = np.where(detected.mask[:, None], detected.outward, op.open_direction)
    edge = OpenBoundary(mask=on_edge, outward=outward)
    lap("open boundary")
    grad = tangent_gradient(points, normals, nb, k=GRADIENT_NEIGHBORS, frames=frames)
    lap("gradient operator")
    ncomp, comp = connected_components(nb.first(min(OPERATOR_NEIGHBORS, nb.k)), len(points))
    lap("components")
    return Surface(
        points=points,
        normals=normals,
        neighbors=nb,
        search=search,
        spacing=mean_spacing(nb),
        operator=op,
        gradient=grad,
        edge=edge,
        components=comp,
        n_components=ncomp,
    )


def surface_rank_check(points: np.ndarray, *, name: str = "cloud") -> None:
    """Refuse clouds that cannot carry a surface: fewer than 4 points, or all on one line.

    Non-finite rows are ignored. Exactly planar clouds pass.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 4:
        raise CloudError(f"{name}: {len(points)} finite points, fewer than 4 points: no surface")
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if singular[0] == 0:
        raise CloudError(f"{name}: all {len(points)} points coincide: no surface")
    if singular[1] < 1e-9 * singular[0]:
        raise CloudError(f"{name}: points lie on a line: no surface")


def point_cloud_laplacian(
    points: np.ndarray, *, viewpoint: np.ndarray | None = None
) -> tuple[sp.csr_matrix, sp.dia_matrix]:
    """The cloud's Laplace–Beltrami operator in one call: the stiffness L (N × N, symmetric,
    positive semi-definite: L u = 0 for constant u) and the lumped mass M (diagonal, the cells'
    areas), so that L u ≈ −M Δu. The points are used as given (clean them first:
    :func:`teleop_vf.field.cleaning.clean`)."""
    surface = build_surface(np.asarray(points, dtype=np.float64), viewpoint=viewpoint)
    return surface.operator.L, sp.diags(surface.operator.mass)
