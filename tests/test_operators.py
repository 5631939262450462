"""Laplace–Beltrami operator, tangent gradient and the scan's open boundary against exact answers.

Tolerances are derived from the sampling's spacing h (the nominal spacing of the generator,
sqrt(area per point)) and each constant C is stated where it is used.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import (
    Cloud,
    convex_hull_area_perimeter,
    fibonacci_sphere,
    hole_centre,
    jittered_grid,
    noisy,
    planar_grid,
    plane_with_hole,
    random_plane,
    random_sphere,
)
from scipy.spatial import ConvexHull, Delaunay, Voronoi

from teleop_vf.field.surface import Surface, build_surface

_SURFACES: dict[str, tuple[Cloud, Surface]] = {}


def _cloud(name: str) -> Cloud:
    kind, _, arg = name.partition(":")
    if kind == "random_plane":
        return random_plane(3000, size=1.0, seed=int(arg))
    if kind == "grid":
        return planar_grid(40, 25, spacing=0.1)
    if kind == "jittered_grid":
        return jittered_grid(40, 25, spacing=0.1, seed=0)
    if kind == "hole":
        return plane_with_hole(41, 1.0, 6.0)
    if kind == "fibonacci":
        return fibonacci_sphere(3000)
    if kind == "random_sphere":
        return random_sphere(3000, seed=int(arg))
    if kind == "noisy_fibonacci":
        return noisy(fibonacci_sphere(3000), seed=2)
    if kind == "noisy_random":
        return noisy(random_sphere(3000, seed=1), seed=2)
    raise KeyError(name)


def surface_of(name: str, estimate_normals: bool = False) -> tuple[Cloud, Surface]:
    """The cloud and its surface, built once per test session. Planes get their exact normals
    (+z); spheres estimate theirs when asked (the realistic pipeline)."""
    key = f"{name}|{estimate_normals}"
    if key not in _SURFACES:
        cloud = _cloud(name)
        normals = None if estimate_normals else cloud.normals
        _SURFACES[key] = (cloud, build_surface(cloud.points, normals=normals))
    return _SURFACES[key]


def delaunay_cotan_weights(xy: np.ndarray) -> sp.csr_matrix:
    """Cotangent weights w_ij = (cot α_ij + cot β_ij)/2 of the global Delaunay triangulation."""
    simplices = Delaunay(xy).simplices
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = simplices[:, k], simplices[:, (k + 1) % 3], simplices[:, (k + 2) % 3]
        a, b = xy[i] - xy[o], xy[j] - xy[o]
        cot = np.einsum("ij,ij->i", a, b) / np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    n = len(xy)
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )


def voronoi_areas(xy: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Areas of the (bounded) Voronoi cells of ``rows``, by the shoelace formula."""
    vor = Voronoi(xy)
    out = np.empty(len(rows))
    for r, i in enumerate(rows):
        region = vor.regions[vor.point_region[i]]
        assert -1 not in region, "an unbounded cell was taken for an interior one"
        v = vor.vertices[region]
        c = v - v.mean(axis=0)
        ang = np.argsort(np.arctan2(c[:, 1], c[:, 0]))
        x, y = v[ang, 0], v[ang, 1]
        out[r] = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return out


def distance_to_square_edge(points: np.ndarray, size: float) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    return np.minimum.reduce([x, size - x, y, size - y])


