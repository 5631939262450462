"""The whole pipeline on a noisy synthetic partial view of the bunny: guidance and behaviour
fields, their output arrays, immutability and hand-over across threads."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from teleop_vf.experiments.data import load_bunny_mesh, synthetic_partial_view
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
    # every cleaned point is a 3 mm voxel's mean, near the input point it comes from
    gap = np.linalg.norm(arrays["points"] - view.points[src], axis=1)
    assert gap.max() <= np.sqrt(3) * 0.003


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
