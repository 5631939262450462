"""Fixture fields: behaviours of marked regions diffused over the whole surface.

The paper's two experiments (Bilaloglu, Löw, Calinon, "Diffusion-based Virtual Fixtures"):

- a *behaviour field*: one value per region (a contact force, a tangential speed) interpolated
  over the free region Ω0 with Dirichlet values on the region boundaries ∂Ωi and zero Neumann at
  the scan's edge — by Laplace's equation (eq. 4, the smoothest interpolation) or by one heat
  step with t_D = c·h² (eq. 2, a local interpolation whose reach grows with t_D);
- a *guidance field*: an obstacle potential inside each obstacle (heat from u = 1 on its border,
  u(·,0) = 0) whose gradient points outward, and a target potential on Ω0 ∪ ∂Ω_target (u = 1 on
  the target's border, zero Neumann toward obstacles and at the scan's edge) whose gradient leads
  to the nearest target along the surface. Their unit gradients make the guidance flow.

Every result is a frozen value computed in full by its constructor function.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from teleop_vf.arrays import freeze_fields, readonly_contiguous
from teleop_vf.errors import TeleopVFError
from teleop_vf.field.barrier import BAND_SPACINGS, BarrierStats, flow_barrier
from teleop_vf.field.diffusion import DiffusionProblem, SolverCache, heat_log_response
from teleop_vf.field.gradient import TangentGradient
from teleop_vf.field.regions import Segmentation, boundary_of, conormal_toward, region_boundaries
from teleop_vf.field.surface import Surface


class FieldError(TeleopVFError, ValueError):
    """A field that cannot be computed from the given regions and behaviours."""


def unit_vectors(v: np.ndarray, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions and magnitudes of (N, 3) vectors; zero direction where |v| ≤ floor
    (never NaN)."""
    mag = np.linalg.norm(v, axis=1)
    ok = mag > floor
    out = np.zeros_like(v)
    out[ok] = v[ok] / mag[ok, None]
    return out, mag


