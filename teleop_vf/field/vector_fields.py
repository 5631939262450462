"""Direction and tool-axis fields: tangent directions of marked regions diffused over the surface.

A *direction field* carries one direction per region (a vector in the cloud's frame, projected
onto each region point's tangent plane) over the free region Ω0 by the vector heat method (Sharp,
Soliman & Crane 2019, "The Vector Heat Method"): the unit tangent data on the regions' borders
∂Ωi are diffused under the connection Laplacian (:mod:`teleop_vf.field.connection`), which
carries them along the surface as parallel transport does, and the scalar indicator of the same
borders is diffused under the scalar operator of the same edges, as the scalar fields do
(:mod:`teleop_vf.field.scalar_fields`): one heat step (M + t L∇) X = M X0 with t = c·h²
(``heat``), or the steady L∇ X = 0 (``laplace``), with Dirichlet data on ∂Ωi by elimination and
zero Neumann at the border of Ω0 ∪ ∂Ωi. The direction is X/|X|; the *confidence* |X|/φ is in
[0, 1] (the transport only turns what the scalar step carries: discrete Kato inequality), 1 where
the regions agree and low where their directions cancel. For ``laplace`` φ = 1.

A *tool-axis field* (orientation) carries one tilt θ per region, the angle of an axisymmetric
tool's axis from −n, diffused as a scalar (:func:`teleop_vf.field.scalar_fields.behaviour_field`),
and a tilt direction t with its confidence c (a direction field by the vector heat method, or
another field's flow or direction); the axis, pointing from the flange out through the tip, is

    a = −cos θ_eff n + sin θ_eff t,    θ_eff = θ · clip(c / TILT_CONFIDENCE, 0, 1),

which leans the tip toward t and fades to upright where the tilt direction is uncertain, so that
a stays continuous where directions cancel or a flow stops.

The transport follows the smoothed normals (:func:`teleop_vf.field.connection.smoothed_normals`),
which drop depth noise that would otherwise turn the transported vectors at random; directions
and axes are then expressed against the surface's own normals n, as every other field's
gradient and flow (a·(−n) = cos θ_eff). Results are frozen, computed in full by their
constructor functions, and finite everywhere: points no direction reaches have direction 0 and
confidence 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from teleop_vf.arrays import freeze_fields
from teleop_vf.field.connection import (
    Connection,
    connection,
    smoothed_normals,
    to_complex,
    to_world,
)
from teleop_vf.field.diffusion import DiffusionProblem, SolverCache, heat_transport_response
from teleop_vf.field.regions import Segmentation, region_boundaries
from teleop_vf.field.scalar_fields import FieldError, behaviour_field, tangent_gradient_of
from teleop_vf.field.surface import Surface

#: How a direction or a tilt is interpolated: one heat step, or the steady Laplace problem.
Diffusion = Literal["heat", "laplace"]
DIFFUSIONS: tuple[Diffusion, ...] = get_args(Diffusion)
#: A region point whose direction's tangent part is shorter than this fraction of it (the
#: direction is within 0.06° of the normal there) gives no datum.
DEGENERATE = 1e-3
#: |X|/φ below this: the directions that arrive cancel to rounding; direction 0.
CANCELLED = 1e-12
#: Confidence of the tilt direction from which the whole tilt is applied.
TILT_CONFIDENCE = 0.5
#: Tilts must lie in [0, MAX_TILT_DEG).
MAX_TILT_DEG = 90.0


@dataclass(frozen=True)
class DirectionField:
    """Region directions diffused over the surface (see module docstring).

    ``direction`` is a unit tangent of the surface's normals, 0 where nothing arrives or the
    arriving directions cancel; ``confidence`` = |X|/φ in [0, 1] (1 inside the regions) and
    ``gradient`` its tangent gradient. ``unreached`` marks free points no region's direction
    reaches (in a component without a region, or beyond where heat arrives); they hold
    direction 0 and confidence 0. ``transport_normals`` are the normals the transport used, and
    ``dropped`` the edges it left out as joining two sheets.
    """

    direction: np.ndarray  # (N, 3)
    confidence: np.ndarray  # (N,)
    gradient: np.ndarray  # (N, 3)
    unreached: np.ndarray  # (N,) bool
    transport_normals: np.ndarray  # (N, 3)
    method: Diffusion
    time: float | None
    dropped: int

    def __post_init__(self) -> None:
        freeze_fields(self)


def _check_method(method: str) -> None:
    if method not in DIFFUSIONS:
        raise FieldError(f"unknown diffusion '{method}' (use heat or laplace)")


def _unit_tangents(v: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) vectors projected onto the planes of ``normals`` and made unit, and the length of
    the projection (direction 0 where it is 0)."""
    t = v - np.einsum("nc,nc->n", v, normals)[:, None] * normals
    size = np.linalg.norm(t, axis=1)
    out = np.zeros_like(t)
    ok = size > 0
    out[ok] = t[ok] / size[ok, None]
    return out, size


