"""Steady Laplace and backward-Euler heat solves against exact solutions, and the solver's
contracts (Dirichlet values held, maximum principle, factorization reuse, unconstrained
components, continuation beyond the float64 underflow, the CHOLMOD and SuperLU backends).

Tolerances are derived from the spacing h of the sampling; each constant C is stated.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import (
    fibonacci_sphere,
    hemisphere,
    noisy,
    planar_grid,
    random_plane,
    random_sphere,
    sphere_theta,
    strip,
    two_patches,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import k0

from teleop_vf.field.diffusion import (
    BACKEND_ENV,
    DiffusionError,
    DiffusionProblem,
    NotPositiveDefinite,
    SolverCache,
    build_solver,
    cholmod_available,
    factor,
    heat_log_response,
)
from teleop_vf.field.surface import build_surface

_CACHE: dict[str, tuple] = {}


def cached(name, make):
    """Build (cloud, surface) once per session: surfaces are the slow part of these tests."""
    if name not in _CACHE:
        cloud = make()
        _CACHE[name] = (cloud, build_surface(cloud.points, normals=cloud.normals))
    return _CACHE[name]


def sphere_surface(name):
    def make():
        return {
            "fibonacci": lambda: fibonacci_sphere(3000),
            "random": lambda: random_sphere(3000, seed=1),
            "noisy_fibonacci": lambda: noisy(fibonacci_sphere(3000), seed=3),
            "noisy_random": lambda: noisy(random_sphere(3000, seed=1), seed=3),
        }[name]()

    if name not in _CACHE:
        cloud = make()
        # Estimated normals: the pipeline's own, and the only ones a noisy scan has.
        _CACHE[name] = (cloud, build_surface(cloud.points))
    return _CACHE[name]


def log_tan_half(theta):
    return np.log(np.tan(0.5 * theta))


def two_level_solution(theta, theta_one, theta_zero):
    """Harmonic on the sphere, depending on θ only: u = a + b ln tan(θ/2), u(θ1) = 1, u(θ0) = 0."""
    b = 1.0 / (log_tan_half(theta_one) - log_tan_half(theta_zero))
    return b * (log_tan_half(theta) - log_tan_half(theta_zero))


def everywhere(n):
    return np.ones(n, dtype=bool)


# ----------------------------------------------------------------------------------------------
# Steady state: Laplace on the sphere


@pytest.mark.parametrize("name", ["fibonacci", "random", "noisy_fibonacci", "noisy_random"])
def test_laplace_between_two_caps_matches_the_analytic_solution(name):
    """Unit sphere, u = 1 on θ ≤ 30°, u = 0 on θ ≥ 120°: u = a + b ln tan(θ/2) between them.
    The discrete Dirichlet boundary sits up to one spacing inside the caps, so the error is
    O(h): max ≤ C·h with C = 1.5 and RMS ≤ 0.3·h (measured about 0.6–0.9·h and 0.16–0.19·h)."""
    cloud, surface = sphere_surface(name)
    theta = sphere_theta(cloud.points)
    one, zero = theta <= np.radians(30), theta >= np.radians(120)
    solver = build_solver(surface.operator, DiffusionProblem(everywhere(len(cloud)), one | zero))
    u = solver.solve(values=one.astype(float))
    free = ~(one | zero)
    err = np.abs(u - two_level_solution(theta, np.radians(30), np.radians(120)))[free]
    h = cloud.h
    rms = np.sqrt(np.mean(err**2))
    assert err.max() <= 1.5 * h and rms <= 0.3 * h, (
        f"{name}: max error {err.max():.4f} = {err.max() / h:.2f}·h, RMS {rms:.4f} = "
        f"{rms / h:.2f}·h (h = {h:.4f})"
    )
    assert np.all(u[one] == 1.0) and np.all(u[zero] == 0.0)
    assert not solver.unconstrained.any()


def test_laplace_on_a_hemisphere_with_a_neumann_edge():
    """Partial cloud: the hemisphere z ≥ 0 (open edge on the equator, zero Neumann there), u = 1
    on θ ≤ 30°, u = 0 on the band 60° ≤ θ ≤ 70°. Exact: u = a + b ln tan(θ/2) for 30° < θ < 60°
    and u ≡ 0 for θ > 70° (a harmonic function with zero flux at the edge and zero on the band's
    border is zero). Max error ≤ C·h with C = 2 (measured about 1.4·h), RMS ≤ 0.4·h."""
    cloud = hemisphere(6000)
    surface = build_surface(cloud.points)
    theta = sphere_theta(cloud.points)
    one = theta <= np.radians(30)
    zero = (theta >= np.radians(60)) & (theta <= np.radians(70))
    solver = build_solver(surface.operator, DiffusionProblem(everywhere(len(cloud)), one | zero))
    u = solver.solve(values=one.astype(float))
    exact = np.where(
        theta < np.radians(60), two_level_solution(theta, np.radians(30), np.radians(60)), 0.0
    )
    free = ~(one | zero)
    err = np.abs(u - exact)[free]
    h = cloud.h
    rms = np.sqrt(np.mean(err**2))
    assert err.max() <= 2.0 * h and rms <= 0.4 * h, (
        f"hemisphere: max error {err.max():.4f} = {err.max() / h:.2f}·h, RMS {rms / h:.2f}·h"
    )
    outer = theta > np.radians(70)
    assert np.abs(u[outer]).max() <= 1e-12


# ----------------------------------------------------------------------------------------------
# One heat step: u − tΔu = 0 away from the Dirichlet set


def test_heat_step_on_a_long_strip_is_the_exponential_profile():
    """Grid strip (160 × 10, spacing h = 1, zero Neumann on its sides), u = 1 on the column
    x = 0, u(·,0) = 0, t = (10 h)²: the continuous solution of u − tΔu = 0 is exp(−x/√t). A
    consistent second-order operator gives the discrete profile r^x with
    −ln r = acosh(1 + h²/2t), relative error ≈ x·h²/(24 t^{3/2}); tolerance C·x·h²/t^{3/2}
    with C = 0.25, for 0 < x ≤ 8√t."""
    length, width = 160, 10
    cloud, surface = cached("strip_160x10", lambda: strip(length, width))
    x = cloud.points[:, 0]
    t = 100.0
    source = x <= 0.0
    solver = build_solver(surface.operator, DiffusionProblem(everywhere(len(cloud)), source, t))
    u = solver.solve(values=np.ones(len(cloud)))
    sel = ~source & (x <= 8.0 * np.sqrt(t))
    rel = np.abs(u / np.exp(-x / np.sqrt(t)) - 1.0)[sel]
    bound = 0.25 * x[sel] / t**1.5
    worst = np.argmax(rel / bound)
    assert np.all(rel <= bound), (
        f"relative error up to {rel.max():.4f} (bound at that x: {bound[np.argmax(rel)]:.4f}); "
        f"worst against the bound at x = {x[sel][worst]:.0f}, y = "
        f"{cloud.points[sel][worst, 1]:.0f}: {rel[worst]:.4f} vs {bound[worst]:.5f}"
    )


@pytest.mark.parametrize("kind", ["grid", "random"])
def test_heat_step_from_a_disc_is_the_k0_profile(kind):
    """Plane, u = 1 on a disc of radius 3h, u(·,0) = 0, t = (5h)²: radially u ∝ K0(r/√t). The
    discrete disc's effective radius is not its nominal one, so the profile is compared in shape
    (normalised on the ring r ≈ 6h) for 6h ≤ r ≤ 4√t. Grid: max relative error ≤ C·h²/t with
    C = 0.5 (second order); random sampling: RMS ≤ C·h/√t and max ≤ 2C·h/√t with C = 0.5."""
    if kind == "grid":
        cloud, surface = cached("plane_101", lambda: planar_grid(101, 101))
    else:
        cloud, surface = cached("plane_random_10k", lambda: random_plane(10000, 100.0, seed=6))
    h = cloud.h
    centre = np.array([50.0, 50.0, 0.0])
    r = np.linalg.norm(cloud.points - centre, axis=1)
    root_t = 5.0 * h
    disc = r <= 3.0 * h
    solver = build_solver(
        surface.operator, DiffusionProblem(everywhere(len(cloud)), disc, root_t**2)
    )
    u = solver.solve(values=disc.astype(float))
    ring = np.abs(r - 6.0 * h) < h
    scale = np.exp(np.mean(np.log(u[ring]) - np.log(k0(r[ring] / root_t))))
    sel = (r >= 6.0 * h) & (r <= 4.0 * root_t)
    rel = np.abs(u / (scale * k0(r / root_t)) - 1.0)[sel]
    rms = np.sqrt(np.mean(rel**2))
    if kind == "grid":
        assert rel.max() <= 0.5 * h**2 / root_t**2, f"grid: max relative error {rel.max():.4f}"
    else:
        assert rms <= 0.5 * h / root_t and rel.max() <= 1.0 * h / root_t, (
            f"random: relative error RMS {rms:.4f}, max {rel.max():.4f} (h/√t = {h / root_t})"
        )


def test_heat_step_holds_dirichlet_values_exactly_and_solves_its_equation():
    """The row-overwriting trap: with M untouched, identity rows do not impose values in a heat
    step (±1 came out as −0.59/0.70). By elimination, values ±1 stay exactly ±1, and every
    other point satisfies (M + tL) u = M u0 on the domain's subgraph."""
    cloud, surface = sphere_surface("fibonacci")
    n = len(cloud)
    rng = np.random.default_rng(11)
    dirichlet = rng.random(n) < 0.1
    values = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    initial = rng.normal(size=n)
    t = 4.0 * cloud.h**2
    op = surface.operator
    solver = build_solver(op, DiffusionProblem(everywhere(n), dirichlet, t))
    u = solver.solve(values=values, initial=initial)
    assert np.array_equal(u[dirichlet], values[dirichlet])
    residual = (sp.diags(op.mass) + t * op.L) @ u - op.mass * initial
    scale = np.abs(op.mass * initial).max()
    assert np.abs(residual[~dirichlet]).max() <= 1e-10 * scale


