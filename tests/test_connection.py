"""The discrete connection and the complex (Hermitian) solves behind the direction fields.

The transport phases are unit and Hermitian to the last bit; around a loop they turn a vector by
the area the loop encloses on the sphere (Gauss–Bonnet) and by nothing on a plane; edges whose
normals face against each other carry none. The connection's systems are solved by CHOLMOD's
complex Cholesky and by SuperLU alike, share the scalar system's analysis, and its heat response
is continued beyond the float64 underflow as the scalar one is.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import fibonacci_sphere, noisy, planar_grid, random_plane, sphere_theta, strip

from teleop_vf.field.connection import connection, smoothed_normals, to_complex, to_world
from teleop_vf.field.diffusion import (
    DiffusionProblem,
    SolverCache,
    build_solver,
    cholmod_available,
    heat_transport_response,
)
from teleop_vf.field.regions import Segmentation
from teleop_vf.field.surface import build_surface
from teleop_vf.field.tangent import tangent_frames
from teleop_vf.field.vector_fields import direction_field


def _mirror(weights: sp.csr_matrix) -> np.ndarray:
    """The position of each stored entry's transpose (the pattern is symmetric)."""
    coo = weights.tocoo()  # entries in (row, col) order
    return np.lexsort((coo.row, coo.col))  # the k-th entry in (col, row) order: the transpose


def _sphere_surface(n: int = 3000):
    cloud = fibonacci_sphere(n)
    return cloud, build_surface(cloud.points, normals=cloud.normals)


def test_phases_are_unit_and_hermitian_to_the_last_bit():
    _, surface = _sphere_surface()
    conn = connection(surface)
    w = conn.operator.weights
    kept = w.data != 0
    np.testing.assert_allclose(np.abs(conn.phase[kept]), 1.0, rtol=0, atol=1e-15)
    mirror = _mirror(w)
    assert np.array_equal(conn.phase[mirror], np.conj(conn.phase))
    assert conn.dropped == 0 and conn.operator is surface.operator


def test_on_a_plane_nothing_turns():
    cloud = random_plane(2000)
    surface = build_surface(cloud.points, normals=cloud.normals)
    conn = connection(surface)
    assert np.all(conn.phase[conn.operator.weights.data != 0] == 1.0)


def _geodesic_triangle_area(a, b, c):
    """The area of the spherical triangle abc on the unit sphere (Van Oosterom & Strackee)."""
    num = np.abs(np.einsum("nc,nc->n", a, np.cross(b, c)))
    den = 1 + np.einsum("nc,nc->n", a, b) + np.einsum("nc,nc->n", b, c)
    den += np.einsum("nc,nc->n", c, a)
    return 2 * np.arctan2(num, den)


def test_around_a_loop_the_sphere_turns_a_vector_by_the_area_it_encloses():
    """Gauss–Bonnet: transported around a closed loop of geodesic edges on the unit sphere, a
    vector turns by the enclosed area. The loop is one latitude ring of a UV-sampled sphere."""
    rings, per_ring = 40, 120
    theta = (np.arange(rings) + 0.5) * np.pi / rings
    phi = np.arange(per_ring) * 2 * np.pi / per_ring
    t, p = np.meshgrid(theta, phi, indexing="ij")
    points = np.column_stack(
        [(np.sin(t) * np.cos(p)).ravel(), (np.sin(t) * np.sin(p)).ravel(), np.cos(t).ravel()]
    )
    surface = build_surface(points, normals=points)
    conn = connection(surface)
    w = conn.operator.weights.tocsr()
    ring = 8
    loop = ring * per_ring + np.arange(per_ring)
    turn = 1.0 + 0.0j
    for a, b in zip(loop, np.roll(loop, -1)):  # carry from a to b: multiply by ρ_ba
        start, end = w.indptr[b], w.indptr[b + 1]
        at = start + np.searchsorted(w.indices[start:end], a)
        assert w.indices[at] == a and w.data[at] > 0, "consecutive ring points are neighbours"
        turn *= conn.phase[at]
    pole = np.tile([0.0, 0.0, 1.0], (per_ring, 1))
    area = _geodesic_triangle_area(pole, points[loop], points[np.roll(loop, -1)]).sum()
    angle = np.angle(turn)
    assert min(abs(angle - area), abs(angle + area)) < 1e-9, (angle, area)


def test_edges_between_two_facing_sheets_are_dropped():
    """Two parallel sheets half a spacing apart, seen from both sides (normals facing away from
    each other): the neighbours across carry no transport, so a direction given on one sheet
    does not reach the other."""
    top = planar_grid(25, 25).points
    bottom = top + np.array([0.5, 0.5, -0.5])
    points = np.vstack([top, bottom])
    normals = np.vstack([np.tile([0.0, 0.0, 1.0], (625, 1)), np.tile([0.0, 0.0, -1.0], (625, 1))])
    surface = build_surface(points, normals=normals)
    conn = connection(surface)
    w = surface.operator.weights.tocoo()
    across = (w.row < 625) != (w.col < 625)
    assert across.any() and w.data[across].max() > 0  # the operator itself joins the sheets
    assert conn.dropped == int(np.count_nonzero(across & (w.data > 0))) // 2
    kept = conn.operator.weights.tocoo()
    assert not np.any(((kept.row < 625) != (kept.col < 625)) & (kept.data != 0))
    region = np.zeros(len(points), dtype=np.int64)
    region[:25] = 1
    for method in ("heat", "laplace"):
        f = direction_field(
            surface,
            Segmentation(region, ("edge",)),
            [[1.0, 0.0, 0.0]],
            method=method,
            transport_normals=normals,
        )
        assert f.unreached[625:].all(), method
        np.testing.assert_array_equal(f.direction[625:], 0.0)