# ----------------------------------------------------------------------------------------------
# Laplace–Beltrami on exactly planar clouds


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_planar_random_cloud_laplacian_is_the_delaunay_cotan_laplacian(seed):
    """On an exactly planar cloud every local tangent-plane Voronoi cell is the global one, so
    the weights of interior points are the Delaunay cotangent weights and the masses the Voronoi
    areas, to rounding (1e-8 relative)."""
    cloud, surface = surface_of(f"random_plane:{seed}")
    xy = cloud.points[:, :2]
    interior = np.flatnonzero(distance_to_square_edge(cloud.points, 1.0) > 4.0 * cloud.h)
    reference = delaunay_cotan_weights(xy)
    w = surface.operator.weights.tocsr()
    scale = abs(reference[interior]).max()
    diff = abs(w[interior] - reference[interior])
    worst_row = interior[np.argmax(np.asarray(diff.max(axis=1).todense()).ravel())]
    assert diff.max() <= 1e-8 * scale, (
        f"weights differ from Delaunay cotan weights by {diff.max() / scale:.2e} (relative) "
        f"at interior point {worst_row}; {int((diff.max(axis=1) > 1e-8 * scale).sum())} of "
        f"{len(interior)} interior rows differ"
    )
    areas = voronoi_areas(xy, interior)
    mass = surface.operator.mass[interior]
    bad = np.abs(mass - areas) > 1e-8 * areas
    assert not bad.any(), (
        f"{int(bad.sum())} interior masses differ from their Voronoi areas, worst relative "
        f"{np.max(np.abs(mass - areas) / areas):.3g} (mass/h² {mass[bad] / cloud.h**2} vs "
        f"{areas[bad] / cloud.h**2}); open-boundary flags there: "
        f"{surface.operator.open_boundary[interior][bad]}"
    )


@pytest.mark.parametrize(
    "name",
    ["random_plane:0", "grid", "jittered_grid", "fibonacci", "random_sphere:1", "noisy_random"],
)
def test_laplacian_is_a_symmetric_graph_laplacian_with_positive_mass(name):
    _, surface = surface_of(name, estimate_normals=name.startswith(("random_s", "noisy")))
    op = surface.operator
    L = op.L.tocsr()
    assert abs(L - L.T).max() == 0.0
    diag = L.diagonal()
    assert np.all(diag > 0)
    assert np.max(np.abs(np.asarray(L.sum(axis=1)).ravel())) <= 1e-12 * diag.max()
    off = L - sp.diags(diag)
    assert off.max() <= 0.0
    assert op.weights.min() >= 0.0 and np.all(op.weights.diagonal() == 0)
    assert np.all(op.mass > 0) and np.all(np.isfinite(op.mass))


@pytest.mark.parametrize("name", ["random_plane:0", "random_plane:3", "grid", "jittered_grid"])
def test_planar_total_mass_is_the_area(name):
    """Σ mass equals the area covered by the points. Interior cells tile the plane exactly; a
    cell on the scan's edge is closed across its gap, so on a grid (edge points on the hull) the
    total differs from the convex hull's area by about 0.01·h per unit length of perimeter
    (C = 0.05). The edge of an irregular sample is not its convex hull: there the reference
    operator (robust_laplacian's tufted Delaunay) itself misses −0.23·h and −0.24·h per unit
    perimeter on random_plane:0 and :3 and −0.10·h on the jittered grid (measured); ours must
    stay within C = 0.25."""
    cloud, surface = surface_of(name)
    area, perimeter = convex_hull_area_perimeter(cloud.points)
    total = surface.operator.mass.sum()
    excess = (total - area) / (cloud.h * perimeter)
    edge = surface.edge.mask
    limit = 0.05 if name == "grid" else 0.25
    assert abs(excess) <= limit, (
        f"{name}: Σ mass {total:.6g} vs area {area:.6g}: excess {excess:.3f}·h per unit "
        f"perimeter (C = {limit}); edge-cell mass/h² ranges "
        f"{surface.operator.mass[edge].min() / cloud.h**2:.3f}–"
        f"{surface.operator.mass[edge].max() / cloud.h**2:.3f} (a half cell is about 0.5)"
    )