def test_heat_step_on_a_subdomain_has_zero_flux_through_its_border():
    """Outside the domain u is 0 and the domain's border is zero Neumann: with u = 1 on the
    Dirichlet set and u(·,0) = 1 everywhere, u ≡ 1 on the domain (a constant solves it)."""
    cloud, surface = sphere_surface("random")
    theta = sphere_theta(cloud.points)
    domain = theta <= np.radians(100)
    dirichlet = theta <= np.radians(20)
    solver = build_solver(surface.operator, DiffusionProblem(domain, dirichlet, cloud.h**2))
    u = solver.solve(values=np.ones(len(cloud)), initial=np.ones(len(cloud)))
    assert np.abs(u[domain] - 1.0).max() <= 1e-12
    assert np.all(u[~domain] == 0.0)
    steady = build_solver(surface.operator, DiffusionProblem(domain, dirichlet))
    assert np.abs(steady.solve(values=np.full(len(cloud), 2.5))[domain] - 2.5).max() <= 1e-12


# ----------------------------------------------------------------------------------------------
# Maximum principle


def _max_principle_surface():
    return cached("fibonacci_1500", lambda: fibonacci_sphere(1500))


@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    fraction=st.floats(0.005, 0.5),
    low=st.floats(-100.0, 100.0),
    span=st.floats(1e-3, 100.0),
)
def test_laplace_solution_stays_within_the_dirichlet_values(seed, fraction, low, span):
    cloud, surface = _max_principle_surface()
    n = len(cloud)
    rng = np.random.default_rng(seed)
    dirichlet = rng.random(n) < fraction
    dirichlet[rng.integers(n)] = True
    values = low + span * rng.random(n)
    solver = build_solver(surface.operator, DiffusionProblem(everywhere(n), dirichlet))
    u = solver.solve(values=values)
    lo, hi = values[dirichlet].min(), values[dirichlet].max()
    slack = 1e-12 * max(abs(lo), abs(hi))
    assert np.all(np.isfinite(u))
    assert u.min() >= lo - slack and u.max() <= hi + slack