def tangent_gradient_of(
    gradient: TangentGradient, u: np.ndarray, domain: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) tangent gradient Σ_j c_ij (u_j − u_i) over neighbours j in ``domain`` (all if
    None), as :meth:`TangentGradient.grad`, in one compiled pass: the x, y, z blocks of C share
    their neighbour pattern, so each neighbour is read once for the three components."""
    c = gradient.C
    n = gradient.n
    u = readonly_contiguous(u, np.float64)
    inside = readonly_contiguous(np.ones(n, np.bool_) if domain is None else domain, np.bool_)
    m = c.indptr[n]
    if not _blocks_share_pattern(c, n):
        with np.errstate(all="ignore"):  # callers check for overflow
            return gradient.grad(u) if domain is None else gradient.grad(u, domain=inside)
    return _gradient(c.indptr[: n + 1], c.indices[:m], c.data.reshape(3, m), u, inside)


_SHARED_PATTERN: dict[int, tuple[weakref.ref, bool]] = {}


def _blocks_share_pattern(c: sp.csr_matrix, n: int) -> bool:
    """Whether the three (N-row) blocks of C have the same neighbours, checked once per C."""
    seen = _SHARED_PATTERN.get(id(c))
    if seen is not None and seen[0]() is c:
        return seen[1]
    m = c.indptr[n]
    shared = bool(
        c.nnz == 3 * m
        and np.array_equal(c.indptr[n:] - m, c.indptr[: 2 * n + 1])
        and np.array_equal(c.indices[:m], c.indices[m : 2 * m])
        and np.array_equal(c.indices[:m], c.indices[2 * m :])
    )
    for key in [k for k, (ref, _) in _SHARED_PATTERN.items() if ref() is None]:
        del _SHARED_PATTERN[key]
    _SHARED_PATTERN[id(c)] = (weakref.ref(c), shared)
    return shared


@numba.njit(cache=True)
def _gradient(indptr, indices, data, u, inside):  # pragma: no cover - compiled
    """Point i: row i of each block (``data`` (3, nnz per block)) against the same neighbours."""
    n = len(u)
    out = np.empty((n, 3))
    for i in range(n):
        ui = u[i]
        gx = 0.0
        gy = 0.0
        gz = 0.0
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if inside[j]:
                d = u[j] - ui
                gx += data[0, e] * d
                gy += data[1, e] * d
                gz += data[2, e] * d
        out[i, 0] = gx
        out[i, 1] = gy
        out[i, 2] = gz
    return out


@dataclass(frozen=True)
class BehaviourField:
    """A scalar behaviour diffused over the surface.

    ``value`` holds each region's own value inside it and the interpolation over Ω0;
    ``gradient`` is its tangent gradient. ``unconstrained`` marks free points in components that
    no region touches: they hold ``fallback`` (by default the smallest region value — the
    gentlest force, the slowest speed).
    """

    value: np.ndarray  # (N,)
    gradient: np.ndarray  # (N, 3)
    method: str  # "laplace" | "heat"
    time: float | None  # t_D of the heat step
    unconstrained: np.ndarray  # (N,) bool
    fallback: float

    def __post_init__(self) -> None:
        freeze_fields(self)


def behaviour_field(
    surface: Surface,
    segmentation: Segmentation,
    values: Sequence[float],
    *,
    method: str = "laplace",
    heat_time_factor: float = 1.0,
    fallback: float | None = None,
    cache: SolverCache | None = None,
) -> BehaviourField:
    """Interpolate one value per region over the free region (see module docstring).

    The heat variant diffuses each region's border separately, u_r = 1 on ∂Ω_r and 0 on the
    other borders, all as columns of one factorization, and takes the normalised average
    Σ_r g_r u_r / Σ_r u_r (computed from log u_r, so it stays defined where u underflows).
    """
    g = np.asarray(values, dtype=np.float64)
    if len(g) != segmentation.count:
        raise FieldError(f"{len(g)} values for {segmentation.count} regions")
    if segmentation.count == 0:
        raise FieldError("no region with a value: nothing to diffuse (no Dirichlet region)")
    if not np.all(np.isfinite(g)):
        raise FieldError("region values must be finite")
    if method not in ("laplace", "heat"):
        raise FieldError(f"unknown interpolation '{method}' (use laplace or heat)")
    cache = cache if cache is not None else SolverCache()
    region = segmentation.region
    op = surface.operator
    inside = region > 0
    dirichlet = inside & region_boundaries(region, op.weights)
    domain = ~inside | dirichlet
    fallback = float(np.min(g)) if fallback is None else float(fallback)
    g_at = np.zeros(len(region))
    g_at[inside] = g[region[inside] - 1]

    if method == "laplace":
        time = None
        solver = cache.get(op, DiffusionProblem(domain, dirichlet, None))
        value = solver.solve(values=g_at, fallback=fallback)
        unconstrained = solver.unconstrained.copy()
    else:
        time = heat_time_factor * surface.spacing**2
        columns = np.zeros((len(region), segmentation.count))
        columns[dirichlet, region[dirichlet] - 1] = 1.0
        log_u = heat_log_response(op, domain, dirichlet, columns, time, cache=cache)
        top = np.max(log_u, axis=1)
        unconstrained = domain & ~np.isfinite(top)
        weights = np.exp(log_u - np.where(np.isfinite(top), top, 0.0)[:, None])
        weights[unconstrained] = 0.0
        total = weights.sum(axis=1)
        value = np.divide(weights @ g, total, out=np.full(len(region), fallback), where=total > 0)
    value = np.where(inside, g_at, value)
    gradient = tangent_gradient_of(surface.gradient, value)
    if not (np.all(np.isfinite(value)) and np.all(np.isfinite(gradient))):
        raise FieldError("region values too large: the field or its gradient overflows float64")
    return BehaviourField(
        value=value,
        gradient=gradient,
        method=method,
        time=time,
        unconstrained=unconstrained & ~inside,
        fallback=fallback,
    )


@dataclass(frozen=True)
class GuidanceField:
    """Target pull and obstacle push on the surface.

    ``target_log_potential`` is log u of the target heat step (finite wherever a target is
    reachable along the surface, −inf elsewhere) and ``target_potential`` = u (it underflows to
    0 far from targets; the flow does not). ``flow`` is a unit tangent direction per point:
    toward the nearest target on Ω0, outward inside obstacles, zero inside targets and where no
    target is reachable (``unreached``). It never points into an obstacle or off the scan's
    edge, and within ``barrier.band`` of an obstacle its straight run keeps ``barrier.clearance``
    from every obstacle point (:func:`~teleop_vf.field.barrier.flow_barrier`); it is finite
    everywhere.
    ``strength`` is |∇ log u|·h, the gradient's magnitude kept apart from its direction.
    """

    target_potential: np.ndarray  # (N,)
    target_log_potential: np.ndarray  # (N,)
    obstacle_potential: np.ndarray  # (N,)
    gradient: np.ndarray  # (N, 3) tangent gradient of the target potential
    flow: np.ndarray  # (N, 3)
    strength: np.ndarray  # (N,)
    obstacle: np.ndarray  # (N,) bool
    target: np.ndarray  # (N,) bool
    unreached: np.ndarray  # (N,) bool
    time: float
    barrier: BarrierStats | None = None

    def __post_init__(self) -> None:
        freeze_fields(self)


def guidance_field(
    surface: Surface,
    segmentation: Segmentation,
    roles: Sequence[str],
    *,
    heat_time_factor: float = 1.0,
    cache: SolverCache | None = None,
    barrier_spacings: float = BAND_SPACINGS,
) -> GuidanceField:
    """Obstacle and target potentials by one heat step each (t_D = c·h²) and their flow, with
    the flow barrier in a band of ``barrier_spacings``·h around obstacles (0: none)."""
    if len(roles) != segmentation.count:
        raise FieldError(f"{len(roles)} roles for {segmentation.count} regions")
    bad = [r for r in roles if r not in ("obstacle", "target")]
    if bad:
        raise FieldError(f"unknown role '{bad[0]}' (use obstacle or target)")
    if "target" not in roles:
        raise FieldError("guidance needs at least one target region (no Dirichlet region)")
    cache = cache if cache is not None else SolverCache()
    op = surface.operator
    region = segmentation.region
    role_of = np.array(["free", *roles])
    obstacle = role_of[region] == "obstacle"
    target = role_of[region] == "target"
    free = region == 0
    time = heat_time_factor * surface.spacing**2

    # Target potential on Ω0 ∪ ∂Ω_target: u = 1 on the target's border, zero Neumann elsewhere.
    target_border = target & boundary_of(target.astype(np.int64), 1, op.weights)
    domain_t = free | target_border
    log_t = heat_log_response(
        op, domain_t, target_border, target_border[:, None] * 1.0, time, cache=cache
    )[:, 0]
    reach_t = np.isfinite(log_t)
    g_t = tangent_gradient_of(
        surface.gradient, np.where(reach_t, log_t, 0.0), domain=domain_t & reach_t
    )

    # Obstacle potential inside each obstacle: u = 1 on its border, u(·,0) = 0 inside.
    log_o = np.full(len(region), -np.inf)
    if obstacle.any():
        obstacle_border = obstacle & boundary_of(obstacle.astype(np.int64), 1, op.weights)
        if obstacle_border.any():
            log_o = heat_log_response(
                op, obstacle, obstacle_border, obstacle_border[:, None] * 1.0, time, cache=cache
            )[:, 0]
    reach_o = np.isfinite(log_o)
    g_o = tangent_gradient_of(
        surface.gradient, np.where(reach_o, log_o, 0.0), domain=obstacle & reach_o
    )

    # Zero Neumann made exact for the flow: on Ω0 no component toward an obstacle, and nowhere
    # a component off the scan's edge.
    toward_obstacle = conormal_toward(surface.points, surface.normals, op.weights, ~obstacle)
    unreached = free & ~reach_t
    flow, mag = _flow(
        g_t,
        g_o,
        free,
        obstacle,
        np.ascontiguousarray(toward_obstacle, dtype=np.float64),
        np.ascontiguousarray(surface.edge.outward, dtype=np.float64),
        np.ascontiguousarray(surface.edge.mask, dtype=np.bool_),
        unreached | target,
        1e-12 / surface.spacing,
    )
    stats = None
    if barrier_spacings > 0:
        flow, stats = flow_barrier(
            surface.points,
            surface.normals,
            flow,
            obstacle,
            free,
            barrier_spacings * surface.spacing,
        )
    flow[~np.isfinite(flow).all(axis=1)] = 0.0
    u_t = np.exp(log_t)
    return GuidanceField(
        target_potential=u_t,
        target_log_potential=log_t,
        obstacle_potential=np.exp(log_o),
        gradient=tangent_gradient_of(surface.gradient, u_t, domain=domain_t),
        flow=flow,
        strength=mag * surface.spacing,
        obstacle=obstacle,
        target=target,
        unreached=unreached,
        time=time,
        barrier=stats,
    )


@numba.njit(cache=True)
def _flow(g_t, g_o, free, obstacle, toward, outward, edge, still, floor):  # pragma: no cover
    """Per point: the target gradient on Ω0, the obstacle gradient inside obstacles, without a
    positive component toward an obstacle (on Ω0) or off the edge (each removed where positive),
    then unit direction and magnitude as :func:`unit_vectors`; direction 0 where ``still``."""
    n = len(free)
    flow = np.zeros((n, 3))
    mag = np.zeros(n)
    for i in range(n):
        if free[i]:
            x, y, z = g_t[i, 0], g_t[i, 1], g_t[i, 2]
            a = x * toward[i, 0] + y * toward[i, 1] + z * toward[i, 2]
            if a > 0:
                x, y, z = x - a * toward[i, 0], y - a * toward[i, 1], z - a * toward[i, 2]
        elif obstacle[i]:
            x, y, z = g_o[i, 0], g_o[i, 1], g_o[i, 2]
        else:
            continue
        if edge[i]:
            a = x * outward[i, 0] + y * outward[i, 1] + z * outward[i, 2]
            if a > 0:
                x, y, z = x - a * outward[i, 0], y - a * outward[i, 1], z - a * outward[i, 2]
        m = np.sqrt(x * x + y * y + z * z)
        mag[i] = m
        if m > floor and not still[i]:
            flow[i, 0] = x / m
            flow[i, 1] = y / m
            flow[i, 2] = z / m
    return flow, mag


@dataclass(frozen=True)
class GeodesicDistance:
    """Distance along the surface to a source set, by the heat method (Crane, Weischedel and
    Wardetzky 2013, "Geodesics in Heat"). ``unreached`` marks domain points with no path to the
    source (their distance is +inf); points outside the domain are +inf too."""

    distance: np.ndarray  # (N,)
    gradient: np.ndarray  # (N, 3), unit where defined
    unreached: np.ndarray  # (N,) bool
    time: float

    def __post_init__(self) -> None:
        freeze_fields(self)


def geodesic_distance(
    surface: Surface,
    source: np.ndarray,
    *,
    domain: np.ndarray | None = None,
    heat_time_factor: float = 1.0,
    cache: SolverCache | None = None,
) -> GeodesicDistance:
    """The heat method on the cloud: (i) one heat step from the source, u; (ii) the unit field
    X = −∇u/|∇u| (from ∇ log u, so it survives the underflow far away); (iii) the Poisson problem
    L φ = ∇·X with φ = 0 on the source. The divergence is the one of the operator's own edges,
    (∇·X)_i = −Σ_j w_ij (p_j − p_i)·(X_i + X_j)/2, so that ∇·∇φ = −Lφ for linear φ."""
    source = np.asarray(source, dtype=bool)
    if not source.any():
        raise FieldError("geodesic distance needs a non-empty source set")
    domain = np.ones(len(source), dtype=bool) if domain is None else np.asarray(domain, bool)
    cache = cache if cache is not None else SolverCache()
    op = surface.operator
    source = source & domain
    time = heat_time_factor * surface.spacing**2
    log_u = heat_log_response(op, domain, source, source[:, None] * 1.0, time, cache=cache)[:, 0]
    reach = np.isfinite(log_u)
    x, _ = unit_vectors(-surface.gradient.grad(np.where(reach, log_u, 0.0), domain=reach))
    w = op.weights.tocoo()
    inside = reach[w.row] & reach[w.col]
    r, c, wt = w.row[inside], w.col[inside], w.data[inside]
    e = surface.points[c] - surface.points[r]
    flux = wt * 0.5 * np.einsum("nc,nc->n", e, x[r] + x[c])
    b = np.bincount(r, weights=flux, minlength=len(source))
    solver = cache.get(op, DiffusionProblem(reach, source & reach, None))
    phi = solver.solve(values=np.zeros(len(source)), source=-b, fallback=np.inf)
    phi = np.where(reach & ~solver.unconstrained, phi, np.inf)
    grad, _ = unit_vectors(
        surface.gradient.grad(np.where(np.isfinite(phi), phi, 0.0), domain=np.isfinite(phi))
    )
    return GeodesicDistance(distance=phi, gradient=grad, unreached=domain & ~reach, time=time)
