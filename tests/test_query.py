"""Point queries of a field: nearest point, projection, interpolation, and the grid's fallback.

The reference for "nearest" is scipy's cKDTree on the same points. Fields are analytic (linear
values, constant gradients, chosen flows) so every interpolated quantity has an exact answer or a
rigorous bound.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from teleop_vf.field.query import QUERY_NEIGHBORS, FieldQuery, SurfaceSample

A = np.array([0.7, -1.3, 0.4])  # the linear field f(p) = A·p + B
B = 2.0


def _grid_plane(m: int = 40, h: float = 0.01) -> tuple[np.ndarray, float]:
    """An m × m regular grid in z = 0 with spacing h, corner at the origin."""
    u, v = np.meshgrid(np.arange(m) * h, np.arange(m) * h, indexing="ij")
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(m * m)]), h


def _jittered_plane(m: int = 40, h: float = 0.01, seed: int = 0) -> tuple[np.ndarray, float]:
    points, h = _grid_plane(m, h)
    rng = np.random.default_rng(seed)
    points[:, :2] += rng.uniform(-0.3 * h, 0.3 * h, size=(len(points), 2))
    return points, h


def _sphere(n: int = 3000, radius: float = 0.5) -> tuple[np.ndarray, float]:
    """A Fibonacci sphere centred at the origin and its nominal spacing sqrt(area / n)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    points = radius * np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return points, radius * np.sqrt(4.0 * np.pi / n)


def _plane_query(points: np.ndarray, h: float, flow: np.ndarray | None = None) -> FieldQuery:
    n = len(points)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    region = (points[:, 0] > 0.5 * points[:, 0].max()).astype(np.int64)
    grad = np.tile([A[0], A[1], 0.0], (n, 1))  # the tangent gradient of f on z = 0
    return FieldQuery(points, normals, region, points @ A + B, grad, h, flow)


def _sphere_query(points: np.ndarray, h: float, flow: np.ndarray | None = None) -> FieldQuery:
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    region = (points[:, 2] > 0.3).astype(np.int64) + 2 * (points[:, 2] < -0.3)
    grad = A - (normals @ A)[:, None] * normals
    return FieldQuery(points, normals, region, points @ A + B, grad, h, flow)


def _swirl(points: np.ndarray) -> np.ndarray:
    """Unit tangent flow around the z axis on the sphere, zero near the poles (|z| > 0.45 R)."""
    t = np.column_stack([-points[:, 1], points[:, 0], np.zeros(len(points))])
    norm = np.linalg.norm(t, axis=1, keepdims=True)
    flow = np.divide(t, norm, out=np.zeros_like(t), where=norm > 0)
    flow[np.abs(points[:, 2]) > 0.45 * np.linalg.norm(points[0])] = 0.0
    return flow


def _near(points: np.ndarray, h: float, count: int, seed: int, scale: float) -> np.ndarray:
    """Query points: random cloud points moved by Gaussian offsets of std scale·h."""
    rng = np.random.default_rng(seed)
    base = points[rng.integers(0, len(points), count)]
    return base + rng.normal(scale=scale * h, size=(count, 3))


def _idw_bound(tree: cKDTree, x: np.ndarray, slope: float) -> float:
    """A rigorous error bound of the 4-neighbour inverse-distance interpolation of a linear
    field f with |∇f| = slope. The weights are positive and sum to 1, so the interpolated value is
    f(p̄) at the weighted mean p̄ of the 4 neighbours, which lies in their convex hull; hence
    |f(p̄) − f(x)| ≤ slope·max_i |p_i − x| = slope·d₄. IDW reproduces constants, not linear
    fields: the error is first order in h (d₄ ≈ h), so a C·h² tolerance would be unsound; d₄ is
    the sharp bound (attained when one neighbour dominates the weights)."""
    d, _ = tree.query(x, k=QUERY_NEIGHBORS)
    return slope * float(np.max(d)) * (1 + 1e-9) + 1e-12


# ------------------------------------------------------------------------------------------------
# On a plane