@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    fraction=st.floats(0.0, 0.3),
    time_factor=st.floats(1e-3, 1e3),
)
def test_heat_response_of_non_negative_data_is_non_negative(seed, fraction, time_factor):
    """M + tL is an M-matrix and its LU keeps the sign structure: non-negative Dirichlet values
    and initial state give u ≥ 0 exactly (no negative rounding), and never above the data's
    maximum."""
    cloud, surface = _max_principle_surface()
    n = len(cloud)
    rng = np.random.default_rng(seed)
    dirichlet = rng.random(n) < fraction
    values = rng.random(n) * (rng.random(n) < 0.5)
    initial = rng.random(n) * (rng.random(n) < 0.5)
    t = time_factor * cloud.h**2
    solver = build_solver(surface.operator, DiffusionProblem(everywhere(n), dirichlet, t))
    u = solver.solve(values=values, initial=initial)
    assert u.min() >= 0.0
    top = max(values[dirichlet].max(initial=0.0), initial.max())
    assert u.max() <= top * (1.0 + 1e-12)


# ----------------------------------------------------------------------------------------------
# Factorization reuse and many right-hand sides


def test_solver_cache_hits_on_a_repeated_problem_and_misses_on_a_changed_one():
    cloud, surface = _max_principle_surface()
    op = surface.operator
    n = len(cloud)
    theta = sphere_theta(cloud.points)
    cache = SolverCache(capacity=3)
    problem = DiffusionProblem(everywhere(n), theta < 0.5, cloud.h**2)
    first = cache.get(op, problem)
    # An equal problem from fresh arrays is the same key.
    same = cache.get(op, DiffusionProblem(everywhere(n).copy(), (theta < 0.5).copy(), cloud.h**2))
    assert same is first and (cache.hits, cache.misses) == (1, 1)
    other_set = cache.get(op, DiffusionProblem(everywhere(n), theta < 0.6, cloud.h**2))
    assert other_set is not first and (cache.hits, cache.misses) == (1, 2)
    cache.get(op, DiffusionProblem(everywhere(n), theta < 0.5, 2.0 * cloud.h**2))
    cache.get(op, DiffusionProblem(everywhere(n), theta < 0.5, None))
    assert (cache.hits, cache.misses) == (1, 4)
    # Capacity 3: the first problem was the least recently used and is gone.
    assert cache.get(op, problem) is not first and cache.misses == 5
    # A different operator never shares an entry.
    other_op = build_surface(cloud.points, normals=cloud.normals).operator
    assert cache.get(other_op, problem) is not cache.get(op, problem)


