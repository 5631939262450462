"""The whole pipeline on a noisy synthetic partial view of the bunny: guidance and behaviour
fields, their output arrays, immutability and hand-over across threads."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from teleop_vf.experiments.data import load_bunny_mesh, synthetic_partial_view
from teleop_vf.field.denoise import MAX_SHIFT_SIGMAS
from teleop_vf.field.pipeline import FieldResult, compute_field, result_arrays, write_result
from teleop_vf.field.query import FieldQuery
from teleop_vf.field.spec import load_spec

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
VIEWPOINT = [-0.05, 0.32, 0.42]

GUIDANCE_ARRAYS = (
    "points",
    "normals",
    "region",
    "boundary",
    "open_boundary",
    "value",
    "gradient",
    "source_index",
    "flow",
    "flow_strength",
    "obstacle_potential",
    "unreached",
)


@pytest.fixture(scope="module")
def view():
    return synthetic_partial_view(*load_bunny_mesh(), viewpoint=VIEWPOINT, n=20000, noise_std=0.001)


@pytest.fixture(scope="module")
def guidance(view) -> FieldResult:
    return compute_field(view, load_spec(CONFIGS / "field_guidance.yaml"))


@pytest.fixture(scope="module")
def force(view) -> FieldResult:
    return compute_field(view, load_spec(CONFIGS / "field_force.yaml"))


def test_guidance_result_layout(guidance, view):
    n = len(guidance.cloud)
    assert 1000 < n <= len(view)  # 3 mm voxels thin the view, they do not empty it
    assert guidance.behaviour is None and guidance.guidance is not None
    arrays = result_arrays(guidance)
    assert set(arrays) == set(GUIDANCE_ARRAYS)
    for name, array in arrays.items():
        assert len(array) == n, name
    assert arrays["points"].shape == arrays["normals"].shape == (n, 3)
    assert arrays["flow"].shape == arrays["gradient"].shape == (n, 3)
    assert arrays["region"].dtype.kind == "i"
    assert arrays["boundary"].dtype == bool and arrays["unreached"].dtype == bool
    # source_index maps back into the input view
    src = arrays["source_index"]
    assert src.min() >= 0 and src.max() < len(view)
    assert len(np.unique(src)) == n
    # every cleaned point is a 3 mm voxel's mean, near the input point it comes from, then moved
    # by the denoising (at most MAX_SHIFT_SIGMAS σ_n a pass)
    gap = np.linalg.norm(arrays["points"] - view.points[src], axis=1)
    d = guidance.denoising
    shift = 0.0 if d.method == "none" else d.passes * MAX_SHIFT_SIGMAS * d.noise.sigma
    assert gap.max() <= np.sqrt(3) * 0.003 + shift


@pytest.mark.parametrize("name", GUIDANCE_ARRAYS)
def test_guidance_output_array_has_no_nan(guidance, name):
    array = result_arrays(guidance)[name]
    if array.dtype.kind == "f":
        nan = np.isnan(array)
        assert not nan.any(), f"{name}: {int(nan.sum())} NaN of {len(array)}"


def test_guidance_field_arrays_have_no_nan(guidance):
    g = guidance.guidance
    for f in dataclasses.fields(g):
        value = getattr(g, f.name)
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            assert not np.isnan(value).any(), f.name


def test_guidance_reaches_every_free_point_with_a_unit_flow(guidance):
    g = guidance.guidance
    region = guidance.segmentation.region
    assert guidance.segmentation.names == ("hole", "goal")
    free = region == 0
    assert free.sum() > 0.9 * len(region)
    assert (region == 1).any() and (region == 2).any()
    assert not g.unreached.any()
    norm = np.linalg.norm(g.flow, axis=1)
    np.testing.assert_allclose(norm[free], 1.0, atol=1e-9)
    np.testing.assert_allclose(norm[g.obstacle], 1.0, atol=1e-9)  # pushed out of the obstacle
    np.testing.assert_array_equal(g.flow[g.target], 0.0)  # at rest inside the target
    # The flow is tangent: no component along the normal beyond the estimate's noise.
    along = np.abs(np.einsum("nc,nc->n", g.flow, guidance.surface.normals))
    assert np.median(along) < 0.05
    assert np.all(np.isfinite(g.target_log_potential[free]))
    assert np.all(np.isfinite(g.strength)) and np.all(g.strength >= 0)


def test_guidance_flow_leads_to_the_target(guidance):
    # Following the flow must shorten the path to the target: on the free points, the flow
    # points up the target potential (its log grows along the flow) almost everywhere.
    g = guidance.guidance
    free = guidance.segmentation.region == 0
    log_u = g.target_log_potential
    q = FieldQuery.from_result(guidance)
    step = guidance.surface.spacing
    points = guidance.surface.points[free]
    ahead = q.many(points + step * g.flow[free])
    behind = q.many(points - step * g.flow[free])
    up = log_u[ahead["index"]] >= log_u[behind["index"]]
    assert up.mean() > 0.95


def test_force_values_hold_inside_regions_and_stay_between_them(force):
    b = force.behaviour
    region = force.segmentation.region
    spec = force.spec
    for r, value in enumerate(spec.values, start=1):
        assert (region == r).any()
        np.testing.assert_array_equal(b.value[region == r], value)
    assert np.all(np.isfinite(b.value)) and np.all(np.isfinite(b.gradient))
    # Maximum principle of the Laplace interpolation (and the fallback is the smallest value).
    assert b.value.min() >= min(spec.values) - 1e-9
    assert b.value.max() <= max(spec.values) + 1e-9
    assert force.guidance is None and force.flow is None
    assert "flow" not in result_arrays(force)
    np.testing.assert_array_equal(force.boundary, result_arrays(force)["boundary"])


def test_result_is_frozen(guidance):
    with pytest.raises(dataclasses.FrozenInstanceError):
        guidance.boundary = np.zeros(3, bool)  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        guidance.spec = None  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        guidance.guidance.flow = np.zeros((1, 3))  # type: ignore[union-attr,misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        guidance.surface.spacing = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        guidance.segmentation.names = ("x",)  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        guidance.cloud.points = np.zeros((1, 3))  # type: ignore[misc]


def test_force_result_is_frozen(force):
    with pytest.raises(dataclasses.FrozenInstanceError):
        force.behaviour.value = np.zeros(3)  # type: ignore[union-attr,misc]


def test_cleaned_cloud_arrays_are_read_only(guidance):
    # PointCloud documents its arrays as read-only; the result's cloud and surface points are.
    assert not guidance.cloud.points.flags.writeable
    assert not guidance.surface.points.flags.writeable
    with pytest.raises(ValueError):
        guidance.cloud.points[0, 0] = 1.0


def test_field_query_of_a_result_is_read_only_and_answers_at_the_points(guidance):
    q = FieldQuery.from_result(guidance)
    for name in ("points", "normals", "region", "value", "gradient", "flow"):
        assert not getattr(q, name).flags.writeable, name
    pts = guidance.surface.points
    many = q.many(pts)
    np.testing.assert_array_equal(many["index"], np.arange(len(pts)))
    np.testing.assert_array_equal(many["region"], guidance.segmentation.region)
    s = q.at(pts[10] + 0.2 * guidance.surface.spacing * guidance.surface.normals[10])
    assert s.index == 10
    assert s.region == guidance.segmentation.region[10]


def test_result_computed_in_a_thread_is_read_in_the_main_thread(view, guidance):
    box: dict[str, object] = {}

    def work() -> None:
        try:
            box["result"] = compute_field(view, load_spec(CONFIGS / "field_guidance.yaml"))
        except BaseException as error:  # surfaced in the main thread below
            box["error"] = error

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert "error" not in box, box.get("error")
    result = box["result"]
    assert isinstance(result, FieldResult)
    # The same input gives the same field, whichever thread computed it.
    np.testing.assert_array_equal(result.segmentation.region, guidance.segmentation.region)
    np.testing.assert_allclose(result.flow, guidance.flow, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.value, guidance.value, rtol=1e-12, atol=0)
    q = FieldQuery.from_result(result)  # used in the main thread
    s = q.at(result.surface.points[0])
    assert s.index == 0
    assert np.all(np.isfinite(s.flow))


def test_write_result_round_trip(tmp_path, guidance):
    path = write_result(guidance, tmp_path / "field.npz")
    with np.load(path) as data:
        saved = {k: data[k] for k in data.files}
    for name, array in result_arrays(guidance).items():
        np.testing.assert_array_equal(saved[name], array)


# ------------------------------------------------------------------------------------------------
# Direction and orientation fields on the same view


@pytest.fixture(scope="module")
def directions(view) -> FieldResult:
    return compute_field(view, load_spec(CONFIGS / "field_direction.yaml"))


@pytest.fixture(scope="module")
def orientation(view) -> FieldResult:
    return compute_field(view, load_spec(CONFIGS / "field_orientation.yaml"))


def _unit_or_zero(v: np.ndarray) -> None:
    norm = np.linalg.norm(v, axis=1)
    assert np.all((np.abs(norm - 1.0) < 1e-12) | (norm == 0.0))


def test_direction_result_layout_and_values(directions):
    d = directions.direction
    assert d is not None and directions.behaviour is directions.guidance is None
    arrays = result_arrays(directions)
    assert {"direction", "direction_confidence", "unreached"} <= set(arrays)
    assert "tool_axis" not in arrays and "flow" not in arrays
    n = len(directions.cloud)
    assert arrays["direction"].shape == (n, 3) and arrays["direction_confidence"].shape == (n,)
    for name, array in arrays.items():
        if array.dtype.kind == "f":
            assert np.all(np.isfinite(array)), name
    _unit_or_zero(d.direction)
    normals = directions.surface.normals
    assert np.abs(np.einsum("nc,nc->n", d.direction, normals)).max() < 1e-12
    assert d.confidence.min() >= 0.0 and d.confidence.max() <= 1.0
    np.testing.assert_array_equal(arrays["value"], d.confidence)
    # Inside each region its own direction, projected onto the tangent planes.
    for r, region in enumerate(directions.spec.regions, start=1):
        inside = directions.segmentation.region == r
        given = np.tile(region.direction, (int(inside.sum()), 1))
        own = given - np.einsum("nc,nc->n", given, normals[inside])[:, None] * normals[inside]
        own /= np.linalg.norm(own, axis=1, keepdims=True)
        np.testing.assert_allclose(d.direction[inside], own, atol=1e-12)
    free = directions.segmentation.region == 0
    assert np.median(d.confidence[free]) > 0.8
    # The query interpolates the direction as the flow.
    s = directions.query(directions.surface.points[5])
    np.testing.assert_allclose(s.flow, d.direction[5], atol=0.01)  # blended with 3 neighbours


def test_orientation_result_layout_and_axes(orientation):
    o = orientation.orientation
    assert o is not None and orientation.direction is None
    arrays = result_arrays(orientation)
    assert {"tool_axis", "tilt", "tilt_direction", "tilt_confidence"} <= set(arrays)
    for name, array in arrays.items():
        if array.dtype.kind == "f":
            assert np.all(np.isfinite(array)), name
    n = orientation.surface.normals
    np.testing.assert_allclose(np.linalg.norm(o.tool_axis, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("nc,nc->n", o.tool_axis, -n), np.cos(np.radians(o.tilt)), atol=1e-12
    )
    region = orientation.segmentation.region
    np.testing.assert_array_equal(o.tilt[region == 1], 0.0)
    np.testing.assert_allclose(o.tilt[region == 2], 30.0, atol=1e-9)
    free = region == 0
    assert 0.0 <= o.tilt[free].min() and o.tilt[free].max() <= 30.0 + 1e-9
    _unit_or_zero(o.tilt_direction)
    np.testing.assert_array_equal(arrays["value"], o.tilt)


def test_orientation_along_a_guidance_flow_leans_with_the_flow(view):
    result = compute_field(view, load_spec(CONFIGS / "field_orientation_flow.yaml"))
    o = result.orientation
    flow = compute_field(view, load_spec(CONFIGS / "field_guidance.yaml")).guidance.flow
    np.testing.assert_allclose(o.tilt_direction, flow, atol=1e-9)  # the same cleaned cloud
    moving = np.linalg.norm(flow, axis=1) > 0
    np.testing.assert_array_equal(o.tilt[~moving], 0.0)  # the tilt fades where the flow stops
    lean = np.einsum("nc,nc->n", o.tool_axis, flow)
    np.testing.assert_allclose(lean, np.sin(np.radians(o.tilt)), atol=1e-12)


def test_direction_and_orientation_results_are_frozen(directions, orientation):
    with pytest.raises(dataclasses.FrozenInstanceError):
        directions.direction.direction = np.zeros((1, 3))  # type: ignore[union-attr,misc]
    with pytest.raises(ValueError):
        directions.direction.confidence[0] = 0.5  # type: ignore[union-attr]
    with pytest.raises(ValueError):
        orientation.orientation.tool_axis[0, 0] = 1.0  # type: ignore[union-attr]


def test_direction_and_orientation_results_are_written(tmp_path, directions, orientation):
    from plyfile import PlyData

    for result, vector in ((directions, "direction"), (orientation, "tool_axis")):
        expected = result_arrays(result)[vector]
        with np.load(write_result(result, tmp_path / f"{vector}.npz")) as a:
            np.testing.assert_array_equal(a[vector], expected)
        vertex = PlyData.read(str(write_result(result, tmp_path / f"{vector}.ply")))["vertex"]
        ply = np.column_stack([vertex[f"{vector}_{axis}"] for axis in "xyz"])
        np.testing.assert_allclose(ply, expected, atol=1e-6)


def test_orientation_along_a_direction_field_leans_with_its_directions(view, directions):
    spec = {
        "field": "orientation",
        "diffusion": "heat",
        "tilt_direction": {"spec": str(CONFIGS / "field_direction.yaml")},
        "regions": [
            {"name": "lean", "select": {"sphere": {"center": [-0.015, 0.135, 0.04], "radius": 0.03}}, "tilt_deg": 25},
        ],
    }  # fmt: skip
    result = compute_field(view, spec)
    o = result.orientation
    d = directions.direction  # the same spec's field on the same cleaned cloud
    np.testing.assert_allclose(o.tilt_direction, d.direction, atol=1e-9)
    np.testing.assert_allclose(o.tilt_confidence, d.confidence, atol=1e-12)
    np.testing.assert_allclose(o.diffused_tilt, 25.0, atol=1e-9)  # one region: 25° everywhere
    full = d.confidence >= 0.5
    np.testing.assert_allclose(o.tilt[full], 25.0, atol=1e-9)
    np.testing.assert_allclose(o.tilt[~full], 50.0 * d.confidence[~full], atol=1e-9)