def test_plane_at_returns_the_nearest_point_and_projects_onto_the_plane():
    points, h = _jittered_plane()
    q = _plane_query(points, h)
    tree = cKDTree(points)
    xs = _near(points, h, 200, seed=1, scale=0.4)
    xs[:, 2] = np.random.default_rng(2).uniform(-0.5 * h, 0.5 * h, len(xs))  # off the plane
    for x in xs:
        s = q.at(x)
        d, i = tree.query(x)
        assert s.index == i
        assert s.distance == pytest.approx(d, rel=1e-12, abs=1e-15)
        assert s.region == q.region[i]
        # On z = 0 the normal is exactly ±z and the projection keeps x and y.
        assert abs(np.linalg.norm(s.normal) - 1.0) < 1e-12
        np.testing.assert_allclose(np.abs(s.normal), [0.0, 0.0, 1.0], atol=1e-12)
        assert abs(s.point[2]) < 1e-12
        np.testing.assert_allclose(s.point[:2], x[:2], rtol=0, atol=1e-15)


def test_plane_value_of_a_linear_field_within_the_idw_bound():
    points, h = _jittered_plane()
    q = _plane_query(points, h)
    tree = cKDTree(points)
    slope = float(np.linalg.norm(A[:2]))
    errors = []
    for x in _near(points[(points[:, 0] > 0.05) & (points[:, 1] > 0.05)], h, 300, 3, 0.4):
        x[2] = 0.2 * h
        exact = A[0] * x[0] + A[1] * x[1] + B  # f on the plane at the projected point
        error = abs(q.at(x).value - exact)
        assert error <= _idw_bound(tree, x, slope)
        errors.append(error / (slope * h))
    # Not only bounded: on average well below one spacing's worth of change.
    assert np.mean(errors) < 0.5


def test_plane_value_is_exact_where_the_four_neighbours_are_equidistant():
    # At the centre of a grid cell the four corners are the 4 nearest, equally weighted, and their
    # mean is the centre: IDW then reproduces a linear field to rounding.
    points, h = _grid_plane()
    q = _plane_query(points, h)
    for i, j in [(3, 4), (10, 10), (20, 31), (37, 2)]:
        x = np.array([(i + 0.5) * h, (j + 0.5) * h, 0.3 * h])
        s = q.at(x)
        assert s.value == pytest.approx(A[0] * x[0] + A[1] * x[1] + B, rel=0, abs=1e-12)


def test_constant_gradient_and_value_are_reproduced_exactly():
    points, h = _jittered_plane()
    n = len(points)
    q = FieldQuery(
        points,
        np.tile([0.0, 0.0, 1.0], (n, 1)),
        np.zeros(n, np.int64),
        np.full(n, 3.25),
        np.tile([0.1, -0.2, 0.0], (n, 1)),
        h,
    )
    for x in _near(points, h, 50, seed=4, scale=1.0):
        s = q.at(x)
        assert s.value == pytest.approx(3.25, rel=1e-14)
        np.testing.assert_allclose(s.gradient, [0.1, -0.2, 0.0], rtol=1e-13, atol=1e-16)
        np.testing.assert_array_equal(s.flow, np.zeros(3))  # no flow given: zero, not NaN


def test_flows_that_cancel_give_zero_not_nan():
    # Flow +x left of the cell's middle and −x right of it: at the cell centre the four equally
    # weighted corners cancel exactly.
    points, h = _grid_plane()
    flow = np.zeros_like(points)
    flow[:, 0] = np.where(points[:, 0] < 10.4 * h, 1.0, -1.0)
    q = _plane_query(points, h, flow)
    s = q.at(np.array([10.5 * h, 7.5 * h, 0.0]))
    assert np.all(np.isfinite(s.flow))
    np.testing.assert_array_equal(s.flow, np.zeros(3))
    m = q.many(np.array([[10.5 * h, 7.5 * h, 0.0], [3.2 * h, 5.1 * h, 0.0]]))
    np.testing.assert_array_equal(m["flow"][0], np.zeros(3))
    np.testing.assert_allclose(m["flow"][1], [1.0, 0.0, 0.0], atol=1e-15)


# ------------------------------------------------------------------------------------------------
# On a sphere