@pytest.mark.parametrize("time", [None, 2.0])
def test_many_right_hand_sides_equal_single_solves(time):
    cloud, surface = _max_principle_surface()
    n = len(cloud)
    theta = sphere_theta(cloud.points)
    t = None if time is None else time * cloud.h**2
    solver = build_solver(
        surface.operator, DiffusionProblem(everywhere(n), (theta < 0.4) | (theta > 2.5), t)
    )
    rng = np.random.default_rng(5)
    m = 6
    values = rng.normal(size=(n, m))
    initial = None if t is None else rng.normal(size=(n, m))
    together = solver.solve(values=values, initial=initial)
    assert together.shape == (n, m)
    for j in range(m):
        single = solver.solve(
            values=values[:, j], initial=None if initial is None else initial[:, j]
        )
        assert single.shape == (n,)
        assert np.abs(together[:, j] - single).max() <= 1e-12 * np.abs(single).max()


# ----------------------------------------------------------------------------------------------
# Backends: CHOLMOD (cvxopt) by default, SuperLU as the fallback


def _backend_problems(n, theta, h):
    """A steady and a heat problem with the same unknowns (so they share one ordering), and a
    heat and a steady problem on a sub-domain (zero Neumann at its border)."""
    caps = (theta < 0.4) | (theta > 2.5)
    cap_domain = theta < 2.0
    return [
        DiffusionProblem(everywhere(n), caps, None),
        DiffusionProblem(everywhere(n), caps, 2.0 * h**2),
        DiffusionProblem(cap_domain, cap_domain & (theta < 0.3), h**2),
        DiffusionProblem(cap_domain, cap_domain & (theta < 0.3), None),
    ]


