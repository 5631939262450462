"""Regions Ω1…ΩN of a cloud selected by label, colour or geometry, the free region Ω0 and their
boundaries ∂Ωi (the scan's own open boundary is :mod:`teleop_vf.field.boundary`).

The paper maps each point (p, c) to a behaviour; here a selector picks the points of a region
and the region's behaviour is attached by the caller (``fields``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from teleop_vf.arrays import freeze_fields
from teleop_vf.errors import TeleopVFError
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.creases import check_crease_parameters, crease_mask
from teleop_vf.field.neighbors import knn
from teleop_vf.field.normals import estimate_normals


class RegionError(TeleopVFError, ValueError):
    """A region selection that cannot be used (selects nothing, overlaps another, …)."""


@dataclass(frozen=True)
class LabelSelector:
    """Points whose integer label equals ``label``."""

    label: int

    def mask(self, cloud: PointCloud) -> np.ndarray:
        if cloud.labels is None:
            raise RegionError(f"select by label {self.label}: the cloud has no labels")
        return np.asarray(cloud.labels) == self.label


#: Colour spaces of :class:`ColorSelector`.
COLOR_SPACES = ("rgb", "chroma")
#: Points darker than this (r + g + b, 0–765) have no reliable chromaticity: never selected.
CHROMA_MIN_SUM = 30.0


def chromaticity(colors: np.ndarray) -> np.ndarray:
    """(N, 3) rgb chromaticity (r, g, b) / (r + g + b) of (N, 3) colours; zero for black."""
    c = np.asarray(colors, dtype=np.float64)
    total = c.sum(axis=-1, keepdims=True)
    return np.divide(c, total, out=np.zeros_like(c), where=total > 0)


@dataclass(frozen=True)
class ColorSelector:
    """Points whose RGB colour (0–255) is within Euclidean distance ``tol`` of ``color``.

    With ``space="chroma"`` the distance is between chromaticities (r, g, b) / (r + g + b), so
    ``tol`` is in 0–1 (0.2 separates well-saturated colours): a rendered or photographed colour
    keeps its chromaticity under white light of any brightness, where its RGB value follows the
    shading. Points darker than :data:`CHROMA_MIN_SUM` are then never selected.
    """

    color: tuple[float, float, float]
    tol: float = 30.0
    space: str = "rgb"

    def mask(self, cloud: PointCloud) -> np.ndarray:
        if cloud.colors is None:
            raise RegionError(f"select by colour {list(self.color)}: the cloud has no colours")
        colors = np.asarray(cloud.colors, dtype=np.float64)
        if self.space == "chroma":
            d = chromaticity(colors) - chromaticity(np.asarray(self.color, dtype=np.float64))
            bright = colors.sum(axis=1) >= CHROMA_MIN_SUM
            return bright & (np.einsum("nc,nc->n", d, d) <= self.tol**2)
        if self.space != "rgb":
            raise RegionError(f"select by colour: unknown space {self.space!r} (use rgb or chroma)")
        d = colors - np.asarray(self.color, dtype=np.float64)
        return np.einsum("nc,nc->n", d, d) <= self.tol**2


@dataclass(frozen=True)
class SphereSelector:
    """Points within ``radius`` of ``center``."""

    center: tuple[float, float, float]
    radius: float

    def mask(self, cloud: PointCloud) -> np.ndarray:
        d = np.asarray(cloud.points) - np.asarray(self.center, dtype=np.float64)
        return np.einsum("nc,nc->n", d, d) <= self.radius**2


@dataclass(frozen=True)
class BoxSelector:
    """Points inside the axis-aligned box [min, max]."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]

    def mask(self, cloud: PointCloud) -> np.ndarray:
        p = np.asarray(cloud.points)
        return np.all((p >= np.asarray(self.min)) & (p <= np.asarray(self.max)), axis=1)


@dataclass(frozen=True)
class IndexSelector:
    """Points given by index into the cloud."""

    indices: tuple[int, ...]

    def mask(self, cloud: PointCloud) -> np.ndarray:
        idx = np.asarray(self.indices, dtype=np.int64)
        n = len(cloud)
        if len(idx) and (idx.min() < -n or idx.max() >= n):
            raise RegionError(f"select by index: indices outside 0..{n - 1}")
        m = np.zeros(n, dtype=bool)
        m[idx] = True
        return m


#: Neighbours of the normals a :class:`CreaseSelector` estimates when none are given (as the
#: surface's own normals use).
_CREASE_NORMAL_NEIGHBORS = 16


@dataclass(frozen=True)
class CreaseSelector:
    """Points a spherical tool tip of ``tip_radius`` cannot rest on: concave creases tighter
    than the tip, where another point lies more than ``tolerance`` inside the tip's resting
    sphere, widened by ``margin`` (see :func:`teleop_vf.field.creases.crease_mask`; lengths in the
    cloud's units).

    It needs the surface's outward normals: :func:`segment` passes the ones the fields use;
    without them they are estimated, facing the cloud's viewpoint (or oriented by propagation).
    In a segmentation it takes only the points no other region selects, and none within
    ``clearance`` of them, and it may be empty (a cloud without such creases). The clearance
    lets a tool rest at a region's edge (where guidance stops it inside a target): without
    it, the nearest cloud point to the contact changes from the region to the crease and back
    from one noisy cloud to the next.
    """

    tip_radius: float
    tolerance: float = 0.001
    margin: float = 0.0
    clearance: float = 0.0

    def __post_init__(self) -> None:
        try:
            check_crease_parameters(self.tip_radius, self.tolerance, self.margin, self.clearance)
        except ValueError as e:
            raise RegionError(f"select by crease: {e}") from None

    def mask(self, cloud: PointCloud, normals: np.ndarray | None = None) -> np.ndarray:
        points = np.asarray(cloud.points, dtype=np.float64)
        if len(points) < 3:
            return np.zeros(len(points), dtype=bool)
        if normals is None:
            nb = knn(points, min(_CREASE_NORMAL_NEIGHBORS, len(points) - 1))
            normals = estimate_normals(points, nb, viewpoint=cloud.viewpoint)
        try:
            return crease_mask(
                points,
                normals,
                self.tip_radius,
                tolerance=self.tolerance,
                margin=self.margin,
            )
        except ValueError as e:
            raise RegionError(f"select by crease: {e}") from None