@pytest.mark.parametrize("name", ["random_plane:0", "grid"])
def test_planar_laplacian_of_linear_and_quadratic_functions(name):
    """Away from the edge, the cotan Laplacian annihilates linear functions and maps
    x² + y² (Δ = 4) to −4·mass, exactly (the Voronoi cell identity Σ w_ij |e_ij|² = 4·area)."""
    cloud, surface = surface_of(name)
    op = surface.operator
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    size = x.max() if name == "grid" else 1.0
    interior = distance_to_square_edge(cloud.points, size) > 4.0 * cloud.h
    if name == "grid":
        interior &= y <= y.max() - 4.0 * cloud.h
    assert interior.sum() > 100
    scale = op.L.diagonal()[interior].max()
    linear = 0.3 + 2.0 * x - 1.5 * y
    assert np.max(np.abs(op.L @ linear)[interior]) <= 1e-9 * scale * (np.abs(linear).max())
    quad = op.L @ (x * x + y * y)
    rel = np.abs(quad + 4.0 * op.mass)[interior] / op.mass[interior]
    assert rel.max() <= 1e-8, f"Δ(x²+y²) off by {rel.max():.2e} (relative) at interior points"


# ----------------------------------------------------------------------------------------------
# Laplace–Beltrami on the unit sphere


@pytest.mark.parametrize("name", ["fibonacci", "random_sphere:1", "random_sphere:7"])
def test_sphere_total_mass_is_four_pi(name):
    """Σ mass ≈ 4π: relative error ≤ C·h with C = 0.1 (measured about 0.02–0.05·h)."""
    cloud, surface = surface_of(name, estimate_normals=True)
    rel = abs(surface.operator.mass.sum() / (4.0 * np.pi) - 1.0)
    assert rel <= 0.1 * cloud.h, f"{name}: Σ mass off by {rel:.2e} relative, {rel / cloud.h:.3f}·h"


def test_sphere_first_harmonic_pointwise_on_fibonacci_sphere():
    """Δz = −2z on the unit sphere, i.e. L z ≈ 2·mass·z. On the near-uniform Fibonacci sampling
    the pointwise error of M⁻¹Lz − 2z is O(h): RMS ≤ C·h with C = 0.25, max ≤ 1·h."""
    cloud, surface = surface_of("fibonacci", estimate_normals=True)
    op = surface.operator
    z = cloud.points[:, 2]
    err = op.L @ z / op.mass - 2.0 * z
    rms, worst = np.sqrt(np.mean(err**2)), np.abs(err).max()
    assert rms <= 0.25 * cloud.h and worst <= 1.0 * cloud.h, (
        f"M⁻¹Lz − 2z: RMS {rms:.4f} = {rms / cloud.h:.3f}·h, max {worst:.4f} = "
        f"{worst / cloud.h:.3f}·h (h = {cloud.h:.4f})"
    )


@pytest.mark.parametrize("name", ["fibonacci", "random_sphere:1", "random_sphere:7"])
def test_sphere_first_harmonic_weakly_on_any_sampling(name):
    """On random samplings the cotan Laplacian converges weakly, not pointwise: tested against
    the smooth functions z, z + z³ and z·(1 + x), φᵀLz ≈ 2·φᵀMz with relative error ≤ C·h (C = 0.5), and
    the Rayleigh quotient zᵀLz / zᵀMz ≈ 2 (the first nonzero eigenvalue) within C·h."""
    cloud, surface = surface_of(name, estimate_normals=True)
    op = surface.operator
    x, z = cloud.points[:, 0], cloud.points[:, 2]
    rayleigh = (z @ (op.L @ z)) / (z @ (op.mass * z))
    assert abs(rayleigh / 2.0 - 1.0) <= 0.5 * cloud.h, f"{name}: Rayleigh quotient {rayleigh:.4f}"
    lz = op.L @ z
    for phi in (z, z + z**3, z * (1.0 + x)):
        rel = abs(phi @ lz - 2.0 * phi @ (op.mass * z)) / abs(2.0 * phi @ (op.mass * z))
        assert rel <= 0.5 * cloud.h, f"{name}: weak residual {rel:.2e} = {rel / cloud.h:.3f}·h"


# ----------------------------------------------------------------------------------------------
# Tangent gradient


#: The least-squares gradient adds 1e-9·trace to its 2×2 normal matrix (a Tikhonov guard for
#: degenerate neighbourhoods), which biases an exact linear fit by about 1e-9 times the
#: neighbourhood's condition number: "exact" means to 1e-7 relative here.
LINEAR_EXACT = 1e-7