def test_cholmod_and_superlu_agree_on_the_same_systems(monkeypatch):
    """The default backend is CHOLMOD (cvxopt is a dependency), and it solves the same systems
    as SuperLU to 1e-10 relative, one right-hand side or many, values, initial states and
    sources alike, also when two systems share an ordering."""
    monkeypatch.delenv(BACKEND_ENV, raising=False)
    assert cholmod_available(), "cvxopt is a dependency: the CHOLMOD backend must be there"
    cloud, surface = sphere_surface("random")
    op = surface.operator
    n = len(cloud)
    theta = sphere_theta(cloud.points)
    rng = np.random.default_rng(21)
    values, initial, source = rng.normal(size=(3, n, 4))
    cache = SolverCache()
    for problem in _backend_problems(n, theta, cloud.h):
        fast = cache.get(op, problem)
        slow = build_solver(op, problem, backend="superlu")
        assert (fast.backend, slow.backend) == ("cholmod", "superlu")
        heat = problem.time is not None
        for cols in (slice(0, 1), slice(0, 4)):
            kwargs = {"values": values[:, cols], "source": source[:, cols]}
            if heat:
                kwargs["initial"] = initial[:, cols]
            a, b = fast.solve(**kwargs), slow.solve(**kwargs)
            assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max(), (problem.time, cols)
    # Two pairs of problems, each pair with the same unknowns: one ordering per pair.
    assert len(cache.orderings) == 2


def test_superlu_is_used_when_forced_by_the_environment(monkeypatch):
    monkeypatch.delenv(BACKEND_ENV, raising=False)
    cloud, surface = _max_principle_surface()
    n = len(cloud)
    problem = DiffusionProblem(everywhere(n), sphere_theta(cloud.points) < 0.5, cloud.h**2)
    values = np.ones(n)
    default = build_solver(surface.operator, problem)
    monkeypatch.setenv(BACKEND_ENV, "superlu")
    forced = build_solver(surface.operator, problem)
    cached = SolverCache().get(surface.operator, problem)
    assert forced.backend == cached.backend == "superlu"
    a, b = default.solve(values=values), forced.solve(values=values)
    assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max()
    # An explicit argument wins over the environment; a bad name is refused.
    assert build_solver(surface.operator, problem, backend="auto").backend == default.backend
    monkeypatch.setenv(BACKEND_ENV, "umfpack")
    with pytest.raises(ValueError, match="umfpack"):
        build_solver(surface.operator, problem)


def test_superlu_is_the_fallback_without_cvxopt(monkeypatch):
    """With cvxopt not importable (as where it is not installed), "auto" factors with SuperLU,
    the whole heat response included, and "cholmod" says what is missing."""
    for name in ("cvxopt", "cvxopt.cholmod", "cvxopt.amd"):
        monkeypatch.setitem(sys.modules, name, None)  # `import cvxopt` now raises ImportError
    assert not cholmod_available()
    cloud, surface = cached("strip_1600x3", lambda: strip(1600, 3))
    n = len(cloud)
    source = cloud.points[:, 0] <= 0.0
    t = surface.spacing**2
    cache = SolverCache()
    log_u = heat_log_response(
        surface.operator, everywhere(n), source, source * 1.0, t, cache=cache
    )[:, 0]
    assert np.all(np.isfinite(log_u)) and log_u.min() < -1000.0
    assert cache.get(surface.operator, DiffusionProblem(everywhere(n), source, t)).backend == (
        "superlu"
    )
    with pytest.raises(ImportError, match="cvxopt"):
        build_solver(surface.operator, DiffusionProblem(everywhere(n), source, t), "cholmod")


def test_a_matrix_that_is_not_positive_definite_falls_back_to_superlu():
    """Symmetric but indefinite: "auto" falls back to SuperLU, "cholmod" refuses."""
    a = sp.csc_matrix(np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 3.0]]))
    b = np.array([3.0, 3.0, 3.0])
    lu = factor(a)
    assert lu.backend == "superlu"
    assert np.allclose(lu.solve(b), [1.0, 1.0, 1.0], rtol=1e-14, atol=0)
    with pytest.raises(NotPositiveDefinite, match="not positive definite"):
        factor(a, "cholmod")


# ----------------------------------------------------------------------------------------------
# Components without Dirichlet points