def test_sphere_at_nearest_projection_normal_value_and_flow():
    points, h = _sphere()
    q = _sphere_query(points, h, _swirl(points))
    tree = cKDTree(points)
    slope = float(np.linalg.norm(A))
    for x in _near(points, h, 300, seed=5, scale=0.5):
        s = q.at(x)
        d, i = tree.query(x)
        assert s.index == i
        assert s.distance == pytest.approx(d, rel=1e-12)
        assert s.region == q.region[i]
        assert abs(np.linalg.norm(s.normal) - 1.0) < 1e-12
        # The normal is a blend of true normals within a few spacings: within 0.1 rad of radial.
        assert s.normal @ (s.point / np.linalg.norm(s.point)) > np.cos(0.1)
        # The projection lies on the tangent plane through the nearest point, along the normal.
        p0 = points[i]
        assert abs((s.point - p0) @ s.normal) < 1e-12
        np.testing.assert_allclose(np.cross(x - s.point, s.normal), 0.0, atol=1e-12)
        # ... and close to the sphere: a tangent plane departs from it by ≈ t²/2R.
        assert abs(np.linalg.norm(s.point) - 0.5) < (2 * h) ** 2
        # Linear field: the convex-hull bound, measured from the projected point.
        _, idx = tree.query(x, k=QUERY_NEIGHBORS)
        bound = slope * np.max(np.linalg.norm(points[idx] - s.point, axis=1)) + 1e-12
        assert abs(s.value - (A @ s.point + B)) <= bound
        fn = np.linalg.norm(s.flow)
        assert fn == 0.0 or abs(fn - 1.0) < 1e-12


def test_sphere_flow_is_unit_on_the_swirl_and_zero_at_the_poles():
    points, h = _sphere()
    q = _sphere_query(points, h, _swirl(points))
    equator = q.at(np.array([0.51, 0.0, 0.0]))
    np.testing.assert_allclose(equator.flow, [0.0, 1.0, 0.0], atol=0.05)
    assert np.linalg.norm(equator.flow) == pytest.approx(1.0, abs=1e-12)
    pole = q.at(np.array([0.0, 0.0, 0.52]))
    np.testing.assert_array_equal(pole.flow, np.zeros(3))


def test_at_and_many_agree():
    points, h = _sphere()
    q = _sphere_query(points, h, _swirl(points))
    xs = _near(points, h, 400, seed=6, scale=1.0)
    many = q.many(xs)
    assert set(many) == {f.name for f in dataclasses.fields(SurfaceSample)}
    for k, x in enumerate(xs):
        s = q.at(x)
        assert s.index == many["index"][k]
        assert s.region == many["region"][k]
        for name in ("point", "normal", "gradient", "flow"):
            np.testing.assert_allclose(getattr(s, name), many[name][k], rtol=1e-12, atol=1e-14)
        assert s.value == pytest.approx(many["value"][k], rel=1e-12)
        assert s.distance == pytest.approx(many["distance"][k], rel=1e-12)


def test_many_shapes_and_a_single_row():
    points, h = _grid_plane(10)
    q = _plane_query(points, h)
    m = q.many(np.array([0.011, 0.02, 0.001]))  # one point, reshaped to (1, 3)
    assert m["index"].shape == (1,)
    assert m["point"].shape == (1, 3)
    assert m["value"].shape == (1,)


# ------------------------------------------------------------------------------------------------
# Far from the cloud: beyond the grid's cells the answer must still be the true nearest point


@pytest.mark.parametrize(
    "offset",
    [
        [0.0, 0.0, 1.0],  # high above the plane's middle
        [-3.0, -3.0, 0.0],  # far outside the grid's corner, in the plane
        [50.0, -20.0, 7.0],
        [0.5, 1.2, -0.05],  # beyond one edge by a few cells
        [0.5, 1.02, 0.0],  # just beyond one edge, within a cell (the clamped cell answers)
        [-0.02, 0.5, 0.01],  # just before the grid's origin
        [0.2, 0.0, 0.04],  # a few cells above the surface, inside the grid's footprint
    ],
)
def test_far_query_on_a_plane_is_the_true_nearest(offset):
    points, h = _jittered_plane()
    q = _plane_query(points, h)
    tree = cKDTree(points)
    x = np.asarray(offset, dtype=float) * points.max(axis=0).max()
    d, i = tree.query(x)
    s = q.at(x)
    assert s.index == i
    assert s.distance == pytest.approx(d, rel=1e-12)
    assert q.many(x[None])["index"][0] == i
    assert np.isfinite(s.value)
    assert abs(s.point[2]) < 1e-9 * max(1.0, np.linalg.norm(x))  # still projected on z = 0