@pytest.mark.parametrize("name", ["random_plane:0", "grid", "jittered_grid"])
def test_gradient_of_a_linear_function_on_a_plane_is_exact(name):
    cloud, surface = surface_of(name)
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    g = surface.gradient.grad(0.7 + 2.0 * x - 3.0 * y)
    err = np.abs(g - np.array([2.0, -3.0, 0.0])).max()
    assert err <= LINEAR_EXACT * np.hypot(2.0, 3.0), f"gradient error {err:.2e} at some point"


def test_gradient_within_a_domain_is_exact_where_the_domain_covers_the_neighbours():
    """grad(u, domain) treats outside neighbours as ghosts with u_i (zero Neumann): points whose
    gradient neighbours all lie in the domain are unaffected, and values outside are ignored."""
    cloud, surface = surface_of("random_plane:0")
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    domain = x < 0.5
    u = np.where(domain, 1.0 + x + 2.0 * y, 1e6)
    g = surface.gradient.grad(u, domain=domain)
    cols = surface.gradient.C.tocsr()
    outside = cols @ (~domain).astype(float)
    covered = domain & np.all(outside.reshape(3, -1) == 0, axis=0)
    assert covered.sum() > 500
    assert np.abs(g[covered] - np.array([1.0, 2.0, 0.0])).max() <= LINEAR_EXACT * np.sqrt(5.0)
    assert np.all(np.isfinite(g)) and np.abs(g[domain]).max() < 100.0


@pytest.mark.parametrize(
    ("name", "c_max", "c_rms"),
    [("fibonacci", 1.0, 0.3), ("random_sphere:1", 3.0, 0.6), ("random_sphere:7", 3.0, 0.6)],
)
def test_gradient_of_z_on_the_sphere_is_first_order(name, c_max, c_rms):
    """∇z on the unit sphere is e_z − (e_z·n)n. Error O(h): max ≤ c_max·h, RMS ≤ c_rms·h
    (Fibonacci is near-uniform; random sampling has worse-conditioned neighbourhoods)."""
    cloud, surface = surface_of(name, estimate_normals=True)
    n = cloud.normals
    exact = np.array([0.0, 0.0, 1.0]) - n[:, 2:3] * n
    g = surface.gradient.grad(cloud.points[:, 2])
    err = np.linalg.norm(g - exact, axis=1)
    assert err.max() <= c_max * cloud.h and np.sqrt(np.mean(err**2)) <= c_rms * cloud.h, (
        f"{name}: max {err.max():.4f} = {err.max() / cloud.h:.2f}·h, RMS "
        f"{np.sqrt(np.mean(err**2)) / cloud.h:.2f}·h (h = {cloud.h:.4f})"
    )
    tangent = np.abs(np.einsum("ij,ij->i", g, surface.normals))
    assert tangent.max() <= 1e-12


@pytest.mark.parametrize("name", ["noisy_fibonacci", "noisy_random"])
def test_gradient_on_a_noisy_sphere_stays_bounded(name):
    """Noise of 0.5·h along the normal perturbs the sampled z itself by 0.5·h, so slopes over one
    spacing carry O(0.5) errors: the error stays bounded (RMS ≤ 0.5, max ≤ 3, for |∇z| ≤ 1),
    never NaN, and the output is tangent to the estimated normals."""
    cloud, surface = surface_of(name, estimate_normals=True)
    n = cloud.normals
    exact = np.array([0.0, 0.0, 1.0]) - n[:, 2:3] * n
    g = surface.gradient.grad(cloud.points[:, 2])
    assert np.all(np.isfinite(g))
    err = np.linalg.norm(g - exact, axis=1)
    assert np.sqrt(np.mean(err**2)) <= 0.5 and err.max() <= 3.0, (
        f"{name}: RMS {np.sqrt(np.mean(err**2)):.3f}, max {err.max():.3f}"
    )
    assert np.abs(np.einsum("ij,ij->i", g, surface.normals)).max() <= 1e-12


# ----------------------------------------------------------------------------------------------
# The scan's open boundary