def test_component_without_dirichlet_points_gets_the_fallback():
    cloud, surface = cached("two_patches", lambda: two_patches(20, 1.0, 10.0))
    n = len(cloud)
    left = np.arange(n) < n // 2
    x = cloud.points[:, 0]
    dirichlet = left & ((x <= 0.0) | (x >= 19.0))
    values = np.where(x <= 0.0, 1.0, 3.0)
    solver = build_solver(surface.operator, DiffusionProblem(everywhere(n), dirichlet))
    assert np.array_equal(solver.unconstrained, ~left)
    u = solver.solve(values=values, fallback=7.5)
    assert np.all(np.isfinite(u))
    assert np.all(u[~left] == 7.5)
    assert u[left].min() >= 1.0 and u[left].max() <= 3.0
    # Many columns, one fallback per column.
    both = solver.solve(values=np.column_stack([values, 2 * values]), fallback=np.array([-1, -2]))
    assert np.all(both[~left] == np.array([-1.0, -2.0]))
    assert np.allclose(both[left, 1], 2 * both[left, 0], rtol=1e-12, atol=0)
    # A heat step is defined everywhere; the heat never reaches the other patch.
    heat = build_solver(surface.operator, DiffusionProblem(everywhere(n), dirichlet, 1.0))
    assert not heat.unconstrained.any()
    assert np.all(heat.solve(values=values)[~left] == 0.0)
    log_u = heat_log_response(surface.operator, everywhere(n), dirichlet, values, 1.0)[:, 0]
    assert np.all(np.isfinite(log_u[left])) and np.all(log_u[~left] == -np.inf)
    assert not np.isnan(log_u).any()


# ----------------------------------------------------------------------------------------------
# Beyond the float64 underflow