def direction_field(
    surface: Surface,
    segmentation: Segmentation,
    directions: Sequence[Sequence[float]] | np.ndarray,
    *,
    method: Diffusion = "heat",
    heat_time_factor: float = 1.0,
    transport_normals: np.ndarray | None = None,
    cache: SolverCache | None = None,
) -> DirectionField:
    """Diffuse one direction per region (``directions`` (R, 3), the cloud's frame) over the free
    region (see module docstring). ``transport_normals``: the normals the transport follows
    (default :func:`~teleop_vf.field.connection.smoothed_normals`). ``cache`` shares
    factorizations with the other fields of the cloud."""
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape != (segmentation.count, 3):
        raise FieldError(f"{len(d)} directions for {segmentation.count} regions")
    if segmentation.count == 0:
        raise FieldError("no region with a direction: nothing to diffuse (no Dirichlet region)")
    if not np.all(np.isfinite(d)):
        raise FieldError("region directions must be finite")
    zero = np.flatnonzero(np.linalg.norm(d, axis=1) == 0)
    if len(zero):
        raise FieldError(f"region '{segmentation.names[zero[0]]}': its direction is zero")
    _check_method(method)
    cache = cache if cache is not None else SolverCache()
    if transport_normals is None:
        transport_normals = smoothed_normals(surface, cache=cache)
    conn = connection(surface, transport_normals)
    region = segmentation.region
    inside = region > 0
    given = np.zeros((len(region), 3))
    given[inside] = d[region[inside] - 1]

    # Data: each region point's direction in its transport tangent plane, made unit.
    datum, along = _unit_tangents(given, conn.normals)
    usable = inside & (along > DEGENERATE * np.linalg.norm(given, axis=1))
    counts = np.bincount(region[usable], minlength=segmentation.count + 1)
    empty = np.flatnonzero(counts[1:] == 0)
    if len(empty):
        raise FieldError(
            f"region '{segmentation.names[empty[0]]}': its direction is along the surface normal "
            "at every point (no tangent part to diffuse)"
        )
    z0 = np.where(usable, to_complex(datum, conn.frames), 0.0)
    dirichlet = usable & region_boundaries(region, surface.operator.weights)
    domain = ~inside | dirichlet
    time = heat_time_factor * surface.spacing**2 if method == "heat" else None
    ratio, reached = _diffuse(conn, domain, dirichlet, z0, time, cache)

    # Unit directions where something arrives, in the surface's own tangent planes; the regions
    # keep their own direction.
    confidence = np.clip(np.abs(ratio), 0.0, 1.0)
    moving = reached & (confidence > CANCELLED)
    transported = np.zeros(len(region), dtype=np.complex128)
    transported[moving] = ratio[moving] / np.abs(ratio[moving])
    direction, size = _unit_tangents(to_world(transported, conn.frames), surface.normals)
    own, own_size = _unit_tangents(given, surface.normals)
    keep_own = inside & (own_size > DEGENERATE * np.linalg.norm(given, axis=1))
    direction[inside] = np.where(keep_own[inside, None], own[inside], 0.0)
    confidence = np.where(inside, keep_own.astype(np.float64), np.where(size > 0, confidence, 0.0))
    direction[~inside & (confidence == 0)] = 0.0
    return DirectionField(
        direction=direction,
        confidence=confidence,
        gradient=tangent_gradient_of(surface.gradient, confidence),
        unreached=~inside & ~reached,
        transport_normals=conn.normals,
        method=method,
        time=time,
        dropped=conn.dropped,
    )


