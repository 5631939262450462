"""The field specification: every selector kind, every field kind, and each error message.

``parse_spec`` takes the parsed YAML document (a dict); ``load_spec`` reads a real file. Every
error is a :class:`SpecError` whose single line names the offending entry.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from teleop_vf.field.regions import (
    BoxSelector,
    ColorSelector,
    IndexSelector,
    LabelSelector,
    SphereSelector,
)
from teleop_vf.field.spec import (
    CleaningSpec,
    FieldSpec,
    RegionSpec,
    SpecError,
    load_spec,
    parse_spec,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

SPHERE = {"sphere": {"center": [0.0, 0.0, 0.0], "radius": 0.1}}


def _spec(*regions: dict, **top) -> dict:
    return {"regions": list(regions), **top}


def _region(name: str = "a", select: dict | None = None, **behaviour) -> dict:
    if not behaviour:
        behaviour = {"value": 1.0}
    return {"name": name, "select": SPHERE if select is None else select, **behaviour}


def _error(data, *keywords: str) -> str:
    """The SpecError message of ``parse_spec(data)``; it is one line holding every keyword."""
    with pytest.raises(SpecError) as info:
        parse_spec(data)
    message = str(info.value)
    assert "\n" not in message, message
    for keyword in keywords:
        assert keyword in message, f"{keyword!r} not in {message!r}"
    return message


# ------------------------------------------------------------------------------------------------
# Valid specs


def test_label_selector():
    spec = parse_spec(_spec(_region(select={"label": 3})))
    assert spec.regions[0].select == LabelSelector(3)


def test_label_selector_accepts_negative_labels():
    assert parse_spec(_spec(_region(select={"label": -1}))).regions[0].select == LabelSelector(-1)


def test_color_selector_with_default_and_explicit_tolerance():
    default = parse_spec(_spec(_region(select={"color": [255, 0, 0]}))).regions[0].select
    assert default == ColorSelector((255.0, 0.0, 0.0), 30.0)
    explicit = parse_spec(_spec(_region(select={"color": [0, 0, 255], "tol": 12.5})))
    assert explicit.regions[0].select == ColorSelector((0.0, 0.0, 255.0), 12.5)


def test_sphere_selector():
    sel = parse_spec(
        _spec(_region(select={"sphere": {"center": [1, 2.5, -3], "radius": 0.25}}))
    ).regions[0]
    assert sel.select == SphereSelector((1.0, 2.5, -3.0), 0.25)


def test_box_selector():
    spec = parse_spec(_spec(_region(select={"box": {"min": [0, 0, 0], "max": [1, 2, 3]}})))
    assert spec.regions[0].select == BoxSelector((0.0, 0.0, 0.0), (1.0, 2.0, 3.0))


def test_indices_selector():
    spec = parse_spec(_spec(_region(select={"indices": [0, 5, 9]})))
    assert spec.regions[0].select == IndexSelector((0, 5, 9))


def test_defaults_of_a_minimal_spec():
    spec = parse_spec(_spec(_region(value=5)))
    assert spec == FieldSpec(regions=(RegionSpec("a", SphereSelector((0.0, 0.0, 0.0), 0.1), 5.0),))
    assert spec.field == "laplace"
    assert spec.heat_time_factor == 1.0
    assert spec.fallback is None
    assert spec.cleaning == CleaningSpec(None, None, 2.0, "auto")
    assert spec.viewpoint is None
    assert spec.values == [5.0]
    assert isinstance(spec.regions[0].value, float)


def test_regions_keep_their_order_and_default_names():
    spec = parse_spec(
        {
            "regions": [
                {"select": {"label": 1}, "value": 5},
                {"name": "firm", "select": {"label": 2}, "value": 20},
                {"select": {"label": 3}, "value": -1.5},
            ]
        }
    )
    assert [r.name for r in spec.regions] == ["region1", "firm", "region3"]
    assert spec.values == [5.0, 20.0, -1.5]


def test_every_top_level_option():
    spec = parse_spec(
        _spec(
            _region("soft", value=5.0),
            _region("firm", select={"label": 2}, value=20.0),
            field="heat",
            heat_time_factor=100,
            fallback=7,
            viewpoint=[0.0, 0.3, 0.4],
            cleaning={"voxel_size": 0.003, "outlier_neighbors": 16, "outlier_std_ratio": 2.5},
        )
    )
    assert spec.field == "heat"
    assert spec.heat_time_factor == 100.0
    assert spec.fallback == 7.0
    assert spec.viewpoint == (0.0, 0.3, 0.4)
    assert spec.cleaning == CleaningSpec(0.003, 16, 2.5)
    assert isinstance(spec.cleaning.outlier_neighbors, int)


def test_empty_or_null_cleaning_is_no_cleaning():
    assert parse_spec(_spec(_region(), cleaning=None)).cleaning == CleaningSpec()
    assert parse_spec(_spec(_region(), cleaning={})).cleaning == CleaningSpec()


def test_guidance_roles():
    spec = parse_spec(
        _spec(
            _region("hole", role="obstacle"),
            _region("goal", select={"label": 2}, role="target"),
            field="guidance",
        )
    )
    assert spec.roles == ["obstacle", "target"]
    assert all(r.value is None for r in spec.regions)


def test_guidance_without_obstacle_is_fine():
    assert parse_spec(_spec(_region(role="target"), field="guidance")).roles == ["target"]


@pytest.mark.parametrize("kind", ["laplace", "heat"])
def test_value_fields(kind):
    assert parse_spec(_spec(_region(value=-2), field=kind)).field == kind


def test_spec_is_frozen():
    spec = parse_spec(_spec(_region()))
    with pytest.raises(AttributeError):
        spec.field = "heat"  # type: ignore[misc]
    with pytest.raises(AttributeError):
        spec.regions[0].value = 2.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "name",
    ["field_force", "field_force_heat", "field_guidance", "field_by_label", "field_by_color"],
)
def test_example_configs_load(name):
    spec = load_spec(CONFIGS / f"{name}.yaml")
    assert spec.regions
    if spec.field == "guidance":
        assert "target" in spec.roles
    else:
        assert all(math.isfinite(v) for v in spec.values)


# ------------------------------------------------------------------------------------------------
# Errors: the document and its top-level keys


@pytest.mark.parametrize("data", [None, [], ["regions"], "regions", 3])
def test_document_must_be_a_mapping(data):
    _error(data, "mapping")


def test_unknown_top_level_keys_are_named():
    _error(_spec(_region(), colour="red", speed=1), "unknown spec key", "colour", "speed")


def test_unknown_field_kind():
    _error(_spec(_region(), field="poisson"), "unknown field kind", "poisson")


@pytest.mark.parametrize("regions", [None, [], {}, "soft", {"name": "a"}])
def test_regions_must_be_a_non_empty_list(regions):
    _error({"regions": regions}, "regions", "Dirichlet")


def test_missing_regions():
    _error({"field": "laplace"}, "regions")


@pytest.mark.parametrize("entry", [3, "soft", None, ["name", "a"]])
def test_region_must_be_a_mapping(entry):
    _error({"regions": [_region(), entry]}, "regions[1]", "mapping")


@pytest.mark.parametrize("name", ["", 3, None, ["a"]])
def test_region_name_must_be_a_non_empty_string(name):
    _error(_spec(_region(name=name)), "regions[0].name", "non-empty string")


def test_unknown_region_keys_are_named():
    _error(_spec(_region("soft", value=1, force=3, colour=1)), "region 'soft'", "colour", "force")


def test_duplicate_names():
    _error(_spec(_region("a"), _region("a", select={"label": 1})), "unique")


def test_duplicate_default_names():
    # An explicit name that equals another region's default name is a duplicate too.
    _error(
        {"regions": [{"select": {"label": 1}, "value": 1}, _region("region1", value=2)]},
        "unique",
    )


# ------------------------------------------------------------------------------------------------
# Errors: values and roles


def test_value_field_needs_a_value():
    _error(_spec({"name": "soft", "select": SPHERE}), "region 'soft'", "value")


def test_heat_field_needs_a_value():
    _error(_spec({"name": "soft", "select": SPHERE}, field="heat"), "soft", "value")


@pytest.mark.parametrize("value", ["5", None, True, [5.0], {"n": 5}])
def test_value_must_be_a_number(value):
    _error(_spec(_region("soft", value=value)), "region 'soft'.value", "must be a number")


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_value_must_be_finite(value):
    _error(_spec(_region("soft", value=value)), "region 'soft'.value", "finite")


@pytest.mark.parametrize("role", [None, "goal", "Target", 1])
def test_guidance_role_must_be_obstacle_or_target(role):
    behaviour = {} if role is None else {"role": role}
    data = _spec({"name": "hole", "select": SPHERE, **behaviour}, field="guidance")
    _error(data, "region 'hole'", "obstacle or target")


def test_guidance_needs_a_target():
    _error(_spec(_region("hole", role="obstacle"), field="guidance"), "target", "Dirichlet region")


# ------------------------------------------------------------------------------------------------
# Errors: selectors


@pytest.mark.parametrize("select", [None, {}, [("label", 1)], "label 1", 1])
def test_select_must_be_a_non_empty_mapping(select):
    data = _spec({"name": "soft", "select": select, "value": 1})
    _error(data, "region 'soft'.select", "mapping")


def test_missing_select():
    _error(_spec({"name": "soft", "value": 1}), "region 'soft'.select")


@pytest.mark.parametrize(
    "select",
    [{"label": 1, "color": [1, 2, 3]}, {"tol": 5}, {"sphere": SPHERE["sphere"], "indices": [1]}],
)
def test_select_needs_exactly_one_selector(select):
    _error(_spec(_region("soft", select=select)), "region 'soft'.select", "exactly one")


def test_unknown_selector_kind():
    _error(_spec(_region("soft", select={"cylinder": 1})), "unknown selector", "cylinder")


@pytest.mark.parametrize("label", [1.5, "1", True, None, [1]])
def test_label_must_be_an_integer(label):
    _error(_spec(_region("soft", select={"label": label})), "select.label", "integer")


@pytest.mark.parametrize("color", [[255, 0], [255, 0, 0, 0], "red", 255, None])
def test_color_must_be_three_numbers(color):
    _error(_spec(_region("soft", select={"color": color})), "select.color", "list of 3 numbers")


def test_color_component_must_be_a_number():
    _error(_spec(_region("soft", select={"color": [255, "0", 0]})), "select.color[1]", "number")


@pytest.mark.parametrize("tol", [0, -5, "wide", math.nan])
def test_color_tolerance_must_be_a_positive_number(tol):
    _error(_spec(_region("soft", select={"color": [1, 2, 3], "tol": tol})), "select.tol")


@pytest.mark.parametrize("sphere", [[0, 0, 0, 1], 0.1, None])
def test_sphere_must_be_a_mapping(sphere):
    _error(_spec(_region("soft", select={"sphere": sphere})), "select.sphere", "center")


def test_sphere_needs_a_center():
    _error(_spec(_region(select={"sphere": {"radius": 1}})), "select.sphere.center", "3 numbers")


@pytest.mark.parametrize("radius", [None, 0, -1, "big", math.inf])
def test_sphere_radius_must_be_a_positive_finite_number(radius):
    sphere = {"center": [0, 0, 0]} if radius is None else {"center": [0, 0, 0], "radius": radius}
    _error(_spec(_region(select={"sphere": sphere})), "select.sphere.radius")


def test_sphere_center_must_be_finite():
    sphere = {"center": [0, math.nan, 0], "radius": 1}
    _error(_spec(_region(select={"sphere": sphere})), "select.sphere.center[1]", "finite")


@pytest.mark.parametrize("box", [[0, 0, 0, 1, 1, 1], None])
def test_box_must_be_a_mapping(box):
    _error(_spec(_region(select={"box": box})), "select.box", "min")


@pytest.mark.parametrize(
    ("box", "where"),
    [
        ({"max": [1, 1, 1]}, "select.box.min"),
        ({"min": [0, 0, 0]}, "select.box.max"),
        ({"min": [0, 0], "max": [1, 1, 1]}, "select.box.min"),
        ({"min": [0, 0, 0], "max": [1, "1", 1]}, "select.box.max[1]"),
    ],
)
def test_box_corners_must_be_three_numbers(box, where):
    _error(_spec(_region(select={"box": box})), where)


@pytest.mark.parametrize("indices", [3, "0, 5", [0, 1.5], [0, True], None])
def test_indices_must_be_a_list_of_integers(indices):
    _error(_spec(_region(select={"indices": indices})), "select.indices", "list of integers")


# ------------------------------------------------------------------------------------------------
# Errors: the other options


@pytest.mark.parametrize("factor", [0, -1, "1e3", math.inf, True])
def test_heat_time_factor_must_be_a_positive_finite_number(factor):
    _error(_spec(_region(), field="heat", heat_time_factor=factor), "heat_time_factor")


@pytest.mark.parametrize("fallback", ["low", math.nan, [1.0]])
def test_fallback_must_be_a_finite_number(fallback):
    _error(_spec(_region(), fallback=fallback), "fallback")


@pytest.mark.parametrize("viewpoint", [[0, 1], [0, 1, 2, 3], "camera", [0, math.inf, 0]])
def test_viewpoint_must_be_three_finite_numbers(viewpoint):
    _error(_spec(_region(), viewpoint=viewpoint), "viewpoint")


@pytest.mark.parametrize("cleaning", [{"voxel": 0.003}, {"outliers": 16}, [0.003], "voxel"])
def test_cleaning_takes_only_its_options(cleaning):
    _error(_spec(_region(), cleaning=cleaning), "cleaning", "voxel_size")


@pytest.mark.parametrize(
    ("cleaning", "where"),
    [
        ({"voxel_size": 0}, "cleaning.voxel_size"),
        ({"voxel_size": -0.003}, "cleaning.voxel_size"),
        ({"voxel_size": "3mm"}, "cleaning.voxel_size"),
        ({"voxel_size": math.nan}, "cleaning.voxel_size"),
        ({"outlier_neighbors": 0}, "cleaning.outlier_neighbors"),
        ({"outlier_neighbors": -16}, "cleaning.outlier_neighbors"),
        ({"outlier_neighbors": "many"}, "cleaning.outlier_neighbors"),
        ({"outlier_std_ratio": 0}, "cleaning.outlier_std_ratio"),
        ({"outlier_std_ratio": -2}, "cleaning.outlier_std_ratio"),
        ({"outlier_std_ratio": math.inf}, "cleaning.outlier_std_ratio"),
    ],
)
def test_cleaning_options_must_be_positive_numbers(cleaning, where):
    _error(_spec(_region(), cleaning=cleaning), where)


def test_denoising_defaults_to_auto_and_can_be_fixed_by_hand():
    assert parse_spec(_spec(_region())).cleaning.denoise == "auto"
    fixed = parse_spec(
        _spec(_region(), cleaning={"denoise": "mls", "denoise_neighbors": 40, "denoise_passes": 3})
    ).cleaning
    assert (fixed.denoise, fixed.denoise_neighbors, fixed.denoise_passes) == ("mls", 40, 3)
    # YAML reads a bare `no` or `false` as a boolean: both mean no denoising.
    for off in ("none", False):
        assert parse_spec(_spec(_region(), cleaning={"denoise": off})).cleaning.denoise == "none"


@pytest.mark.parametrize(
    ("cleaning", "where"),
    [
        ({"denoise": "median"}, "cleaning.denoise"),
        ({"denoise": True}, "cleaning.denoise"),
        ({"denoise": "mls", "denoise_neighbors": 4}, "cleaning.denoise_neighbors"),
        ({"denoise": "mls", "denoise_neighbors": 1000}, "cleaning.denoise_neighbors"),
        ({"denoise": "mls", "denoise_neighbors": 32.5}, "cleaning.denoise_neighbors"),
        ({"denoise_passes": 0}, "cleaning.denoise_passes"),
        ({"denoise_passes": 9}, "cleaning.denoise_passes"),
        ({"denoise": "none", "denoise_neighbors": 32}, "denoise_neighbors"),
    ],
)
def test_denoising_options_are_checked(cleaning, where):
    _error(_spec(_region(), cleaning=cleaning), where)


@pytest.mark.parametrize("count", [2.5, 0.5, True])
def test_outlier_neighbors_must_be_an_integer(count):
    # A neighbour count is a whole number; 2.5 must not silently become 2 (nor 0.5 become 0).
    _error(_spec(_region(), cleaning={"outlier_neighbors": count}), "cleaning.outlier_neighbors")


# ------------------------------------------------------------------------------------------------
# load_spec: real files


def test_load_spec_reads_a_file(tmp_path):
    path = tmp_path / "spec.yaml"
    path.write_text(
        "regions:\n"
        "  - {name: soft, select: {label: 1}, value: 5.0}\n"
        "  - {name: firm, select: {color: [0, 0, 255], tol: 40}, value: 20.0}\n"
        "field: heat\n"
        "heat_time_factor: 100.0\n"
    )
    spec = load_spec(path)
    assert spec.field == "heat"
    assert spec.values == [5.0, 20.0]
    assert spec.regions[1].select == ColorSelector((0.0, 0.0, 255.0), 40.0)


def test_load_spec_accepts_a_string_path(tmp_path):
    path = tmp_path / "spec.yaml"
    path.write_text("regions: [{select: {label: 1}, value: 1}]\n")
    assert load_spec(str(path)).values == [1.0]


def _load_error(path: Path, *keywords: str) -> str:
    with pytest.raises(SpecError) as info:
        load_spec(path)
    message = str(info.value)
    assert "\n" not in message, message
    assert str(path) in message, message
    for keyword in keywords:
        assert keyword in message, f"{keyword!r} not in {message!r}"
    return message


def test_load_spec_missing_file(tmp_path):
    _load_error(tmp_path / "nope.yaml", "no such spec file")


def test_load_spec_directory(tmp_path):
    _load_error(tmp_path, "cannot read")


def test_load_spec_malformed_yaml_names_the_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("regions:\n  - {name: a, select: {label: 1}, value: 1}\n  - {name: b\n")
    _load_error(path, "malformed YAML", "line")


def test_load_spec_yaml_nan_and_inf(tmp_path):
    for token in (".nan", ".inf", "-.inf"):
        path = tmp_path / "v.yaml"
        path.write_text(f"regions:\n  - {{name: soft, select: {{label: 1}}, value: {token}}}\n")
        _load_error(path, "region 'soft'.value", "finite")


def test_load_spec_empty_file(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    _load_error(path, "mapping")


def test_load_spec_prefixes_parse_errors_with_the_file(tmp_path):
    path = tmp_path / "kind.yaml"
    path.write_text("regions: [{select: {label: 1}, value: 1}]\nfield: poisson\n")
    _load_error(path, "unknown field kind", "poisson")


def test_load_spec_binary_file_is_a_spec_error(tmp_path):
    # Bytes that are not UTF-8 text (a file mixed up with the cloud, say): one SpecError line.
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xc0\xff\xfe\x00ply\x00\x01" * 20)
    _load_error(path)


# ------------------------------------------------------------------------------------------------
# Direction and orientation fields


def _dir(name: str = "a", direction=(1.0, 0.0, 0.0), **extra) -> dict:
    return {"name": name, "select": SPHERE, "direction": list(direction), **extra}


def _tilt(name: str = "a", tilt=0.0, **extra) -> dict:
    return {"name": name, "select": SPHERE, "tilt_deg": tilt, **extra}


def test_direction_field():
    spec = parse_spec(_spec(_dir("a", (1, 2, 3)), _dir("b", (0, 0, -1)), field="direction"))
    assert spec.field == "direction" and spec.method == "heat" and spec.diffusion is None
    assert spec.directions == [(1.0, 2.0, 3.0), (0.0, 0.0, -1.0)]
    laplace = parse_spec(_spec(_dir(), field="direction", diffusion="laplace"))
    assert laplace.method == "laplace"


def test_orientation_field_defaults_to_laplace_and_the_regions_directions():
    spec = parse_spec(
        _spec(_tilt("up"), _tilt("lean", 30, direction=[0, 1, 0]), field="orientation")
    )
    assert spec.method == "laplace" and spec.tilt_direction is None
    assert spec.tilts == [0.0, 30.0]
    assert spec.directions == [None, (0.0, 1.0, 0.0)]
    explicit = _spec(_tilt("up"), field="orientation", tilt_direction="regions", diffusion="heat")
    assert parse_spec(explicit).method == "heat"


def test_a_tilt_direction_spec_is_read_relative_to_the_spec_that_names_it(tmp_path):
    (tmp_path / "flow.yaml").write_text(
        "regions:\n"
        "  - {name: goal, select: {sphere: {center: [0, 0, 0], radius: 0.1}}, role: target}\n"
        "field: guidance\n"
    )
    (tmp_path / "axes.yaml").write_text(
        "regions:\n"
        "  - {name: lean, select: {sphere: {center: [0, 0, 0], radius: 0.1}}, tilt_deg: 20}\n"
        "field: orientation\n"
        "tilt_direction: {spec: flow.yaml}\n"
    )
    spec = load_spec(tmp_path / "axes.yaml")
    assert spec.tilt_direction is not None and spec.tilt_direction.field == "guidance"
    assert spec.directions == [None]


@pytest.mark.parametrize(
    "name", ["field_direction", "field_direction_laplace", "field_orientation"]
)
def test_direction_and_orientation_configs_load(name):
    spec = load_spec(CONFIGS / f"{name}.yaml")
    assert spec.field in ("direction", "orientation") and spec.regions


def test_the_orientation_config_with_a_flow_names_the_guidance_spec():
    spec = load_spec(CONFIGS / "field_orientation_flow.yaml")
    assert spec.tilt_direction == load_spec(CONFIGS / "field_guidance.yaml")


def test_a_direction_field_needs_a_direction_per_region():
    _error(_spec({"name": "a", "select": SPHERE}, field="direction"), "region 'a'", "direction")


@pytest.mark.parametrize(
    "direction", [[1, 0], [1, 0, 0, 0], "x", None, [1, "0", 0], [1, math.nan, 0], [0, 0, 0]]
)
def test_a_direction_is_three_finite_numbers_not_all_zero(direction):
    data = _spec({"name": "a", "select": SPHERE, "direction": direction}, field="direction")
    _error(data, "region 'a'.direction")


@pytest.mark.parametrize("key", [{"value": 1.0}, {"role": "target"}, {"tilt_deg": 10}])
def test_a_direction_region_takes_no_other_behaviour(key):
    _error(_spec(_dir("a", **key), field="direction"), "region 'a'", "direction field", "takes no")


@pytest.mark.parametrize("kind", ["laplace", "heat", "guidance", "distance"])
def test_scalar_fields_take_no_direction_or_tilt(kind):
    extra = {"role": "target"} if kind == "guidance" else {"value": 1.0}
    for key in ({"direction": [1, 0, 0]}, {"tilt_deg": 10}):
        region = {"name": "a", "select": SPHERE, **extra, **key}
        _error(_spec(region, field=kind), "region 'a'", "takes no", next(iter(key)))


def test_an_orientation_field_needs_a_tilt_per_region():
    _error(_spec({"name": "a", "select": SPHERE}, field="orientation"), "region 'a'", "tilt_deg")


@pytest.mark.parametrize("tilt", [-1, 90, 120, math.inf, math.nan, "30", None, True])
def test_a_tilt_is_a_number_in_zero_to_ninety_degrees(tilt):
    _error(_spec(_tilt("a", tilt), field="orientation"), "region 'a'.tilt_deg")


def test_a_tilted_region_needs_a_direction():
    _error(_spec(_tilt("a", 30), field="orientation"), "region 'a'", "tilted", "direction")


def test_region_directions_and_a_tilt_direction_spec_are_ambiguous():
    data = _spec(
        _tilt("a", 30, direction=[1, 0, 0]),
        field="orientation",
        tilt_direction={"spec": str(CONFIGS / "field_direction.yaml")},
    )
    _error(data, "region 'a'", "ambiguous")


@pytest.mark.parametrize("value", ["flow", {"file": "x.yaml"}, {"spec": 3}, 1, ["regions"]])
def test_tilt_direction_is_regions_or_a_spec_file(value):
    _error(_spec(_tilt(), field="orientation", tilt_direction=value), "tilt_direction")


def test_a_missing_tilt_direction_spec_is_named(tmp_path):
    data = _spec(_tilt(), field="orientation", tilt_direction={"spec": str(tmp_path / "no.yaml")})
    _error(data, "tilt_direction", "no.yaml", "no such spec file")


@pytest.mark.parametrize("name", ["field_force", "field_distance", "field_orientation"])
def test_a_tilt_direction_spec_is_a_direction_or_guidance_spec(name):
    data = _spec(
        _tilt(), field="orientation", tilt_direction={"spec": str(CONFIGS / f"{name}.yaml")}
    )
    _error(data, "tilt_direction", "direction or guidance spec")


def test_a_tilt_direction_spec_is_computed_on_the_same_cleaned_cloud():
    data = _spec(
        _tilt(),
        field="orientation",
        tilt_direction={"spec": str(CONFIGS / "field_guidance.yaml")},  # 3 mm voxels
    )
    _error(data, "tilt_direction", "cleaning")


@pytest.mark.parametrize("kind", ["laplace", "heat", "guidance", "distance"])
def test_diffusion_belongs_to_direction_and_orientation_fields(kind):
    extra = {"role": "target"} if kind == "guidance" else {"value": 1.0}
    data = _spec({"name": "a", "select": SPHERE, **extra}, field=kind, diffusion="heat")
    _error(data, "diffusion", "direction and orientation")


@pytest.mark.parametrize("value", ["steady", "Heat", 1, None, ["heat"]])
def test_diffusion_is_heat_or_laplace(value):
    data = _spec(_dir(), field="direction", diffusion=value)
    if value is None:
        assert parse_spec(data).method == "heat"  # null: the default
        return
    _error(data, "diffusion", "heat or laplace")


def test_tilt_direction_belongs_to_orientation_fields():
    _error(_spec(_dir(), field="direction", tilt_direction="regions"), "tilt_direction")