Selector = (
    LabelSelector | ColorSelector | SphereSelector | BoxSelector | IndexSelector | CreaseSelector
)


@dataclass(frozen=True)
class Segmentation:
    """Disjoint regions of a cloud.

    ``region[i]`` is 0 for the free region Ω0 and r for the r-th named region (1-based), in the
    order of ``names``.
    """

    region: np.ndarray  # (N,) int64
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        freeze_fields(self)

    @property
    def count(self) -> int:
        return len(self.names)

    def mask(self, r: int) -> np.ndarray:
        return self.region == r

    def name_of(self, r: int) -> str:
        return "free" if r == 0 else self.names[r - 1]


def segment(
    cloud: PointCloud,
    regions: Sequence[tuple[str, Selector]],
    *,
    normals: np.ndarray | None = None,
) -> Segmentation:
    """Select each named region; unselected points form Ω0. Empty or overlapping selections are
    errors, since a point cannot carry two behaviours.

    Crease regions (:class:`CreaseSelector`, given the cloud's outward ``normals`` when known)
    are derived from the geometry rather than chosen, so they yield: each takes only the points
    no other region selects (a region the user placed in a crease keeps its points), none within
    its ``clearance`` of one, and may be empty."""
    n = len(cloud)
    names = [name for name, _ in regions]
    if len(set(names)) != len(names):
        raise RegionError("region names must be unique")
    region = np.zeros(n, dtype=np.int64)
    chosen = [(r, name, s) for r, (name, s) in enumerate(regions, 1) if not _derived(s)]
    derived = [(r, name, s) for r, (name, s) in enumerate(regions, 1) if _derived(s)]
    for r, name, selector in chosen:
        m = np.asarray(selector.mask(cloud), dtype=bool)
        count = int(m.sum())
        if count == 0:
            raise RegionError(f"region '{name}' selects no points")
        clash = m & (region > 0)
        if clash.any():
            other = names[int(region[clash][0]) - 1]
            raise RegionError(
                f"regions '{other}' and '{name}' overlap in {int(clash.sum())} points"
            )
        region[m] = r
    chosen = region > 0
    for r, _, selector in derived:
        m = np.asarray(selector.mask(cloud, normals), dtype=bool) & ~chosen
        region[clear_of(cloud.points, m, chosen, selector.clearance)] = r
    return Segmentation(region=region, names=tuple(names))


def clear_of(
    points: np.ndarray, mask: np.ndarray, others: np.ndarray, clearance: float
) -> np.ndarray:
    """``mask`` less its points within ``clearance`` of a point of ``others`` (both bool, N):
    how a derived region (the creases) leaves room around the regions a user chose."""
    mask = np.asarray(mask, dtype=bool)
    if not (clearance > 0 and mask.any() and np.any(others)):
        return mask
    from scipy.spatial import cKDTree  # (imported where used: its import is dear)

    gap, _ = cKDTree(points[others]).query(points[mask], k=1, distance_upper_bound=clearance)
    out = mask.copy()
    out[np.flatnonzero(mask)[gap <= clearance]] = False
    return out


def _derived(selector: Selector) -> bool:
    """Whether a selector's region is derived from the geometry (and yields to the others)."""
    return isinstance(selector, CreaseSelector)


def region_boundaries(region: np.ndarray, adjacency: sp.spmatrix) -> np.ndarray:
    """Points next to a point of another region (∂Ωi of every region, Ω0 included).

    ``adjacency`` is the operator's symmetric neighbour graph (its weights matrix), so the
    boundaries are exactly where the solvers couple regions.
    """
    a = sp.coo_matrix(adjacency)
    differ = region[a.row] != region[a.col]
    out = np.zeros(len(region), dtype=bool)
    out[a.row[differ]] = True
    return out


def boundary_of(region: np.ndarray, r: int, adjacency: sp.spmatrix) -> np.ndarray:
    """∂Ωr: points of region r next to a point outside it."""
    inside = region == r
    a = sp.coo_matrix(adjacency)
    crossing = inside[a.row] & ~inside[a.col]
    out = np.zeros(len(region), dtype=bool)
    out[a.row[crossing]] = True
    return out


def conormal_toward(
    points: np.ndarray, normals: np.ndarray, adjacency: sp.spmatrix, inside: np.ndarray
) -> np.ndarray:
    """For points of ``inside`` next to points outside it: the unit tangent direction toward the
    outside neighbours (the outward co-normal of the border); zero elsewhere."""
    a = sp.coo_matrix(adjacency)
    crossing = inside[a.row] & ~inside[a.col]
    r, c, w = a.row[crossing], a.col[crossing], a.data[crossing]
    d = (points[c] - points[r]) * w[:, None]
    acc = np.zeros_like(points)
    np.add.at(acc, r, d)
    acc -= np.einsum("nc,nc->n", acc, normals)[:, None] * normals
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