def _diffuse(
    conn: Connection,
    domain: np.ndarray,
    dirichlet: np.ndarray,
    z0: np.ndarray,
    time: float | None,
    cache: SolverCache,
) -> tuple[np.ndarray, np.ndarray]:
    """X/φ (complex, N) of the data ``z0`` on ``dirichlet`` by one heat step of ``time`` (None:
    the steady problem, where φ = 1 wherever a region reaches), and where it is defined."""
    if time is not None:
        ratio, log_phi = heat_transport_response(
            conn.operator, domain, dirichlet, z0, time, conn.phase, cache=cache
        )
        return ratio, domain & np.isfinite(log_phi)
    solver = cache.get(conn.operator, DiffusionProblem(domain, dirichlet, None), conn.phase)
    return solver.solve(values=z0), domain & ~solver.unconstrained


@dataclass(frozen=True)
class OrientationField:
    """Tool axes of an axisymmetric tool over the surface (see module docstring).

    ``tool_axis`` is unit, at the angle ``tilt`` (degrees, the applied θ_eff) from −n (the
    surface's normals) and leaning toward ``tilt_direction`` (a unit tangent, 0 where there is
    none); ``diffused_tilt`` is θ before the fade and
    ``tilt_confidence`` the confidence c of the tilt direction; ``gradient`` is the tangent
    gradient of ``tilt``. ``unconstrained`` marks free points no region reaches (their tilt is
    the smallest region tilt). ``direction`` is the tilt direction's own field when the regions
    gave it.
    """

    tool_axis: np.ndarray  # (N, 3)
    tilt: np.ndarray  # (N,) degrees
    diffused_tilt: np.ndarray  # (N,) degrees
    tilt_direction: np.ndarray  # (N, 3)
    tilt_confidence: np.ndarray  # (N,)
    gradient: np.ndarray  # (N, 3)
    unconstrained: np.ndarray  # (N,) bool
    method: Diffusion
    time: float | None
    direction: DirectionField | None = None

    def __post_init__(self) -> None:
        freeze_fields(self)