def test_complex_and_world_coordinates_are_inverse_on_tangent_vectors():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(100, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    frames = tangent_frames(n)
    v = rng.normal(size=(100, 3))
    v -= np.einsum("nc,nc->n", v, n)[:, None] * n
    np.testing.assert_allclose(to_world(to_complex(v, frames), frames), v, atol=1e-14)


def test_smoothed_normals_keep_a_sphere_and_drop_the_noise_of_a_plane():
    cloud, surface = _sphere_surface()
    exact = cloud.normals
    smooth = smoothed_normals(surface)
    np.testing.assert_allclose(np.linalg.norm(smooth, axis=1), 1.0, atol=1e-12)
    assert np.degrees(np.arccos(np.einsum("nc,nc->n", smooth, exact).clip(-1, 1))).max() < 0.1
    plane = noisy(random_plane(4000), seed=2, scale=0.5)
    surface = build_surface(plane.points, viewpoint=np.array([0.5, 0.5, 10.0]))

    def tilt(normals):
        return np.median(np.degrees(np.arccos(np.abs(normals[:, 2]).clip(0, 1))))

    assert tilt(smoothed_normals(surface)) < 0.3 * tilt(surface.normals)


# ------------------------------------------------------------------------------------------------
# The connection's systems


def _hermitian_system(surface, conn, problem):
    """The reduced Hermitian matrix A_UU and A_UD of ``problem`` assembled densely from its
    definition, (M + t L∇)_pq with L∇ = D − W∘ρ on the domain's edges."""
    w = conn.operator.weights.toarray() * problem.domain[:, None] * problem.domain[None, :]
    rho = sp.csr_matrix(
        (conn.phase, conn.operator.weights.indices, conn.operator.weights.indptr),
        shape=w.shape,
    ).toarray()
    l_conn = np.diag(w.sum(axis=1)) - w * rho
    a = l_conn if problem.time is None else np.diag(surface.operator.mass) + problem.time * l_conn
    unknown = np.flatnonzero(problem.domain & ~problem.dirichlet)
    known = np.flatnonzero(problem.dirichlet)
    return a[np.ix_(unknown, unknown)], a[np.ix_(unknown, known)], unknown, known


@pytest.mark.parametrize("backend", ["cholmod", "superlu"])
@pytest.mark.parametrize("time_factor", [None, 1.0])
def test_the_connection_systems_are_solved_as_posed(backend, time_factor):
    if backend == "cholmod" and not cholmod_available():
        pytest.fail("the test environment installs the cholmod extra")
    cloud, surface = _sphere_surface(800)
    conn = connection(surface)
    theta = sphere_theta(cloud.points)
    domain = theta < 2.6
    time = None if time_factor is None else time_factor * surface.spacing**2
    problem = DiffusionProblem(domain, domain & (theta < 0.4), time)
    solver = build_solver(conn.operator, problem, backend, phase=conn.phase)
    assert solver.transported and solver.backend == backend
    a_uu, a_ud, unknown, known = _hermitian_system(surface, conn, problem)
    assert np.abs(a_uu - a_uu.conj().T).max() == 0.0  # Hermitian to the last bit
    rng = np.random.default_rng(1)
    data = rng.normal(size=len(theta)) + 1j * rng.normal(size=len(theta))
    z = solver.solve(values=data)
    expected = np.linalg.solve(a_uu, -a_ud @ data[known])
    np.testing.assert_allclose(z[unknown], expected, rtol=0, atol=1e-11 * np.abs(expected).max())
    np.testing.assert_array_equal(z[known], data[known])
    np.testing.assert_array_equal(z[~domain], 0.0)


def test_the_complex_system_shares_the_scalar_systems_analysis():
    _, surface = _sphere_surface(2000)
    conn = connection(surface)
    theta = sphere_theta(surface.points)
    problem = DiffusionProblem(np.ones(len(theta), bool), theta < 0.4, surface.spacing**2)
    cache = SolverCache()
    cache.get(conn.operator, problem)
    cache.get(conn.operator, problem, conn.phase)
    assert cache.misses == 2 and len(cache.orderings) == 1


def test_the_transport_response_is_continued_beyond_the_float64_underflow():
    cloud = strip(1600, 3)
    surface = build_surface(cloud.points, normals=cloud.normals)
    conn = connection(surface)
    n = len(cloud)
    source = cloud.points[:, 0] <= 0.0
    data = np.where(source, np.exp(0.3j), 0.0)
    everywhere = np.ones(n, dtype=bool)
    ratio, log_phi = heat_transport_response(
        conn.operator, everywhere, source, data, surface.spacing**2, conn.phase
    )
    assert np.all(np.isfinite(log_phi)) and log_phi.min() < -1000.0  # far below 1e-308
    np.testing.assert_allclose(ratio, np.exp(0.3j), atol=1e-12)  # a plane: nothing turns


def test_the_direction_field_without_cvxopt_is_the_same(monkeypatch):
    """Without the optional CHOLMOD, SuperLU factors the complex systems: the same field."""
    cloud, surface = _sphere_surface(2000)
    region = (sphere_theta(cloud.points) < 0.4).astype(np.int64)
    seg = Segmentation(region, ("cap",))
    fast = direction_field(surface, seg, [[1.0, 0.0, 0.0]])
    for name in ("cvxopt", "cvxopt.cholmod", "cvxopt.amd"):
        monkeypatch.setitem(sys.modules, name, None)
    assert not cholmod_available()
    slow = direction_field(surface, seg, [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(slow.direction, fast.direction, atol=1e-9)
    np.testing.assert_allclose(slow.confidence, fast.confidence, atol=1e-9)