def test_open_boundary_of_a_planar_grid_is_its_perimeter():
    cloud, surface = surface_of("grid")
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    tol = 1e-9
    perimeter = (x < tol) | (x > x.max() - tol) | (y < tol) | (y > y.max() - tol)
    assert np.array_equal(surface.edge.mask, perimeter)
    assert np.array_equal(surface.operator.open_boundary, perimeter)
    # The outward direction points off the square.
    geometric = np.zeros_like(cloud.points)
    geometric[x < tol, 0] -= 1.0
    geometric[x > x.max() - tol, 0] += 1.0
    geometric[y < tol, 1] -= 1.0
    geometric[y > y.max() - tol, 1] += 1.0
    geometric /= np.maximum(np.linalg.norm(geometric, axis=1, keepdims=True), 1e-300)
    along = np.einsum("ij,ij->i", surface.edge.outward, geometric)[perimeter]
    assert along.min() >= np.cos(np.pi / 4) - 1e-9
    assert np.all(surface.edge.outward[~perimeter] == 0.0)


def test_open_boundary_of_a_plane_with_a_hole_is_perimeter_and_rim():
    """The hole's rim is the ring of points within one spacing of the hole (radius 6 h)."""
    cloud, surface = surface_of("hole")
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    r = np.linalg.norm(cloud.points - hole_centre(41, 1.0), axis=1)
    perimeter = (x == 0) | (x == 40) | (y == 0) | (y == 40)
    rim = r < 6.0 + cloud.h
    assert rim.sum() > 20
    assert np.array_equal(surface.edge.mask, perimeter | rim), (
        f"missed {int((~surface.edge.mask & (perimeter | rim)).sum())}, extra "
        f"{int((surface.edge.mask & ~(perimeter | rim)).sum())}"
    )
    # On the rim the outward direction points into the hole.
    to_centre = hole_centre(41, 1.0) - cloud.points[rim]
    to_centre /= np.linalg.norm(to_centre, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", surface.edge.outward[rim], to_centre).min() > 0.5


def test_closed_fibonacci_sphere_has_no_open_boundary():
    _, surface = surface_of("fibonacci", estimate_normals=True)
    assert not surface.edge.mask.any()
    assert not surface.operator.open_boundary.any()


@pytest.mark.parametrize("seed", [1, 7])
def test_closed_random_sphere_has_no_open_boundary(seed):
    """Irregular sampling of a closed surface: no point may be taken for the scan's edge with
    the surface's default neighbours."""
    cloud, surface = surface_of(f"random_sphere:{seed}", estimate_normals=True)
    flagged = int(surface.edge.mask.sum())
    open_cells = int(surface.operator.open_boundary.sum())
    assert flagged == 0 and open_cells == 0, (
        f"closed random sphere ({len(cloud)} points): {flagged} points flagged as the scan's "
        f"edge, {open_cells} Laplacian cells treated as open"
    )


@pytest.mark.parametrize("seed", [0, 3])
def test_exactly_planar_random_cloud_flags_only_its_border(seed):
    """No all-flagged bug on an exactly planar cloud: the hull's vertices are flagged, points
    farther than 3·h inside almost never (≤ 1 %, the criterion's chance rate on random
    samples), and the Laplacian's open cells are all near the border."""
    cloud, surface = surface_of(f"random_plane:{seed}")
    hull = ConvexHull(cloud.points[:, :2]).vertices
    assert surface.edge.mask[hull].all()
    inside = distance_to_square_edge(cloud.points, 1.0) > 3.0 * cloud.h
    false_rate = surface.edge.mask[inside].mean()
    assert false_rate <= 0.01, f"{false_rate:.2%} of interior points flagged"
    assert surface.edge.mask.mean() < 0.15
    far_open = surface.operator.open_boundary & inside
    assert not far_open.any(), (
        f"{int(far_open.sum())} Laplacian cells > 3·h inside the cloud were treated as open "
        f"(distance to the border "
        f"{distance_to_square_edge(cloud.points[far_open], 1.0) / cloud.h}·h)"
    )
