"""Behaviour and guidance fields: exact solutions, bounds, the flow's contracts, and agents
integrated along the flow.

Tolerances are derived from the spacing h of the sampling; each constant C is stated.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    fibonacci_sphere,
    hemisphere,
    jittered_grid,
    planar_grid,
    random_plane,
    sphere_theta,
    strip,
    two_patches,
)

from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.regions import BoxSelector, IndexSelector, SphereSelector, segment
from teleop_vf.field.scalar_fields import (
    FieldError,
    behaviour_field,
    guidance_field,
    tangent_gradient_of,
    unit_vectors,
)
from teleop_vf.field.surface import build_surface

_CACHE: dict[str, tuple] = {}


def cached(name, make, exact_normals=True):
    """(cloud, surface) built once per session."""
    if name not in _CACHE:
        cloud = make()
        normals = cloud.normals if exact_normals else None
        _CACHE[name] = (cloud, build_surface(cloud.points, normals=normals))
    return _CACHE[name]


def select(mask):
    return IndexSelector(tuple(int(i) for i in np.flatnonzero(mask)))


def sphere():
    return cached("fibonacci_3000", lambda: fibonacci_sphere(3000), exact_normals=False)


# ----------------------------------------------------------------------------------------------
# Behaviour fields


def test_laplace_behaviour_field_between_two_caps_is_the_analytic_solution():
    """Values 2 on the cap θ ≤ 30° and 5 on θ ≥ 120°: on Ω0 the field is
    5 + (2 − 5)·(a + b ln tan(θ/2)) with the two-level harmonic a + b ln tan(θ/2) (1 at 30°, 0 at
    120°). Error O(h): max ≤ C·h·|Δg| with C = 1.5."""
    cloud, surface = sphere()
    theta = sphere_theta(cloud.points)
    north, south = theta <= np.radians(30), theta >= np.radians(120)
    seg = segment(PointCloud(cloud.points), [("north", select(north)), ("south", select(south))])
    field = behaviour_field(surface, seg, [2.0, 5.0], method="laplace")

    def f(t):
        return np.log(np.tan(0.5 * t))

    w = (f(theta) - f(np.radians(120))) / (f(np.radians(30)) - f(np.radians(120)))
    exact = 5.0 + (2.0 - 5.0) * w
    free = seg.region == 0
    err = np.abs(field.value - exact)[free]
    assert err.max() <= 1.5 * cloud.h * 3.0, (
        f"max error {err.max():.4f} = {err.max() / (3 * cloud.h):.2f}·h·|Δg|, RMS "
        f"{np.sqrt(np.mean(err**2)) / (3 * cloud.h):.2f}·h·|Δg| (h = {cloud.h:.4f})"
    )
    assert np.all(field.value[north] == 2.0) and np.all(field.value[south] == 5.0)
    assert field.method == "laplace" and field.time is None
    assert not field.unconstrained.any()
    assert field.gradient.shape == (len(cloud), 3) and np.all(np.isfinite(field.gradient))


@pytest.mark.parametrize("method", ["laplace", "heat"])
def test_behaviour_field_holds_region_values_and_stays_within_them(method):
    """Three regions on a plane, values −1, 0.5, 4: each region holds its own value, and the
    interpolation over Ω0 stays within [min, max] of the values (maximum principle)."""
    cloud, surface = cached("jittered_61", lambda: jittered_grid(61, 61, seed=4))
    values = [-1.0, 0.5, 4.0]
    seg = segment(
        PointCloud(cloud.points),
        [
            ("a", SphereSelector((10.0, 10.0, 0.0), 4.0)),
            ("b", SphereSelector((50.0, 15.0, 0.0), 5.0)),
            ("c", BoxSelector((20.0, 45.0, -1.0), (40.0, 50.0, 1.0))),
        ],
    )
    field = behaviour_field(surface, seg, values, method=method, heat_time_factor=4.0)
    for r, v in enumerate(values, start=1):
        assert np.all(field.value[seg.mask(r)] == v)
    free = seg.region == 0
    assert np.all(np.isfinite(field.value))
    assert field.value[free].min() >= -1.0 - 1e-12 and field.value[free].max() <= 4.0 + 1e-12
    assert not field.unconstrained.any()
    if method == "heat":
        assert field.time == pytest.approx(4.0 * surface.spacing**2)


@pytest.mark.parametrize(("method", "length"), [("laplace", 200), ("heat", 200), ("heat", 1600)])
def test_behaviour_field_is_monotone_between_two_regions_along_a_strip(method, length):
    """Strip with value 1 at x ≤ 2 and 3 at the far end: along every row the field rises
    monotonically from 1 to 3. At 1600 spacings the heat responses underflow float64 in the
    middle; the field must stay defined there (not the fallback)."""
    cloud, surface = cached(f"strip_{length}x5", lambda: strip(length, 5))
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    seg = segment(
        PointCloud(cloud.points),
        [
            ("low", BoxSelector((-1.0, -1.0, -1.0), (2.5, 10.0, 1.0))),
            ("high", BoxSelector((length - 3.5, -1.0, -1.0), (length + 1.0, 10.0, 1.0))),
        ],
    )
    field = behaviour_field(surface, seg, [1.0, 3.0], method=method)
    assert np.all(np.isfinite(field.value)) and not field.unconstrained.any()
    for row in np.unique(y):
        on_row = np.flatnonzero(y == row)
        v = field.value[on_row[np.argsort(x[on_row])]]
        steps = np.diff(v)
        assert steps.min() >= -1e-12, f"row y = {row}: the field decreases by {-steps.min():.2e}"
        assert v[0] == 1.0 and v[-1] == 3.0
    middle = np.abs(x - 0.5 * (length - 1)) <= 1.0
    assert np.all((field.value[middle] > 1.5) & (field.value[middle] < 2.5))


@pytest.mark.parametrize("method", ["laplace", "heat"])
def test_patch_without_a_region_gets_the_fallback_and_is_flagged(method):
    cloud, surface = cached("two_patches", lambda: two_patches(20, 1.0, 10.0))
    n = len(cloud)
    left = np.arange(n) < n // 2
    x = cloud.points[:, 0]
    seg = segment(
        PointCloud(cloud.points),
        [("a", select(left & (x <= 1.0))), ("b", select(left & (x >= 18.0)))],
    )
    field = behaviour_field(surface, seg, [2.0, 6.0], method=method)
    assert not np.isnan(field.value).any() and not np.isnan(field.gradient).any()
    assert np.array_equal(field.unconstrained, ~left)
    assert field.fallback == 2.0 and np.all(field.value[~left] == 2.0)
    free_left = left & (seg.region == 0)
    assert field.value[free_left].min() >= 2.0 and field.value[free_left].max() <= 6.0
    explicit = behaviour_field(surface, seg, [2.0, 6.0], method=method, fallback=-3.0)
    assert np.all(explicit.value[~left] == -3.0)


def test_behaviour_field_rejects_bad_inputs():
    cloud, surface = cached("two_patches", lambda: two_patches(20, 1.0, 10.0))
    pc = PointCloud(cloud.points)
    seg = segment(pc, [("a", SphereSelector((0.0, 0.0, 0.0), 2.0))])
    with pytest.raises(FieldError, match="no region"):
        behaviour_field(surface, segment(pc, []), [])
    with pytest.raises(FieldError):
        behaviour_field(surface, seg, [1.0, 2.0])
    with pytest.raises(FieldError):
        behaviour_field(surface, seg, [])
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(FieldError, match="finite"):
            behaviour_field(surface, seg, [bad])
    with pytest.raises(FieldError, match="unknown"):
        behaviour_field(surface, seg, [1.0], method="poisson")


def test_unit_vectors_never_give_nan():
    v = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e-30, 0.0, 0.0]])
    d, mag = unit_vectors(v, floor=1e-20)
    assert np.allclose(d[0], [0.6, 0.8, 0.0]) and np.all(d[1:] == 0.0)
    assert np.allclose(mag, [5.0, 0.0, 1e-30]) and not np.isnan(d).any()


def test_compiled_gradient_is_the_operators_gradient():
    """The one-pass kernel gives TangentGradient.grad, on the whole cloud and in a sub-domain."""
    cloud, surface = cached("sphere_2000", lambda: fibonacci_sphere(2000))
    u = np.sin(3.0 * cloud.points[:, 0]) + cloud.points[:, 1] * cloud.points[:, 2]
    domain = cloud.points[:, 2] > 0.2
    g = surface.gradient
    for where in (None, domain):
        ref = g.grad(u) if where is None else g.grad(u, domain=where)
        assert np.abs(tangent_gradient_of(g, u, where) - ref).max() <= 1e-12 * np.abs(ref).max()


# ----------------------------------------------------------------------------------------------
# Guidance fields on a plane: obstacle disc between the starts and a target disc

PLANES = {
    "grid": lambda: planar_grid(61, 61),
    "jittered": lambda: jittered_grid(61, 61, seed=4),
    "random": lambda: random_plane(61 * 61, 60.0, seed=5),
}
OBSTACLE_CENTRE, OBSTACLE_RADIUS = np.array([30.0, 30.0, 0.0]), 7.0
TARGET_CENTRE, TARGET_RADIUS = np.array([52.0, 30.0, 0.0]), 4.0


def plane_guidance(kind):
    key = f"guidance_{kind}"
    if key not in _CACHE:
        cloud, surface = cached(f"plane_{kind}", PLANES[kind])
        seg = segment(
            PointCloud(cloud.points),
            [
                ("obstacle", SphereSelector(tuple(OBSTACLE_CENTRE), OBSTACLE_RADIUS)),
                ("target", SphereSelector(tuple(TARGET_CENTRE), TARGET_RADIUS)),
            ],
        )
        _CACHE[key] = (cloud, surface, seg, guidance_field(surface, seg, ["obstacle", "target"]))
    return _CACHE[key]


def conormal_to(points, normals, weights, inside):
    """For points of ``inside`` with neighbours (in the operator's graph) outside it: the unit
    tangent direction Σ_j w_ij (p_j − p_i) over those neighbours; zero elsewhere."""
    w = weights.tocoo()
    cross = inside[w.row] & ~inside[w.col]
    acc = np.zeros_like(points)
    np.add.at(
        acc, w.row[cross], w.data[cross, None] * (points[w.col[cross]] - points[w.row[cross]])
    )
    acc -= np.einsum("ij,ij->i", acc, normals)[:, None] * normals
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.where(norm > 0, acc / np.where(norm > 0, norm, 1.0), 0.0)


@pytest.mark.parametrize("kind", list(PLANES))
def test_guidance_flow_is_unit_or_zero_outward_in_obstacles_and_zero_in_targets(kind):
    cloud, surface, seg, g = plane_guidance(kind)
    flow = g.flow
    assert not np.isnan(flow).any() and not np.isnan(g.strength).any()
    mag = np.linalg.norm(flow, axis=1)
    assert np.all((np.abs(mag - 1.0) <= 1e-12) | (mag == 0.0))
    assert np.all(flow[g.target] == 0.0)
    free = seg.region == 0
    assert np.all(mag[free] > 0.0) and not g.unreached.any()
    assert np.abs(np.einsum("ij,ij->i", flow, surface.normals)).max() <= 1e-12
    # Inside the obstacle the flow points away from its centre (tangentially).
    out = cloud.points - OBSTACLE_CENTRE
    out -= np.einsum("ij,ij->i", out, surface.normals)[:, None] * surface.normals
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    along = np.einsum("ij,ij->i", flow, out)[g.obstacle]
    assert (along > 0).mean() >= 0.95, f"only {(along > 0).mean():.1%} of obstacle points outward"


@pytest.mark.parametrize("kind", list(PLANES))
def test_guidance_flow_never_points_into_the_obstacle_or_off_the_edge(kind):
    """At free points next to the obstacle, no component along the co-normal toward it (the
    discrete border's direction, Σ w_ij (p_j − p_i) over obstacle neighbours j); at the scan's
    edge, no component along its outward direction."""
    cloud, surface, seg, g = plane_guidance(kind)
    free = seg.region == 0
    toward = conormal_to(cloud.points, surface.normals, surface.operator.weights, ~g.obstacle)
    rim = free & (np.linalg.norm(toward, axis=1) > 0)
    assert rim.sum() > 20
    into = np.einsum("ij,ij->i", g.flow, toward)[rim]
    assert into.max() <= 1e-9, f"flow component {into.max():.3g} into the obstacle"
    edge = surface.edge.mask
    off = np.einsum("ij,ij->i", g.flow, surface.edge.outward)[edge]
    assert off.max() <= 1e-9, f"flow component {off.max():.3g} off the scan's edge"
    if kind == "grid":  # the square's own sides: no component leaving through any of them
        x, y = cloud.points[:, 0], cloud.points[:, 1]
        assert g.flow[x == 0, 0].min() >= -1e-9 and g.flow[x == 60, 0].max() <= 1e-9
        assert g.flow[y == 0, 1].min() >= -1e-9 and g.flow[y == 60, 1].max() <= 1e-9


def integrate(points, normals, flow, tree, start, h, stop_at, avoid, steps=3000):
    """Move along the flow with steps of 0.5·h, reading it at the nearest cloud point and
    projecting back onto that point's tangent plane. Returns (reached, entered, n_steps)."""
    p = np.asarray(start, dtype=np.float64)
    for k in range(steps):
        _, j = tree.query(p)
        if avoid[j]:
            return False, True, k
        if stop_at[j]:
            return True, False, k
        p = p + 0.5 * h * flow[j]
        _, j = tree.query(p)
        p = p - np.dot(p - points[j], normals[j]) * normals[j]
    return False, False, steps


def segment_hits_disc(a, b, centre, radius):
    d = b - a
    s = np.clip(np.dot(centre - a, d) / np.dot(d, d), 0.0, 1.0)
    return np.linalg.norm(a + s * d - centre) < radius


@pytest.mark.parametrize("kind", list(PLANES))
def test_agents_following_the_flow_reach_the_target_around_the_obstacle(kind):
    """61 starts on three sides of the scan, the obstacle disc between most of them and the
    target: every agent reaches the target and none ever enters the obstacle, including those
    whose straight line to the target crosses the obstacle."""
    cloud, surface, _, g = plane_guidance(kind)
    starts = (
        [np.array([2.0, y, 0.0]) for y in np.linspace(2.0, 58.0, 41)]
        + [np.array([x, 2.0, 0.0]) for x in np.linspace(6.0, 26.0, 10)]
        + [np.array([x, 58.0, 0.0]) for x in np.linspace(6.0, 26.0, 10)]
    )
    behind = [
        s for s in starts if segment_hits_disc(s, TARGET_CENTRE, OBSTACLE_CENTRE, OBSTACLE_RADIUS)
    ]
    assert len(starts) >= 50 and len(behind) >= 5
    failures = []
    for s in starts:
        reached, entered, k = integrate(
            cloud.points,
            surface.normals,
            g.flow,
            surface.tree,
            s,
            surface.spacing,
            g.target,
            g.obstacle,
        )
        if not reached:
            failures.append((tuple(s[:2]), "entered the obstacle" if entered else f"{k} steps"))
    assert not failures, f"{len(failures)} of {len(starts)} agents failed: {failures[:5]}"


def test_agents_on_a_hemisphere_go_around_an_obstacle_at_the_pole():
    """Curved partial scan: starts at θ = 60° on one side, the target at θ = 60° on the other,
    an obstacle cap over the pole (θ ≤ 25°) across every great circle between them."""
    cloud, surface = cached("hemisphere_8000", lambda: hemisphere(8000), exact_normals=False)
    theta = sphere_theta(cloud.points)
    pole = theta <= np.radians(25)

    def at(t, phi):
        return np.array([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)])

    target = np.linalg.norm(cloud.points - at(np.radians(60), 0.0), axis=1) <= 0.15
    seg = segment(PointCloud(cloud.points), [("pole", select(pole)), ("goal", select(target))])
    g = guidance_field(surface, seg, ["obstacle", "target"])
    assert not np.isnan(g.flow).any()
    starts = [at(np.radians(60), np.pi + d) for d in np.linspace(-0.8, 0.8, 50)]
    failures = []
    for s in starts:
        reached, entered, k = integrate(
            cloud.points,
            surface.normals,
            g.flow,
            surface.tree,
            s,
            surface.spacing,
            g.target,
            g.obstacle,
        )
        if not reached:
            failures.append("entered" if entered else f"{k} steps")
    assert not failures, f"{len(failures)} of {len(starts)} agents failed: {failures[:5]}"


def test_guidance_flow_is_defined_at_the_far_end_of_a_long_strip():
    """2200 spacings from the target the heat step's potential is about e^−1800, far below the
    float64 range: the flow is still a unit vector toward the target at every free point."""
    cloud, surface = cached("strip_2200x3", lambda: strip(2200, 3))
    seg = segment(PointCloud(cloud.points), [("goal", BoxSelector((-1, -1, -1), (2.5, 3, 1)))])
    g = guidance_field(surface, seg, ["target"])
    free = seg.region == 0
    assert not g.unreached.any()
    assert np.all(np.isfinite(g.target_log_potential[free]))
    assert g.target_log_potential[free].min() < -1000.0
    mag = np.linalg.norm(g.flow[free], axis=1)
    assert np.all(np.abs(mag - 1.0) <= 1e-12), f"{int((mag < 0.5).sum())} free points without flow"
    assert g.flow[free, 0].max() <= -0.9, "flow not toward the target everywhere"
    far = free & (cloud.points[:, 0] >= 2190)
    assert np.all(g.flow[far, 0] < -0.9) and np.all(g.strength[far] > 0)


def test_guidance_flow_is_zero_where_no_target_is_reachable():
    cloud, surface = cached("two_patches", lambda: two_patches(20, 1.0, 10.0))
    n = len(cloud)
    left = np.arange(n) < n // 2
    seg = segment(PointCloud(cloud.points), [("goal", SphereSelector((5.0, 5.0, 0.0), 2.5))])
    g = guidance_field(surface, seg, ["target"])
    assert np.array_equal(g.unreached, ~left)
    assert np.all(g.flow[~left] == 0.0) and not np.isnan(g.flow).any()
    assert np.all(g.target_log_potential[~left] == -np.inf)
    free_left = left & (seg.region == 0)
    assert np.all(np.abs(np.linalg.norm(g.flow[free_left], axis=1) - 1.0) <= 1e-12)


def test_guidance_field_rejects_bad_roles():
    cloud, surface = cached("two_patches", lambda: two_patches(20, 1.0, 10.0))
    seg = segment(PointCloud(cloud.points), [("a", SphereSelector((5.0, 5.0, 0.0), 2.5))])
    with pytest.raises(FieldError):
        guidance_field(surface, seg, ["target", "obstacle"])
    with pytest.raises(FieldError, match="unknown role"):
        guidance_field(surface, seg, ["goal"])
    with pytest.raises(FieldError, match="target"):
        guidance_field(surface, seg, ["obstacle"])


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])


