"""Direction and tool-axis fields against analytic solutions.

On flat surfaces (a plane, a cylinder) a constant direction is a parallel field, so a direction
given in one region must come back unchanged everywhere; on the unit sphere the direction
carried from a polar cap is the transport along the meridians. Each check runs on the clean
cloud and with noise of σ = 0.5 h along the normals, for the heat and the steady version; the
errors are taken in the cloud's own tangent planes (the field is tangent to the cloud's normals
by construction, so what remains is the transport's error). Then: confidence, unreached points,
the continuation far beyond the float64 underflow, invariances (hypothesis), and tool axes.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    angle_deg,
    cylinder_frame,
    fibonacci_sphere,
    in_tangent_planes,
    noisy,
    planar_grid,
    random_cylinder,
    random_plane,
    random_sphere,
    sphere_theta,
    two_patches,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop_vf.experiments.bench import meridian_transport
from teleop_vf.field.diffusion import SolverCache
from teleop_vf.field.regions import Segmentation
from teleop_vf.field.scalar_fields import FieldError
from teleop_vf.field.surface import build_surface
from teleop_vf.field.vector_fields import (
    TILT_CONFIDENCE,
    direction_field,
    orientation_field,
    tool_axis,
)

N = 6000
#: The source region: a geodesic disc of this many spacings.
DISC = 5.0
METHODS = ("heat", "laplace")
NOISE = (0.0, 0.5)


def _stats(error: np.ndarray) -> tuple[float, float]:
    return float(np.median(error)), float(np.percentile(error, 95))


def _surface(cloud, noise: float, viewpoint=None):
    c = noisy(cloud, seed=1, scale=noise) if noise else cloud
    return c, build_surface(c.points, viewpoint=viewpoint)


def _assert_unit_tangent(field, surface, where=None) -> None:
    d = field.direction if where is None else field.direction[where]
    n = surface.normals if where is None else surface.normals[where]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.abs(np.einsum("nc,nc->n", d, n)).max() <= 1e-12


# ------------------------------------------------------------------------------------------------
# Flat surfaces: a constant direction is reproduced everywhere


@pytest.fixture(scope="module")
def planes():
    return {noise: _surface(random_plane(N), noise) for noise in NOISE}


@pytest.fixture(scope="module")
def cylinders():
    return {noise: _surface(random_cylinder(N), noise) for noise in NOISE}


@pytest.mark.parametrize("noise", NOISE)
@pytest.mark.parametrize("method", METHODS)
def test_a_constant_direction_on_a_plane_is_reproduced_everywhere(planes, noise, method):
    cloud, surface = planes[noise]
    seed = np.array([0.15, 0.15, 0.0])
    region = (np.linalg.norm(surface.points - seed, axis=1) < DISC * cloud.h).astype(np.int64)
    f = direction_field(
        surface, Segmentation(region, ("source",)), [[1.0, 1.0, 0.3]], method=method
    )
    free = region == 0
    exact = in_tangent_planes(np.tile([1.0, 1.0, 0.0], (len(region), 1)), surface.normals)
    median, p95 = _stats(angle_deg(f.direction[free], exact[free]))
    assert median <= 1.0 and p95 <= 3.0, (median, p95)
    _assert_unit_tangent(f, surface)
    assert not f.unreached.any()
    assert f.confidence.min() > 0.9 and f.confidence.max() <= 1.0


@pytest.mark.parametrize("noise", NOISE)
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("along", [True, False], ids=["along the axis", "around"])
def test_a_constant_direction_on_a_cylinder_is_reproduced_everywhere(
    cylinders, noise, method, along
):
    cloud, surface = cylinders[noise]
    theta = np.arctan2(surface.points[:, 1], surface.points[:, 0])
    geodesic = np.hypot(theta, surface.points[:, 2] - np.pi)  # from (θ = 0, mid-height)
    region = (geodesic < DISC * cloud.h).astype(np.int64)
    around, axial = cylinder_frame(surface.points)
    exact = axial if along else around
    given_direction = [0.0, 0.0, 1.0] if along else [0.0, 1.0, 0.0]  # e_z, e_θ at θ = 0
    f = direction_field(
        surface, Segmentation(region, ("source",)), [given_direction], method=method
    )
    free = region == 0
    median, p95 = _stats(
        angle_deg(f.direction[free], in_tangent_planes(exact, surface.normals)[free])
    )
    assert median <= 1.0 and p95 <= 3.0, (median, p95)
    _assert_unit_tangent(f, surface)


# ------------------------------------------------------------------------------------------------
# The sphere: tangent, unit, the transport along the meridians, and potpourri3d


@pytest.fixture(scope="module")
def spheres():
    return {noise: _surface(fibonacci_sphere(N), noise) for noise in NOISE}


def _cap(surface, h):
    return (sphere_theta(surface.points) < DISC * h).astype(np.int64)


@pytest.mark.parametrize("noise", NOISE)
@pytest.mark.parametrize("method", METHODS)
def test_on_the_sphere_the_field_is_the_transport_along_the_meridians(spheres, noise, method):
    cloud, surface = spheres[noise]
    region = _cap(surface, cloud.h)
    f = direction_field(surface, Segmentation(region, ("cap",)), [[1.0, 0.0, 0.0]], method=method)
    _assert_unit_tangent(f, surface)
    away = (region == 0) & (np.degrees(sphere_theta(surface.points)) < 170.0)
    exact = in_tangent_planes(meridian_transport(surface.points), surface.normals)
    median, p95 = _stats(angle_deg(f.direction[away], exact[away]))
    assert median <= 1.0 and p95 <= 3.0, (median, p95)


def test_on_the_sphere_the_heat_field_matches_potpourri3d():
    """The same cap, the same data, the same cloud through potpourri3d's
    ``PointCloudHeatSolver.transport_tangent_vectors`` (geometry-central's point-cloud vector
    heat method with its own normals, frames and tufted-cover Laplacian): on the 10,000-point
    Fibonacci sphere the two fields differ by a median of 0.06° (p95 0.12°), while each is
    0.44° from the exact transport. ``teleop-vf bench`` states the difference at every size."""
    import potpourri3d as pp3d  # the reference extra, which the tests install

    cloud = fibonacci_sphere(10_000)
    surface = build_surface(cloud.points)
    region = _cap(surface, cloud.h)
    f = direction_field(surface, Segmentation(region, ("cap",)), [[1.0, 0.0, 0.0]])
    source = np.flatnonzero(region)
    data = in_tangent_planes(np.tile([1.0, 0.0, 0.0], (len(source), 1)), surface.normals[source])
    solver = pp3d.PointCloudHeatSolver(surface.points)
    bx, by, _ = solver.get_tangent_frames()
    coords = np.column_stack(
        [np.einsum("nc,nc->n", data, bx[source]), np.einsum("nc,nc->n", data, by[source])]
    )
    theirs = solver.transport_tangent_vectors(list(source), coords)
    theirs = in_tangent_planes(theirs[:, :1] * bx + theirs[:, 1:] * by, surface.normals)
    away = (region == 0) & (np.degrees(sphere_theta(surface.points)) < 170.0)
    median, p95 = _stats(angle_deg(f.direction[away], theirs[away]))
    assert median <= 0.2 and p95 <= 0.5, (median, p95)


# ------------------------------------------------------------------------------------------------
# Confidence, unreached points, far away


def _strip_ends(directions, method, heat_time_factor=1.0):
    """A 2 × 0.5 plane strip with a region at each end carrying ``directions``."""
    cloud = random_plane(4000, seed=3)
    points = cloud.points * np.array([2.0, 0.5, 1.0])
    surface = build_surface(points)
    region = np.where(points[:, 0] < 0.1, 1, np.where(points[:, 0] > 1.9, 2, 0))
    f = direction_field(
        surface,
        Segmentation(region, ("left", "right")),
        directions,
        method=method,
        heat_time_factor=heat_time_factor,
    )
    middle = np.abs(points[:, 0] - 1.0) < 0.02
    return f, region, middle


@pytest.mark.parametrize("method", METHODS)
def test_confidence_is_one_where_the_regions_agree(method):
    f, _, _ = _strip_ends([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]], method)
    assert f.confidence.min() > 1.0 - 1e-9
    np.testing.assert_allclose(f.direction[:, 1], 1.0, atol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_confidence_is_low_where_opposite_directions_cancel(method):
    f, region, middle = _strip_ends([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]], method)
    free = region == 0
    assert f.confidence[free].min() < 0.05
    assert np.median(f.confidence[middle]) < (0.05 if method == "laplace" else 0.8)
    # Near each region its own direction, with full confidence.
    assert f.confidence[free & (np.abs(f.direction[:, 1]) > 0.99)].size > 0
    assert np.all(np.isfinite(f.direction)) and np.all(np.isfinite(f.confidence))
    norm = np.linalg.norm(f.direction, axis=1)
    assert np.all((np.abs(norm - 1.0) < 1e-12) | (norm == 0.0))


def test_perpendicular_directions_meet_at_the_cosine_of_half_their_angle():
    """The steady field between +x and +y holds |X| = cos 45° where they meet halfway."""
    f, _, middle = _strip_ends([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], "laplace")
    np.testing.assert_allclose(np.median(f.confidence[middle]), np.cos(np.pi / 4), atol=0.02)


@pytest.mark.parametrize("method", METHODS)
def test_points_no_region_reaches_hold_zero_with_zero_confidence(method):
    cloud = two_patches(20)
    surface = build_surface(cloud.points, normals=cloud.normals)
    region = np.zeros(len(cloud), dtype=np.int64)
    region[:40] = 1  # a strip of the left patch
    f = direction_field(surface, Segmentation(region, ("left",)), [[1.0, 0.0, 0.0]], method=method)
    right = np.arange(len(cloud)) >= 400
    assert f.unreached[right].all() and not f.unreached[~right].any()
    np.testing.assert_array_equal(f.direction[right], 0.0)
    np.testing.assert_array_equal(f.confidence[right], 0.0)
    np.testing.assert_allclose(f.direction[~right], np.tile([1.0, 0.0, 0.0], (400, 1)), atol=1e-9)


def test_the_heat_field_carries_its_direction_beyond_the_float64_underflow():
    """One heat step with t = h² decays like exp(−d/h) and underflows float64 beyond about 700
    spacings; the continuation carries the direction and its confidence to the far end."""
    cloud = planar_grid(1000, 3)
    surface = build_surface(cloud.points, normals=cloud.normals)
    region = (cloud.points[:, 0] < 3).astype(np.int64)
    f = direction_field(surface, Segmentation(region, ("end",)), [[1.0, 0.5, 0.0]])
    assert not f.unreached.any()
    expected = np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0])
    np.testing.assert_allclose(f.direction, np.tile(expected, (len(cloud), 1)), atol=1e-9)
    assert f.confidence.min() > 1.0 - 1e-9


def test_region_points_keep_their_own_projected_direction():
    cloud = fibonacci_sphere(2000)
    surface = build_surface(cloud.points, normals=cloud.normals)
    region = (sphere_theta(surface.points) < 0.5).astype(np.int64)
    d = np.array([1.0, 2.0, 3.0])
    f = direction_field(surface, Segmentation(region, ("cap",)), [d])
    inside = region == 1
    own = in_tangent_planes(np.tile(d, (int(inside.sum()), 1)), surface.normals[inside])
    own /= np.linalg.norm(own, axis=1, keepdims=True)
    np.testing.assert_allclose(f.direction[inside], own, atol=1e-12)
    np.testing.assert_array_equal(f.confidence[inside], 1.0)


def test_a_direction_along_the_normal_everywhere_is_refused():
    cloud = planar_grid(20, 20)
    surface = build_surface(cloud.points, normals=cloud.normals)
    region = (cloud.points[:, 0] < 3).astype(np.int64)
    with pytest.raises(FieldError, match=r"'up'.*along the surface normal"):
        direction_field(surface, Segmentation(region, ("up",)), [[0.0, 0.0, 2.0]])
    with pytest.raises(FieldError, match="zero"):
        direction_field(surface, Segmentation(region, ("up",)), [[0.0, 0.0, 0.0]])
    with pytest.raises(FieldError, match="diffusion"):
        direction_field(surface, Segmentation(region, ("up",)), [[1.0, 0.0, 0.0]], method="wave")


def test_results_are_read_only():
    f, _, _ = _strip_ends([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], "heat")
    for array in (f.direction, f.confidence, f.gradient, f.unreached, f.transport_normals):
        with pytest.raises(ValueError):
            array[0] = 0


# ------------------------------------------------------------------------------------------------
# Invariants (hypothesis)


@pytest.fixture(scope="module")
def small_sphere():
    cloud = random_sphere(1500, seed=4)
    return cloud, build_surface(cloud.points)


def _random_regions(surface, seed: int, count: int) -> np.ndarray:
    """``count`` caps of radius 0.2 around random centres at least 0.4 apart: disjoint and
    whole (a cap squeezed to a few points by its neighbour could hold a direction along its
    normals only)."""
    rng = np.random.default_rng(seed)
    p = surface.points
    centres = [int(rng.integers(len(p)))]
    while len(centres) < count:
        far = np.flatnonzero(np.linalg.norm(p[:, None] - p[centres], axis=2).min(axis=1) > 0.4)
        centres.append(int(rng.choice(far)))
    region = np.zeros(len(p), dtype=np.int64)
    for r, c in enumerate(centres, start=1):
        region[np.linalg.norm(p - p[c], axis=1) < 0.2] = r
    return region


def _unit_vectors(seed: int, count: int) -> np.ndarray:
    d = np.random.default_rng(seed + 100).normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@settings(max_examples=15)
@given(
    seed=st.integers(0, 10_000),
    count=st.integers(1, 4),
    method=st.sampled_from(METHODS),
    time_factor=st.sampled_from([1.0, 10.0]),
)
def test_confidence_lies_in_zero_one_and_directions_are_unit_or_zero(
    small_sphere, seed, count, method, time_factor
):
    """|X| ≤ φ edge for edge (discrete Kato inequality): the transport only turns what the
    scalar step carries."""
    _, surface = small_sphere
    region = _random_regions(surface, seed, count)
    segmentation = Segmentation(region, tuple(f"r{i}" for i in range(1, region.max() + 1)))
    directions = _unit_vectors(seed, segmentation.count)
    f = direction_field(
        surface, segmentation, directions, method=method, heat_time_factor=time_factor
    )
    assert np.all(np.isfinite(f.direction)) and np.all(np.isfinite(f.confidence))
    assert f.confidence.min() >= 0.0 and f.confidence.max() <= 1.0
    norm = np.linalg.norm(f.direction, axis=1)
    assert np.all((np.abs(norm - 1.0) < 1e-12) | ((norm == 0.0) & (f.confidence == 0.0)))


def _rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@settings(max_examples=8)
@given(seed=st.integers(0, 10_000), method=st.sampled_from(METHODS))
def test_a_rotated_cloud_gives_the_rotated_field(small_sphere, seed, method):
    _, surface = small_sphere
    region = _random_regions(surface, seed, 2)
    segmentation = Segmentation(region, ("a", "b"))
    directions = _unit_vectors(seed, 2)
    rot = _rotation(seed)
    f = direction_field(surface, segmentation, directions, method=method)
    turned = build_surface(surface.points @ rot.T, normals=surface.normals @ rot.T)
    g = direction_field(turned, segmentation, directions @ rot.T, method=method)
    np.testing.assert_allclose(g.direction, f.direction @ rot.T, atol=1e-7)
    np.testing.assert_allclose(g.confidence, f.confidence, atol=1e-7)


@settings(max_examples=8)
@given(seed=st.integers(0, 10_000), method=st.sampled_from(METHODS))
def test_flipping_every_normal_leaves_the_field_unchanged(small_sphere, seed, method):
    """The direction is a vector of the cloud's frame: which side the normals face (and so the
    tangent frames and the sign of every transport angle) must not change it."""
    _, surface = small_sphere
    region = _random_regions(surface, seed, 2)
    segmentation = Segmentation(region, ("a", "b"))
    directions = _unit_vectors(seed, 2)
    f = direction_field(surface, segmentation, directions, method=method)
    flipped = build_surface(surface.points, normals=-surface.normals)
    g = direction_field(flipped, segmentation, directions, method=method)
    np.testing.assert_allclose(g.direction, f.direction, atol=1e-7)
    np.testing.assert_allclose(g.confidence, f.confidence, atol=1e-7)


# ------------------------------------------------------------------------------------------------
# Tool axes


@settings(max_examples=30)
@given(
    seed=st.integers(0, 10_000),
    tilt=st.floats(0.0, 89.9),
    confidence=st.floats(0.0, 1.0),
)
def test_the_tool_axis_is_unit_at_the_applied_tilt_from_minus_n(seed, tilt, confidence):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    direction = rng.normal(size=(50, 3))
    axis, applied, t = tool_axis(n, np.full(50, tilt), direction, np.full(50, confidence))
    np.testing.assert_allclose(np.linalg.norm(axis, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("nc,nc->n", axis, -n), np.cos(np.radians(applied)), atol=1e-12
    )
    np.testing.assert_allclose(applied, tilt * min(confidence / TILT_CONFIDENCE, 1.0), atol=1e-9)
    # It leans toward the tilt direction, which is a unit tangent.
    assert np.abs(np.einsum("nc,nc->n", t, n)).max() < 1e-12
    lean = np.einsum("nc,nc->n", axis, t)
    np.testing.assert_allclose(lean, np.sin(np.radians(applied)), atol=1e-12)


def _bands():
    """A unit plane with an upright band (x < 0.2) and a band tilted 30° toward +x (x > 0.8)."""
    cloud = random_plane(5000, seed=2)
    surface = build_surface(cloud.points, normals=cloud.normals)
    x = surface.points[:, 0]
    region = np.where(x < 0.2, 1, np.where(x > 0.8, 2, 0))
    return surface, Segmentation(region, ("upright", "lean")), x


def test_the_tilt_is_interpolated_between_the_regions_and_leans_toward_the_direction():
    surface, segmentation, x = _bands()
    o = orientation_field(surface, segmentation, [0.0, 30.0], directions=[None, [1.0, 0.0, 0.5]])
    np.testing.assert_allclose(np.linalg.norm(o.tool_axis, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("nc,nc->n", o.tool_axis, -surface.normals), np.cos(np.radians(o.tilt)), atol=1e-12
    )
    # Laplace between the bands: the tilt is linear in x; the direction is +x everywhere.
    free = segmentation.region == 0
    exact = 30.0 * (x - 0.2) / 0.6
    median, p95 = _stats(np.abs(o.tilt - exact)[free])
    assert median <= 0.25 and p95 <= 0.5, (median, p95)
    np.testing.assert_array_equal(o.tilt[segmentation.region == 1], 0.0)
    np.testing.assert_allclose(o.tilt[segmentation.region == 2], 30.0, atol=1e-9)
    expected = np.sin(np.radians(o.tilt))[:, None] * [1.0, 0.0, 0.0]
    expected += np.cos(np.radians(o.tilt))[:, None] * -surface.normals
    np.testing.assert_allclose(o.tool_axis, expected, atol=1e-9)
    # Upright: exactly −n.
    np.testing.assert_array_equal(
        o.tool_axis[segmentation.region == 1], -surface.normals[segmentation.region == 1]
    )


def test_the_tilt_fades_to_upright_where_its_direction_is_uncertain():
    surface, segmentation, x = _bands()
    toward = np.tile([1.0, 0.0, 0.0], (len(x), 1))
    confidence = np.clip(x, 0.0, 1.0)  # certain only beyond x = TILT_CONFIDENCE
    o = orientation_field(
        surface,
        segmentation,
        [10.0, 30.0],
        tilt_direction=toward,
        tilt_confidence=confidence,
        method="heat",
    )
    np.testing.assert_allclose(
        o.tilt, o.diffused_tilt * np.clip(confidence / TILT_CONFIDENCE, 0, 1), atol=1e-9
    )
    stop = np.zeros_like(toward)  # a flow that stops: no direction, no tilt
    o = orientation_field(surface, segmentation, [10.0, 30.0], tilt_direction=stop)
    np.testing.assert_array_equal(o.tilt, 0.0)
    np.testing.assert_array_equal(o.tool_axis, -surface.normals)


def test_orientation_errors():
    surface, segmentation, _ = _bands()
    with pytest.raises(FieldError, match=r"'lean'.*tilt direction"):
        orientation_field(surface, segmentation, [0.0, 30.0], directions=[None, None])
    with pytest.raises(FieldError, match=r"\[0, 90\)"):
        orientation_field(surface, segmentation, [0.0, 90.0], directions=[None, [1, 0, 0]])
    with pytest.raises(FieldError, match="tilt direction is needed"):
        orientation_field(surface, segmentation, [0.0, 30.0])


def test_fields_of_one_cloud_share_the_smoothed_normals_factorization():
    surface, segmentation, _ = _bands()
    cache = SolverCache()
    direction_field(surface, segmentation, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], cache=cache)
    assert cache.hits == 0
    direction_field(surface, segmentation, [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], cache=cache)
    assert cache.hits >= 2  # the smoothing step and the indicator's heat step


def test_on_a_long_cylinder_the_transport_is_exact_beyond_the_float64_underflow():
    """With the cylinder's exact normals the smallest rotation between neighbours is the
    parallel transport (about the axis), so e_θ and e_z come back exactly, here over 1,000
    spacings: the phases turn with the tangent frames, and past about 700 h the heat step is
    continued from the last reliable layer."""
    radius, around_h = 0.5, 20.0
    h = 2.0 * np.pi * radius / around_h
    n = 20_000
    cloud = random_cylinder(n, radius=radius, height=n * h * h / (2.0 * np.pi * radius))
    surface = build_surface(cloud.points, normals=cloud.normals)
    theta = np.arctan2(cloud.points[:, 1], cloud.points[:, 0])
    region = (np.hypot(radius * theta, cloud.points[:, 2] - 3 * h) < 3 * h).astype(np.int64)
    around, along = cylinder_frame(surface.points)
    for source, exact in (([0.0, 1.0, 0.0], around), ([0.0, 0.0, 1.0], along)):
        f = direction_field(
            surface,
            Segmentation(region, ("end",)),
            [source],
            transport_normals=cloud.normals,
        )
        assert not f.unreached.any()
        assert angle_deg(f.direction, exact).max() < 1e-6
        assert f.confidence.min() > 1.0 - 1e-9
