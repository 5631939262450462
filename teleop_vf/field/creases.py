"""Where a spherical tool tip cannot rest on a cloud: concave creases tighter than the tip.

A sphere of radius r resting on the surface at point p (outward unit normal n) has its centre
at c = p + r·n. Where the surface folds more tightly than r, that sphere reaches through the
surface elsewhere: other cloud points lie inside it. A tip led there touches both sides at
once, and a force regulated along one normal is not regulated along the other (on the bunny's
head–back crease such contacts measured impacts of 150–250 N). :func:`tip_penetration` measures
how deep the nearest other point lies inside each resting sphere; :func:`crease_mask` marks the
points where that depth exceeds a tolerance, widened by a margin, so that a fixture can treat
them as a forbidden region and keep the tip off them.

The test is exact on a clean surface: on a plane or a convex surface no point lies inside a
resting sphere; inside a cylinder of radius R every point does when R < r and none when
R ≥ r; in a V-groove of opening angle θ the points within r/tan(θ/2) of the apex do. A camera's
cloud has depth noise of the order of a millimetre, which reads as penetration wherever a point
lies a little below its neighbours; the tip does not resolve it, so the points are first
moved along their normals onto their neighbours' mean plane (one smoothing step at the scale of
the spacing) before the spheres are placed.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from teleop_vf.field.neighbors import knn

#: Neighbours of the smoothing step (:func:`smooth_along_normals`).
SMOOTHING_NEIGHBORS = 8
#: Fewer points than this joined together are noise, not a crease (:func:`_without_specks`).
MIN_CREASE_POINTS = 4


def _check(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.ascontiguousarray(points, dtype=np.float64)
    n = np.ascontiguousarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise ValueError(f"points and normals must both be (N, 3), got {p.shape} and {n.shape}")
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise ValueError("points and normals must be finite")
    return p, n


def _positive(value: float, name: str, *, zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise ValueError(f"{name} must be {'non-negative' if zero else 'positive'}, got {value!r}")
    return v


#: The parameters of a crease rule, by their names in a field spec.
CREASE_PARAMETERS = ("tip_radius", "tolerance", "margin", "clearance")


def check_crease_parameters(
    tip_radius: float,
    tolerance: float,
    margin: float = 0.0,
    clearance: float = 0.0,
    *,
    names: tuple[str, str, str, str] = CREASE_PARAMETERS,
) -> None:
    """Raise a one-line ValueError unless r > 0, 0 ≤ tolerance < r and margin, clearance ≥ 0
    (all finite). ``names`` are the four parameters' names in the caller's language (a spec's
    ``tip_radius`` is a scenario's ``crease_radius``)."""
    r_name, t_name, m_name, c_name = names
    values = (tip_radius, tolerance, margin, clearance)
    for name, value in zip(names, values):
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not tip_radius > 0:
        raise ValueError(f"{r_name} must be positive, got {tip_radius!r}")
    if not 0 <= tolerance < tip_radius:
        raise ValueError(f"{t_name} must be in [0, {r_name}), got {tolerance!r}")
    if margin < 0:
        raise ValueError(f"{m_name} must not be negative, got {margin!r}")
    if clearance < 0:
        raise ValueError(f"{c_name} must not be negative, got {clearance!r}")


def smooth_along_normals(
    points: np.ndarray, normals: np.ndarray, k: int = SMOOTHING_NEIGHBORS
) -> np.ndarray:
    """Each point moved along its unit normal onto the mean plane of its ``k`` nearest
    neighbours: p + mean_j((p_j − p)·n) n. Removes depth noise at the spacing's scale and
    leaves planes unchanged (tangential positions are kept, so the sampling does not drift)."""
    p, n = _check(points, normals)
    if k < 1 or len(p) < 2:
        return p.copy()
    nb = knn(p, min(k, len(p) - 1))
    offset = np.einsum("nkc,nc->n", p[nb.index] - p[:, None, :], n) / nb.k
    return p + offset[:, None] * n


def tip_penetration(
    points: np.ndarray,
    normals: np.ndarray,
    tip_radius: float,
    *,
    smoothing: int = SMOOTHING_NEIGHBORS,
) -> np.ndarray:
    """(N,) how deep (m) the nearest other cloud point lies inside the sphere of ``tip_radius``
    resting on the surface at each point (centre p + r·n, ``normals`` unit and outward, toward
    the side the tool comes from): r − min_q |q − c|, in [0, r] (the point itself lies on its
    sphere). ``smoothing`` neighbours for :func:`smooth_along_normals` first (0: none)."""
    r = _positive(tip_radius, "tip_radius")
    p, n = _check(points, normals)
    if len(p) == 0:
        return np.zeros(0)
    p = smooth_along_normals(p, n, smoothing) if smoothing > 0 else p
    from scipy.spatial import cKDTree  # (imported where used: its import is dear)

    distance, _ = cKDTree(p).query(p + r * n, k=1, workers=-1)
    return np.clip(r - distance, 0.0, r)


def crease_mask(
    points: np.ndarray,
    normals: np.ndarray,
    tip_radius: float,
    *,
    tolerance: float = 0.001,
    margin: float = 0.0,
    smoothing: int = SMOOTHING_NEIGHBORS,
) -> np.ndarray:
    """(N,) bool: the points a tip of ``tip_radius`` cannot rest on — where another point lies
    more than ``tolerance`` inside its resting sphere (:func:`tip_penetration`), in groups of
    at least :data:`MIN_CREASE_POINTS` (fewer are depth noise) — and every point within
    ``margin`` (m, straight-line) of one, so that an approaching tip is stopped before it
    touches the far side. All lengths in the cloud's units."""
    check_crease_parameters(tip_radius, tolerance, margin)
    r, tol, grow = float(tip_radius), float(tolerance), float(margin)
    p, n = _check(points, normals)
    core = _without_specks(p, tip_penetration(p, n, r, smoothing=smoothing) > tol)
    if grow == 0.0 or not core.any():
        return core
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(p[core]).query(p, k=1, distance_upper_bound=grow * (1 + 1e-12))
    return core | (distance <= grow)


def _without_specks(points: np.ndarray, core: np.ndarray) -> np.ndarray:
    """``core`` less its specks: groups of fewer than :data:`MIN_CREASE_POINTS` points joined
    by nearest-neighbour links (:data:`SMOOTHING_NEIGHBORS`). A crease the tip cannot follow
    is a band of points; a point just past the tolerance among others just below it is depth
    noise, which comes and goes from one cloud to the next (on the camera's view of the bunny,
    about 20 such single points per cloud, each widened by the margin into a blob that could
    appear in front of a moving tool)."""
    m = int(core.sum())
    if m == 0 or MIN_CREASE_POINTS <= 1 or len(points) < 2:
        return core
    nb = knn(points, min(SMOOTHING_NEIGHBORS, len(points) - 1))
    rows = np.repeat(np.arange(len(points)), nb.k)
    cols = nb.index.ravel()
    both = core[rows] & core[cols]
    where = np.cumsum(core) - 1  # index among the core points
    graph = sp.coo_matrix(
        (np.ones(int(both.sum())), (where[rows[both]], where[cols[both]])), shape=(m, m)
    )
    from scipy.sparse.csgraph import connected_components  # (imported where used)

    _, label = connected_components(graph, directed=False)
    big = np.bincount(label)[label] >= MIN_CREASE_POINTS
    out = core.copy()
    out[np.flatnonzero(core)[~big]] = False
    return out