@pytest.mark.parametrize("n", [3000, 12000])
def test_geodesic_distance_on_the_sphere_is_the_polar_angle(n):
    """Heat-method distance from a polar cap θ ≤ 0.05 on the unit sphere: exact θ − 0.05. The
    heat method with t = h² is accurate to about a percent of the distances involved (Crane et
    al. 2013 report mean errors near 1 % on meshes); measured here: max 0.026 / 0.017 and RMS
    0.012 / 0.010 at 3k / 12k points, for distances up to π. Bounds: max ≤ 1 %, RMS ≤ 0.5 % of π."""
    from teleop_vf.field.scalar_fields import geodesic_distance
    from teleop_vf.field.surface import build_surface

    p = _fibonacci_sphere(n)
    surface = build_surface(p, normals=p)
    source = p[:, 2] > np.cos(0.05)
    d = geodesic_distance(surface, source)
    exact = np.maximum(np.arccos(np.clip(p[:, 2], -1, 1)) - 0.05, 0.0)
    err = np.abs(d.distance - exact)
    h = surface.spacing
    assert np.all(np.isfinite(d.distance)) and not d.unreached.any()
    assert np.all(d.distance[source] == 0.0)
    assert err.max() <= 0.01 * np.pi, f"max error {err.max():.4f} (h = {h:.4f})"
    assert np.sqrt(np.mean(err**2)) <= 0.005 * np.pi
    # its gradient is a unit tangent field pointing away from the source
    away = d.gradient[~source] @ np.array([0.0, 0.0, -1.0])
    assert np.mean(away > 0) > 0.99


def test_geodesic_distance_is_infinite_where_unreachable():
    from teleop_vf.field.scalar_fields import geodesic_distance
    from teleop_vf.field.surface import build_surface

    a = _fibonacci_sphere(800)
    p = np.vstack([a, a + np.array([5.0, 0.0, 0.0])])
    surface = build_surface(p, normals=np.vstack([a, a]))
    source = np.zeros(len(p), dtype=bool)
    source[:5] = True
    d = geodesic_distance(surface, source)
    assert np.all(np.isfinite(d.distance[:800]))
    assert np.all(np.isinf(d.distance[800:])) and d.unreached[800:].all()