def banded_solve_longdouble(a: sp.csr_matrix, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for a banded, diagonally dominant matrix in x87 extended precision (exponent
    range to 1e−4932, so exp(−1300) is representable): an independent reference for the
    continuation. Gaussian elimination without pivoting, one row of the band at a time."""
    a = sp.coo_matrix(a)
    n = a.shape[0]
    bw = int(np.max(np.abs(a.row - a.col)))
    band = np.zeros((n, 2 * bw + 1), dtype=np.longdouble)  # band[i, bw + j - i] = A[i, j]
    band[a.row, bw + a.col - a.row] = a.data
    rhs = b.astype(np.longdouble).copy()
    for k in range(n - 1):
        stop = min(n, k + bw + 1)
        rows = np.arange(k + 1, stop)
        factor = band[rows, bw + k - rows] / band[k, bw]
        cols = np.arange(k, min(n, k + bw + 1))
        band[rows[:, None], bw + cols[None, :] - rows[:, None]] -= (
            factor[:, None] * band[k, bw + cols - k][None, :]
        )
        rhs[rows] -= factor * rhs[k]
    x = np.zeros(n, dtype=np.longdouble)
    for k in range(n - 1, -1, -1):
        cols = np.arange(k + 1, min(n, k + bw + 1))
        x[k] = (rhs[k] - np.dot(band[k, bw + cols - k], x[cols])) / band[k, bw]
    return x


def test_heat_log_response_continues_beyond_the_float64_underflow():
    """A strip 1600 spacings long, u = 1 at x = 0, one step with t = h² (h = the surface's
    spacing): u decays like exp(−x/h) down to about e^−1300, far below the float64 range.
    log u is finite everywhere, linear in x with slope −(1/h)(1 ± 0.1) over every window of 100
    spacings, equals log of the plain solve wherever that is ≥ 1e-200, and matches an
    extended-precision direct solve to 1e-12 relative in log u (measured 4e-16)."""
    cloud, surface = cached("strip_1600x3", lambda: strip(1600, 3))
    n = len(cloud)
    x = cloud.points[:, 0]
    source = x <= 0.0
    t = surface.spacing**2
    op = surface.operator
    log_u = heat_log_response(op, everywhere(n), source, source[:, None] * 1.0, t)[:, 0]
    assert np.all(np.isfinite(log_u)), f"{int((~np.isfinite(log_u)).sum())} points not finite"
    assert log_u.min() < -1000.0  # far beyond the float64 underflow (log 2.2e-308 ≈ −708)

    plain = build_solver(op, DiffusionProblem(everywhere(n), source, t)).solve(values=source * 1.0)
    reliable = plain >= 1e-200
    assert reliable.sum() > 100
    assert (
        np.abs(log_u[reliable] - np.log(plain[reliable])).max()
        <= 1e-12 * np.abs(log_u[reliable]).max()
    )

    h = surface.spacing
    columns = np.unique(x)
    mean_log = np.array([log_u[x == c].mean() for c in columns])
    for start in range(10, 1500, 100):
        window = slice(start, start + 100)
        slope = np.polyfit(columns[window], mean_log[window], 1)[0]
        assert abs(-slope * h - 1.0) <= 0.1, f"slope {slope * h:.3f}/h at x = {start}"

    # Independent reference in extended precision on the unknowns (all but the source).
    unknown = ~source
    a = (sp.diags(op.mass) + t * op.L).tocsr()[unknown][:, unknown]
    b = -t * (op.L.tocsr()[unknown][:, source] @ np.ones(source.sum()))
    ref = banded_solve_longdouble(a, b)
    assert np.all(ref > 0)
    ref_log = np.log(ref).astype(np.float64)
    err = np.abs(log_u[unknown] - ref_log) / np.maximum(1.0, np.abs(ref_log))
    assert err.max() <= 1e-12, f"log u off by {err.max():.2e} relative (at log u ≈ {ref_log.min()})"


def test_heat_log_response_columns_are_the_single_column_responses():
    """Two sources at the two ends of the 1600-spacing strip, one column each: each column is
    finite everywhere except at the other end's Dirichlet points, which hold exactly 0 (the heat
    of each source reaches every other point), and equals the response computed alone, to 1e-9
    relative in log u."""
    cloud, surface = cached("strip_1600x3", lambda: strip(1600, 3))
    n = len(cloud)
    x = cloud.points[:, 0]
    left, right = x <= 0.0, x >= 1599.0
    data = np.column_stack([left * 1.0, right * 1.0])
    t = surface.spacing**2
    op = surface.operator
    both = heat_log_response(op, everywhere(n), left | right, data, t)
    for j, held_at_zero in enumerate((right, left)):
        single = heat_log_response(op, everywhere(n), left | right, data[:, j], t)[:, 0]
        assert np.all(np.isfinite(single[~held_at_zero]))
        assert np.all(single[held_at_zero] == -np.inf)
        finite = np.isfinite(both[:, j])
        assert np.array_equal(finite, ~held_at_zero), (
            f"column {j}: {int((~finite & ~held_at_zero).sum())} of {n} points −inf (x from "
            f"{x[~finite].min():.0f} to {x[~finite].max():.0f}) although the heat reaches them"
        )
        err = np.abs(both[finite, j] - single[finite]) / np.maximum(1.0, np.abs(single[finite]))
        assert err.max() <= 1e-9


def test_heat_log_response_of_tiny_data_is_the_shifted_response():
    """Linearity: data 1e-250 (below the reliable floor 1e-200 from the start) give log u shifted
    by log(1e-250) everywhere, not −inf."""
    cloud, surface = cached("strip_1600x3", lambda: strip(1600, 3))
    n = len(cloud)
    x = cloud.points[:, 0]
    source = x <= 0.0
    t = surface.spacing**2
    op = surface.operator
    unit = heat_log_response(op, everywhere(n), source, source * 1.0, t)[:, 0]
    tiny = heat_log_response(op, everywhere(n), source, source * 1e-250, t)[:, 0]
    finite = np.isfinite(tiny)
    assert finite.all(), f"{int((~finite).sum())} of {n} points −inf for data 1e-250"
    assert np.abs(tiny - unit - np.log(1e-250)).max() <= 1e-9 * np.abs(unit).max()


def test_invalid_problems_raise():
    n = 10
    with pytest.raises(DiffusionError):
        DiffusionProblem(np.ones(n, bool), np.ones(n + 1, bool))
    with pytest.raises(DiffusionError):
        DiffusionProblem(np.arange(n) < 5, np.arange(n) >= 4)
    for bad in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(DiffusionError):
            DiffusionProblem(np.ones(n, bool), np.zeros(n, bool), bad)
    cloud, surface = _max_principle_surface()
    m = len(cloud)
    with pytest.raises(DiffusionError):
        heat_log_response(
            surface.operator, np.ones(m, bool), np.arange(m) < 3, -np.ones(m), cloud.h**2
        )