def tool_axis(
    normals: np.ndarray, tilt_deg: np.ndarray, direction: np.ndarray, confidence: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unit axis a = −cos θ_eff n + sin θ_eff t (module docstring) of per-point tilts
    (degrees) toward ``direction`` with its ``confidence``: (axis, θ_eff in degrees, t), t the
    direction projected onto the planes of ``normals`` and made unit (0 where it has no tangent
    part; the tilt is 0 there)."""
    normals = np.asarray(normals, dtype=np.float64)
    t, size = _unit_tangents(np.asarray(direction, dtype=np.float64), normals)
    fade = np.clip(np.asarray(confidence, dtype=np.float64) / TILT_CONFIDENCE, 0.0, 1.0)
    fade = np.where(size > DEGENERATE, fade, 0.0)
    theta = np.radians(np.asarray(tilt_deg, dtype=np.float64)) * fade
    axis = -np.cos(theta)[:, None] * normals + np.sin(theta)[:, None] * t
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis, np.degrees(theta), np.where(size[:, None] > DEGENERATE, t, 0.0)


def orientation_field(
    surface: Surface,
    segmentation: Segmentation,
    tilt_deg: Sequence[float],
    *,
    directions: Sequence[Sequence[float] | None] | None = None,
    tilt_direction: np.ndarray | None = None,
    tilt_confidence: np.ndarray | None = None,
    method: Diffusion = "laplace",
    heat_time_factor: float = 1.0,
    cache: SolverCache | None = None,
) -> OrientationField:
    """Tilts per region (degrees in [0, 90)) diffused by ``method`` as a scalar, and the tool
    axes leaning along a tilt direction: either ``directions`` (one per region, None for a
    region that gives none, which is then free for the direction's diffusion; every tilted
    region needs one), diffused by the vector heat method (:func:`direction_field`, whose
    confidence stays a measure of agreement between the regions: the steady field's magnitude
    also decays with the surface's curvature), or ``tilt_direction`` (N, 3) with
    ``tilt_confidence`` (N,; default 1 where the direction is not 0), e.g. a guidance flow or a
    direction field. ``heat_time_factor`` is both heat steps' c in t = c·h²."""
    tilt = np.asarray(tilt_deg, dtype=np.float64)
    if tilt.shape != (segmentation.count,):
        raise FieldError(f"{len(tilt)} tilts for {segmentation.count} regions")
    if not np.all(np.isfinite(tilt)) or np.any((tilt < 0) | (tilt >= MAX_TILT_DEG)):
        raise FieldError(f"tilts must lie in [0, {MAX_TILT_DEG:g}) degrees, got {tilt.tolist()}")
    _check_method(method)
    if (directions is None) == (tilt_direction is None):
        raise FieldError("a tilt direction is needed: per-region directions or a direction field")
    cache = cache if cache is not None else SolverCache()
    scalar = behaviour_field(
        surface,
        segmentation,
        tilt,
        method=method,
        heat_time_factor=heat_time_factor,
        cache=cache,
    )
    dfield = None
    if directions is not None:
        if len(directions) != segmentation.count:
            raise FieldError(f"{len(directions)} directions for {segmentation.count} regions")
        given = [d is not None for d in directions]
        bare = [n for n, g, t in zip(segmentation.names, given, tilt) if not g and t > 0]
        if bare:
            raise FieldError(f"region '{bare[0]}': a tilted region needs a tilt direction")
        # Regions without a direction are free points of the direction's diffusion.
        code = np.zeros(segmentation.count + 1, dtype=np.int64)
        code[1:][given] = np.arange(1, sum(given) + 1)
        sub = Segmentation(
            code[segmentation.region],
            tuple(n for n, g in zip(segmentation.names, given) if g),
        )
        dfield = direction_field(
            surface,
            sub,
            [d for d in directions if d is not None],
            method="heat",
            heat_time_factor=heat_time_factor,
            cache=cache,
        )
        tilt_direction, tilt_confidence = dfield.direction, dfield.confidence
    else:
        tilt_direction = np.asarray(tilt_direction, dtype=np.float64)
        if tilt_direction.shape != surface.points.shape:
            raise FieldError(f"the tilt direction must be (N, 3), got {tilt_direction.shape}")
        if tilt_confidence is None:
            tilt_confidence = (np.linalg.norm(tilt_direction, axis=1) > 0).astype(np.float64)
    tilt_confidence = np.asarray(tilt_confidence, dtype=np.float64)
    if not (np.all(np.isfinite(tilt_direction)) and np.all(np.isfinite(tilt_confidence))):
        raise FieldError("the tilt direction and its confidence must be finite")
    axis, applied, t = tool_axis(surface.normals, scalar.value, tilt_direction, tilt_confidence)
    return OrientationField(
        tool_axis=axis,
        tilt=applied,
        diffused_tilt=scalar.value,
        tilt_direction=t,
        tilt_confidence=np.clip(tilt_confidence, 0.0, 1.0),
        gradient=tangent_gradient_of(surface.gradient, applied),
        unconstrained=scalar.unconstrained,
        method=method,
        time=scalar.time,
        direction=dfield,
    )