@pytest.mark.parametrize("scale", [0.0, 0.3, 0.9, 1.5, 4.0, 40.0])
def test_far_query_around_a_sphere_is_the_true_nearest(scale):
    # Points inside the sphere (the centre included, equidistant from all: skipped), just outside
    # it and far away in every direction.
    points, h = _sphere()
    q = _sphere_query(points, h)
    tree = cKDTree(points)
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    xs = 0.5 * scale * directions if scale > 0 else rng.normal(scale=0.05, size=(40, 3))
    d, i = tree.query(xs)
    for k, x in enumerate(xs):
        s = q.at(x)
        assert np.linalg.norm(points[s.index] - x) == pytest.approx(d[k], rel=1e-12)
        assert s.index == i[k]


@pytest.mark.parametrize(
    "bad", [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf], [np.nan, np.nan, np.nan]]
)
def test_non_finite_queries_raise_value_error(bad):
    points, h = _grid_plane(10)
    q = _plane_query(points, h)
    with pytest.raises(ValueError, match="finite"):
        q.at(np.array(bad, dtype=float))
    with pytest.raises(ValueError, match="finite"):
        q.many(np.array([[0.01, 0.01, 0.0], bad], dtype=float))


def test_query_arrays_are_read_only_copies():
    points, h = _grid_plane(10)
    value = points @ A
    mine = points.copy()
    q = FieldQuery(
        mine,
        np.tile([0.0, 0.0, 1.0], (len(points), 1)),
        np.zeros(len(points), np.int64),
        value,
        np.zeros_like(points),
        h,
    )
    for name in ("points", "normals", "region", "value", "gradient", "flow"):
        array = getattr(q, name)
        assert not array.flags.writeable, name
        with pytest.raises(ValueError):
            array[0] = 0
    before = q.at(np.array([0.0, 0.0, 0.001]))
    mine[:] = 5.0  # the caller's array is not the query's
    value[:] = -1.0
    after = q.at(np.array([0.0, 0.0, 0.001]))
    assert after.index == before.index == 0
    assert after.value == before.value
    assert mine.flags.writeable  # and the caller's array was not frozen
    with pytest.raises(dataclasses.FrozenInstanceError):
        after.value = 1.0  # type: ignore[misc]


# ------------------------------------------------------------------------------------------------
# Property: the single query's nearest index is cKDTree's


@st.composite
def _cloud_and_queries(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(st.integers(5, 600))
    kind = draw(st.sampled_from(["blob", "plane", "sphere", "clustered"]))
    rng = np.random.default_rng(seed)
    if kind == "blob":
        points = rng.normal(size=(n, 3)) * rng.uniform(0.01, 10.0, size=3)
    elif kind == "plane":
        points = np.column_stack([rng.uniform(0, 1, size=(n, 2)), np.zeros(n)])
    elif kind == "sphere":
        points = rng.normal(size=(n, 3))
        points /= np.linalg.norm(points, axis=1, keepdims=True)
    else:  # a few tight clusters far apart: most grid cells empty
        centres = rng.uniform(-5, 5, size=(4, 3))
        points = centres[rng.integers(0, 4, n)] + rng.normal(scale=0.01, size=(n, 3))
    points = points + draw(st.floats(-100.0, 100.0))
    spacing = float(np.mean(cKDTree(points).query(points, k=2)[0][:, 1]))
    spacing = max(spacing, 1e-6)
    # Query offsets from random cloud points, from within one spacing to far beyond the cloud.
    scale = draw(st.sampled_from([0.1, 1.0, 5.0, 100.0])) * spacing
    xs = points[rng.integers(0, n, 20)] + rng.normal(scale=scale, size=(20, 3))
    return points, spacing, xs


@settings(derandomize=True, deadline=None, max_examples=60)
@given(_cloud_and_queries())
def test_at_index_is_the_kd_tree_nearest(data):
    points, spacing, xs = data
    n = len(points)
    q = FieldQuery(
        points,
        np.tile([0.0, 0.0, 1.0], (n, 1)),
        np.zeros(n, np.int64),
        np.zeros(n),
        np.zeros((n, 3)),
        spacing,
    )
    tree = cKDTree(points)
    d, i = tree.query(xs)
    for k, x in enumerate(xs):
        s = q.at(x)
        if s.index != i[k]:  # ties aside: then both must be at the same distance
            assert np.linalg.norm(points[s.index] - x) == pytest.approx(d[k], rel=1e-12)
        assert s.distance == pytest.approx(d[k], rel=1e-9, abs=1e-12)
