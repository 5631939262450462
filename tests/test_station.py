"""The station: scenario files, scan-to-world coordinates, the diagram and its ports, and the
scripted sweep over the bunny's back — force tracking, contact, joint limits, the camera's cloud —
simulated for real (SAP at 1 ms, hydroelastic contact, the RGB-D camera rendered by VTK).

Each sweep test records its real-time factor (wall time over simulated time); run with
``-rP`` to see the measured numbers.
"""

import dataclasses
import os
import time
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from teleop_vf.diagrams.models import bunny_mesh
from teleop_vf.diagrams.scenario import (
    PAINT_PALETTE,
    BunnyPlacement,
    FieldSource,
    Scenario,
    color_segmented,
    field_spec_in_world,
    load_scenario,
    scan_to_world,
)
from teleop_vf.diagrams.station import build_scheduled_station, build_station
from teleop_vf.diagrams.teleop import TeleopScenario
from teleop_vf.experiments.data import load_bunny_mesh, sample_surface
from teleop_vf.field.cleaning import clean
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.regions import (
    BoxSelector,
    ColorSelector,
    LabelSelector,
    SphereSelector,
    segment,
)
from teleop_vf.field.spec import FieldSpec, RegionSpec, load_spec

pytestmark = pytest.mark.drake

ROOT = Path(__file__).resolve().parents[1]
STATION_TEST = ROOT / "configs" / "station_test.yaml"
FORCE_COLOR = ROOT / "configs" / "bunny_force_color.yaml"
LOGGED = (
    "normal_force",
    "force_setpoint",
    "contact_force",
    "iiwa_state",
    "tool_position",
    "tool_velocity",
)


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """Convert the bunny once for the module, into a temporary cache."""
    previous = os.environ.get("TELEOP_VF_CACHE")
    os.environ["TELEOP_VF_CACHE"] = str(tmp_path_factory.mktemp("teleop_vf_cache"))
    yield
    if previous is None:
        del os.environ["TELEOP_VF_CACHE"]
    else:
        os.environ["TELEOP_VF_CACHE"] = previous


@dataclasses.dataclass
class Sweep:
    t: np.ndarray
    logs: dict[str, np.ndarray]  # name -> (n, samples)
    wall: float
    duration: float
    diagram: object
    handles: object
    context: object

    @property
    def real_time_factor(self) -> float:
        return self.duration / self.wall


def run_sweep(scenario: Scenario, meshcat=None) -> Sweep:
    """Simulate the scripted station for the scenario's duration, logging every 2 ms."""
    builder = DiagramBuilder()
    diagram, handles = build_scheduled_station(scenario, meshcat)
    system = builder.AddSystem(diagram)
    loggers = {name: LogVectorOutput(system.GetOutputPort(name), builder, 0.002) for name in LOGGED}
    root = builder.Build()
    simulator = Simulator(root)
    start = time.perf_counter()
    simulator.Initialize()
    simulator.AdvanceTo(scenario.simulation_duration)
    wall = time.perf_counter() - start
    context = simulator.get_context()
    logs = {name: logger.FindLog(context).data() for name, logger in loggers.items()}
    t = loggers["normal_force"].FindLog(context).sample_times()
    return Sweep(
        t,
        logs,
        wall,
        scenario.simulation_duration,
        diagram,
        handles,
        diagram.GetMyContextFromRoot(context),
    )


def check_sweep(sweep: Sweep) -> dict[str, float]:
    """The sweep's requirements; returns the measured numbers."""
    t, logs = sweep.t, sweep.logs
    plant = sweep.handles.plant
    touching = np.linalg.norm(logs["contact_force"], axis=0) > 0
    assert touching.any(), "the tool never touched the bunny"
    touchdown = t[np.argmax(touching)]
    assert 0.2 < touchdown < 1.0  # 1.5 cm at 3 cm/s
    after = t >= touchdown
    contact_fraction = touching[after].mean()
    assert contact_fraction >= 0.99
    # Force tracking from the sweep's start (t = 1 s, 5 N) through the ramp to 20 N and the hold.
    tracking = t >= 1.0
    error = logs["normal_force"][0] - logs["force_setpoint"][0]
    rms = float(np.sqrt(np.mean(error[tracking] ** 2)))
    worst = float(np.abs(error[tracking]).max())
    peak = float(logs["normal_force"][0].max())
    assert rms <= 1.5
    assert peak <= 30.0
    # The sweep covers 5–8 cm of the bunny's back.
    position = logs["tool_position"]
    path = np.linalg.norm(position[:, t >= 3.9][:, -1] - position[:, np.argmax(t >= 1.0)])
    assert 0.05 <= path <= 0.08
    sliding = (t > 1.2) & (t < 3.7)
    speed = np.linalg.norm(logs["tool_velocity"][:, sliding], axis=0)
    assert abs(np.median(speed) - 0.025) < 0.002  # the scripted 2.5 cm/s
    # Joint limits were never exceeded.
    q, v = logs["iiwa_state"][:7], logs["iiwa_state"][7:]
    q_upper, v_upper = plant.GetPositionUpperLimits(), plant.GetVelocityUpperLimits()
    assert np.all(np.abs(q) <= q_upper[:, None])
    assert np.all(np.abs(v) <= v_upper[:, None])
    return {
        "touchdown_s": float(touchdown),
        "contact_fraction": float(contact_fraction),
        "force_rms_error_N": rms,
        "force_max_error_N": worst,
        "force_peak_N": peak,
        "path_m": float(path),
        "joint_fraction_of_limit": float((np.abs(q) / q_upper[:, None]).max()),
        "real_time_factor": sweep.real_time_factor,
    }


def report(record_property, numbers: dict[str, float], label: str) -> None:
    for key, value in numbers.items():
        record_property(f"{label}.{key}", value)
    print(label, ", ".join(f"{k} = {v:.4g}" for k, v in numbers.items()))


# ---------------------------------------------------------------------------------------------
# Scenario


def test_the_test_scenario_loads_with_drake_config_structs():
    scenario = load_scenario(STATION_TEST)
    assert scenario.plant_config.time_step == 0.001
    assert scenario.plant_config.discrete_contact_approximation == "sap"
    assert scenario.plant_config.contact_model == "hydroelastic_with_fallback"
    assert scenario.bunny == BunnyPlacement(x=0.6, y=0.0, yaw_deg=90.0, scale=1.8)
    assert scenario.camera.renderer_class == "RenderEngineVtk" and scenario.camera.label
    assert list(scenario.lcm_buses) == ["default"]
    assert scenario.lcm_buses["default"].lcm_url == "memq://null"
    assert scenario.controller.force_gain == 0.05
    # Field paths are relative to the scenario file.
    (source,) = scenario.fields
    assert Path(source.spec) == ROOT / "configs" / "field_force.yaml" and source.frame == "scan"
    schedule = scenario.operator.schedule()
    assert schedule.force(1.0) == 5.0 and schedule.force(3.8) == 20.0
    np.testing.assert_array_equal(schedule.velocity(2.0), [0.0, 0.025, 0.0])
    spec = source.load(scenario.bunny)  # the scan's spheres, mapped into the world
    transform = scan_to_world(scenario.bunny)
    scan_spec = load_spec(source.spec)
    np.testing.assert_allclose(
        spec.regions[0].select.center, transform(np.array(scan_spec.regions[0].select.center))
    )
    # A YAML string overrides the file.
    assert not load_scenario(STATION_TEST, data="camera_enabled: false").camera_enabled
    # The defaults: a SAP plant, and the bunny where the arm reaches its back within its limits.
    default = Scenario()
    assert default.plant_config.discrete_contact_approximation == "sap"
    assert default.bunny.x == 0.6 and default.bunny.yaw_deg == 90.0


def test_scan_coordinates_map_onto_the_placed_bunny_mesh():
    for placement in (BunnyPlacement(), BunnyPlacement(x=0.55, y=0.1, yaw_deg=30.0, scale=1.5)):
        transform = scan_to_world(placement)
        vertices, faces = load_bunny_mesh()
        used = np.unique(
            faces[
                (faces[:, 0] != faces[:, 1])
                & (faces[:, 1] != faces[:, 2])
                & (faces[:, 0] != faces[:, 2])
            ]
        )
        P_B, _ = bunny_mesh(placement.scale)
        X_WB = placement.X_WB()
        expected = P_B @ X_WB.rotation().matrix().T + X_WB.translation()
        np.testing.assert_allclose(transform(vertices[used]), expected, atol=1e-9)


def test_field_specs_in_scan_coordinates_select_the_same_points_in_the_world():
    placement = BunnyPlacement()
    transform = scan_to_world(placement)
    points, _ = sample_surface(*load_bunny_mesh(), 20000, seed=1)
    spec = load_spec(ROOT / "configs" / "field_force.yaml")
    box = RegionSpec("box", BoxSelector((-0.02, 0.08, -0.05), (0.03, 0.12, 0.0)), value=1.0)
    spec = dataclasses.replace(spec, regions=(*spec.regions, box), viewpoint=(0.0, 0.3, 0.4))
    world = field_spec_in_world(spec, transform)

    scan_cloud, world_cloud = PointCloud(points), PointCloud(transform(points))
    for scan_region, world_region in zip(spec.regions, world.regions):
        selected = scan_region.select.mask(scan_cloud)
        assert selected.sum() > 50
        np.testing.assert_array_equal(world_region.select.mask(world_cloud), selected)
    assert isinstance(world.regions[0].select, SphereSelector)
    assert world.regions[0].select.radius == pytest.approx(1.8 * spec.regions[0].select.radius)
    np.testing.assert_allclose(world.viewpoint, transform(np.array([0.0, 0.3, 0.4])))
    # A box turned by 30° is no longer a box.
    turned = scan_to_world(BunnyPlacement(yaw_deg=30.0))
    with pytest.raises(ValueError, match="box"):
        field_spec_in_world(FieldSpec(regions=(box,)), turned)


def test_a_specs_directions_turn_with_the_bunny():
    """Directions are given in the scan's frame too: the direction field of the world spec on
    the world's cloud is the scan's field turned into the world (and a tilt direction's spec
    is mapped with its orientation spec)."""
    from teleop_vf.field.pipeline import compute_field
    from teleop_vf.field.query import FieldQuery

    transform = scan_to_world(BunnyPlacement())
    spec = load_spec(ROOT / "configs" / "field_direction_back.yaml")
    world = field_spec_in_world(spec, transform)
    for region, turned in zip(spec.regions, world.regions):
        np.testing.assert_allclose(turned.direction, transform.R @ np.array(region.direction))
    vertices, _ = load_bunny_mesh()
    scan = compute_field(PointCloud(vertices), spec)
    seen = compute_field(PointCloud(transform(vertices)), world)
    expected = scan.direction.direction @ transform.R.T
    found = FieldQuery.from_result(seen).many(transform(scan.surface.points))["flow"]
    cos = np.einsum("nc,nc->n", found, expected)
    assert np.median(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))) < 0.5
    flow = load_spec(ROOT / "configs" / "field_orientation_flow.yaml")
    target = field_spec_in_world(flow, transform).tilt_direction.regions[0].select
    np.testing.assert_allclose(
        target.center, transform(np.array(flow.tilt_direction.regions[0].select.center))
    )


def test_colour_segmentation_selects_each_painted_region_by_its_chromaticity():
    scenario = TeleopScenario.load(FORCE_COLOR)
    source = scenario.fixture_fields["force"]
    assert source.segment == "color" and source.color_tol == 0.2
    geometric, by_color = source.geometry(scenario.bunny), source.load(scenario.bunny)
    assert all(isinstance(r.select, SphereSelector) for r in geometric.regions)
    assert [r.select for r in by_color.regions] == [
        ColorSelector(tuple(float(c) for c in PAINT_PALETTE[i]), 0.2, "chroma") for i in (0, 1)
    ]
    assert [r.value for r in by_color.regions] == [r.value for r in geometric.regions]
    assert by_color.cleaning == geometric.cleaning
    # The explicit spec for `teleop-vf field` says the same.
    explicit = field_spec_in_world(
        load_spec(ROOT / "configs" / "field_force_color.yaml"), scan_to_world(scenario.bunny)
    )
    assert [r.select for r in explicit.regions] == [r.select for r in by_color.regions]
    assert explicit.cleaning == by_color.cleaning
    # The painted regions: the fixture's, in the palette's colours.
    painted = scenario.painted_regions()
    assert [(p.name, p.color) for p in painted] == [
        ("soft", (220.0, 40.0, 40.0)),
        ("firm", (40.0, 80.0, 220.0)),
    ]
    assert painted[0].select == geometric.regions[0].select
    assert not dataclasses.replace(scenario, paint_regions=False).painted_regions()


def test_colour_segmentation_refuses_unpainted_regions_and_close_colours():
    ball = SphereSelector((0.0, 0.0, 0.0), 0.1)
    with pytest.raises(ValueError, match="only sphere and box regions are painted"):
        color_segmented(FieldSpec(regions=(RegionSpec("a", LabelSelector(1), 1.0),)))
    close = FieldSpec(
        regions=(
            RegionSpec("a", ball, 1.0, color=(200.0, 40.0, 40.0)),
            RegionSpec("b", ball, 2.0, color=(220.0, 60.0, 40.0)),
        )
    )
    with pytest.raises(ValueError, match=r"region 'a'.*of region 'b'"):
        color_segmented(close)
    assert color_segmented(close, tol=0.02).regions[1].select.tol == 0.02
    beige = FieldSpec(regions=(RegionSpec("a", ball, 1.0, color=(200.0, 180.0, 150.0)),))
    with pytest.raises(ValueError, match="the bunny's own colour"):
        color_segmented(beige)
    # Two fields painted alike: the colour-segmented one would find the other's region too.
    scenario = TeleopScenario.load(
        FORCE_COLOR, data="{fields: [{spec: %s}]}" % (ROOT / "configs" / "field_speed.yaml")
    )
    with pytest.raises(ValueError, match="distinct colours"):
        scenario.painted_regions()
    with pytest.raises(ValueError, match="segment must be"):
        FieldSource(spec=str(ROOT / "configs" / "field_force.yaml"), segment="hue").load(
            BunnyPlacement()
        )


# ---------------------------------------------------------------------------------------------
# Cloud acquisition, on synthetic images


def floor_images():
    """Depth, colour and label images (8 × 6) of a floor 1 m away: the left column is
    background, the top row carries label 3, the rest label 7."""
    from pydrake.systems.sensors import ImageDepth32F, ImageLabel16I, ImageRgba8U

    depth, color, label = ImageDepth32F(8, 6), ImageRgba8U(8, 6), ImageLabel16I(8, 6)
    depth.mutable_data[:] = 1.0
    depth.mutable_data[:, 0] = np.inf
    color.mutable_data[:] = [10, 20, 30, 255]
    label.mutable_data[:] = 7
    label.mutable_data[0] = 3
    return depth, color, label


def fixed_cloud_acquisition(config, keep_labels=None):
    """A CloudAcquisition on an 8 × 6 camera 1 m above a floor, looking straight down
    (:func:`floor_images`)."""
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.systems.sensors import CameraInfo

    from teleop_vf.systems.camera import CloudAcquisition

    info = CameraInfo(8, 6, 1.0)
    X_WB = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0.1, 0.2, 1.0])
    system = CloudAcquisition(info, RigidTransform(), config, keep_labels)
    context = system.CreateDefaultContext()
    depth, color, label = floor_images()
    system.GetInputPort("depth_image").FixValue(context, depth)
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("camera_pose").FixValue(context, X_WB)
    if keep_labels is not None:
        system.GetInputPort("label_image").FixValue(context, label)
    return system, context, info, X_WB


def test_cloud_acquisition_back_projects_crops_segments_and_adds_seeded_noise():
    from teleop_vf.systems.camera import CloudAcquisitionConfig

    system, context, info, X_WB = fixed_cloud_acquisition(CloudAcquisitionConfig())
    cloud = system.capture(context)
    assert len(cloud) == 6 * 7  # the background column is dropped
    np.testing.assert_allclose(cloud.points[:, 2], 0.0, atol=1e-6)  # the floor, 1 m below
    np.testing.assert_array_equal(cloud.colors, [[10, 20, 30]] * 42)
    np.testing.assert_allclose(cloud.viewpoint, [0.1, 0.2, 1.0])
    # Pixel (u, v) lands (u − cx, v − cy)/f metres off the optical axis, x right, y down.
    u, v = 7, 5
    expected = X_WB @ np.array(
        [(u - info.center_x()) / info.focal_x(), (v - info.center_y()) / info.focal_y(), 1.0]
    )
    assert np.min(np.linalg.norm(cloud.points - expected, axis=1)) < 1e-6
    # Labels and a crop box.
    segmented, context, *_ = fixed_cloud_acquisition(CloudAcquisitionConfig(), keep_labels=[7])
    assert len(segmented.capture(context)) == 5 * 7
    crop = CloudAcquisitionConfig(crop_min=[-1, -1, -1], crop_max=[0.1, 1, 1])
    cropped, context, *_ = fixed_cloud_acquisition(crop)
    assert 0 < len(cropped.capture(context)) < 42
    assert cropped.capture(context).points[:, 0].max() <= 0.1
    # Seeded depth noise: the same capture number repeats, another one differs.
    noisy, context, *_ = fixed_cloud_acquisition(
        CloudAcquisitionConfig(depth_noise_std=0.01, seed=4)
    )
    first, again, other = (noisy.capture(context, k).points for k in (1, 1, 2))
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert 0.003 < np.std(first[:, 2]) < 0.02
    # Voxels average neighbouring pixels.
    voxel, context, *_ = fixed_cloud_acquisition(CloudAcquisitionConfig(voxel_size=0.5))
    assert len(voxel.capture(context)) < 42
    with pytest.raises(ValueError, match="crop"):
        fixed_cloud_acquisition(CloudAcquisitionConfig(crop_min=[0, 0, 0]))


def test_cloud_acquisition_captures_at_initialisation_and_then_at_its_period():
    from teleop_vf.systems.camera import CloudAcquisitionConfig

    system, context, *_ = fixed_cloud_acquisition(CloudAcquisitionConfig(period=0.5))
    simulator = Simulator(system, context)
    assert system.GetOutputPort("cloud_stamp").Eval(context)[0] == 0
    assert len(system.GetOutputPort("point_cloud").Eval(context)) == 0
    simulator.Initialize()
    assert system.GetOutputPort("cloud_stamp").Eval(context)[0] == 1
    assert len(system.GetOutputPort("point_cloud").Eval(context)) == 42
    simulator.AdvanceTo(1.2)  # captures at 0.5 and 1.0
    assert system.GetOutputPort("cloud_stamp").Eval(context)[0] == 3


# ---------------------------------------------------------------------------------------------
# The diagram


def test_the_station_builds_with_its_command_inputs_exported():
    scenario = load_scenario(STATION_TEST, data="camera_enabled: false")
    diagram, handles = build_station(scenario)
    inputs = {
        diagram.get_input_port(i).get_name(): diagram.get_input_port(i).size()
        for i in range(diagram.num_input_ports())
    }
    assert inputs == {
        "tool_velocity_command": 3,
        "force_setpoint": 1,
        "surface_normal": 3,
        "hold": 1,  # optional: the fixture's hold
        "protective_stop": 3,  # optional: the safety monitor's stop
        "tool_axis_command": 3,  # optional: an orientation fixture's axis
    }
    outputs = {diagram.get_output_port(i).get_name() for i in range(diagram.num_output_ports())}
    assert {
        "iiwa_state",
        "iiwa_desired_state",
        "tool_pose",
        "tool_position",
        "tool_velocity",
        "tool_axis",
        "normal_force",
        "contact_force",
        "in_contact",
        "query_object",
    } <= outputs
    assert "point_cloud" not in outputs and handles.camera is None
    # tool_start: the arm starts with the tip there, the tool along the inward normal.
    context = diagram.CreateDefaultContext()
    X_WT = diagram.GetOutputPort("tool_pose").Eval(context)
    np.testing.assert_allclose(X_WT.translation(), scenario.tool_start, atol=2e-4)
    normal = handles.normals(np.asarray(scenario.tool_start))
    assert X_WT.rotation().matrix()[:, 2] @ normal < -0.999


@pytest.mark.parametrize("sees_robot", [True, False])
def test_the_camera_renders_the_robot_unless_told_not_to(sees_robot):
    scenario = load_scenario(STATION_TEST, data=f"camera_sees_robot: {str(sees_robot).lower()}")
    _, handles = build_station(scenario)
    assert handles.camera is not None and handles.cloud is not None
    plant, inspector = handles.plant, handles.scene_graph.model_inspector()

    def rendered(instance):
        return [
            inspector.GetPerceptionProperties(g) is not None
            for body in plant.GetBodyIndices(instance)
            for g in plant.GetVisualGeometriesForBody(plant.get_body(body))
        ]

    assert all(rendered(handles.iiwa)) == sees_robot and any(rendered(handles.iiwa)) == sees_robot
    assert all(rendered(handles.tool)) == sees_robot
    bunny = plant.GetVisualGeometriesForBody(plant.get_body(handles.bunny_body))
    assert all(inspector.GetPerceptionProperties(g) is not None for g in bunny)


def test_the_station_paints_the_scenarios_regions_on_the_bunny_visual_only():
    scenario = load_scenario(STATION_TEST, data="camera_enabled: false")
    spec = scenario.fields[0].geometry(scenario.bunny)
    _, handles = build_station(scenario)
    plant, inspector = handles.plant, handles.scene_graph.model_inspector()
    body = plant.get_body(handles.bunny_body)
    visuals = plant.GetVisualGeometriesForBody(body)
    names = [inspector.GetName(g) for g in visuals]
    assert names == ["bunny::bunny_visual"] + [
        f"bunny::bunny_visual_{r.name}" for r in spec.regions
    ]
    for geometry, rgb in zip(visuals[1:], PAINT_PALETTE):
        for properties in (
            inspector.GetIllustrationProperties(geometry),
            inspector.GetPerceptionProperties(geometry),
        ):
            diffuse = properties.GetProperty("phong", "diffuse")
            np.testing.assert_allclose(
                [diffuse.r(), diffuse.g(), diffuse.b()], np.array(rgb) / 255.0
            )
    (collision,) = plant.GetCollisionGeometriesForBody(body)
    assert inspector.GetName(collision) == "bunny::bunny_collision"
    plain = load_scenario(STATION_TEST, data="{camera_enabled: false, paint_regions: false}")
    _, handles = build_station(plain)
    body = handles.plant.get_body(handles.bunny_body)
    assert len(handles.plant.GetVisualGeometriesForBody(body)) == 1


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_the_camera_sees_the_painted_regions_and_colour_finds_them(record_property):
    """A real VTK render of the painted bunny (bunny_force_color.yaml's camera, 1 mm depth
    noise): the regions selected by chromaticity agree with the spheres they were painted
    from, on the raw cloud and on the field's voxel-averaged one."""
    scenario = TeleopScenario.load(FORCE_COLOR)
    source = scenario.fixture_fields["force"]
    geometric, by_color = source.geometry(scenario.bunny), source.load(scenario.bunny)
    diagram, handles = build_station(scenario)
    context = handles.cloud.GetMyContextFromRoot(diagram.CreateDefaultContext())
    raw = handles.cloud.capture(context)
    numbers = {}
    for label, cloud in (
        ("raw", raw),
        ("voxel", clean(raw, voxel_size=geometric.cleaning.voxel_size)[0]),
    ):
        truth = segment(cloud, [(r.name, r.select) for r in geometric.regions]).region
        found = segment(cloud, [(r.name, r.select) for r in by_color.regions]).region
        for r, region in enumerate(geometric.regions, start=1):
            numbers[f"{label}_{region.name}_points"] = int((truth == r).sum())
            numbers[f"{label}_{region.name}_iou"] = iou(truth == r, found == r)
            assert (truth == r).sum() > 50
            assert numbers[f"{label}_{region.name}_iou"] >= 0.8
        # Hardly any of the free region is taken for a region (border pixels only).
        numbers[f"{label}_free_taken"] = int(((truth == 0) & (found > 0)).sum())
        assert numbers[f"{label}_free_taken"] <= 0.01 * (truth == 0).sum()
    report(record_property, numbers, "colour segmentation")


def test_scripted_sweep_holds_contact_and_tracks_the_force_ramp(record_property):
    scenario = load_scenario(STATION_TEST, data="camera_enabled: false")
    numbers = check_sweep(run_sweep(scenario))
    report(record_property, numbers, "sweep without camera")


def test_sweep_with_the_camera_at_1hz_sees_the_bunny_and_not_the_robot(record_property):
    scenario = load_scenario(STATION_TEST)
    assert scenario.camera_enabled and scenario.cloud.period == 1.0
    sweep = run_sweep(scenario)
    numbers = check_sweep(sweep)
    context = sweep.context
    # Captured at initialisation and then every second: t = 0, 1, 2, 3, 4.
    assert sweep.diagram.GetOutputPort("cloud_stamp").Eval(context)[0] == 5
    cloud = sweep.diagram.GetOutputPort("point_cloud").Eval(context)
    assert len(cloud) > 5000
    np.testing.assert_allclose(cloud.viewpoint, [1.25, 0.0, 0.7])
    assert cloud.colors is not None and cloud.colors.shape == (len(cloud), 3)
    # Every point lies on the bunny's surface, to within the depth noise (σ = 1 mm) and the
    # sampling of the reference surface; the arm, the tool and the table would lie far off.
    P_B, faces = bunny_mesh(scenario.bunny.scale)
    X_WB = scenario.bunny.X_WB()
    surface, _ = sample_surface(
        P_B @ X_WB.rotation().matrix().T + X_WB.translation(), faces, 400000
    )
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(surface).query(cloud.points)
    sigma = scenario.cloud.depth_noise_std
    assert distance.max() < 6 * sigma + 0.002
    low, high = surface.min(axis=0), surface.max(axis=0)
    margin = 6 * sigma
    assert np.all((cloud.points >= low - margin) & (cloud.points <= high + margin))
    numbers["cloud_points"] = len(cloud)
    numbers["cloud_distance_max_mm"] = 1000 * float(distance.max())
    report(record_property, numbers, "sweep with camera at 1 Hz")


def test_meshcat_shows_the_station():
    meshcat = Meshcat(MeshcatParams(port=0))
    scenario = load_scenario(STATION_TEST, data="{camera_enabled: false, simulation_duration: 0.1}")
    diagram, _ = build_scheduled_station(scenario, meshcat)
    simulator = Simulator(diagram)
    simulator.Initialize()
    simulator.AdvanceTo(scenario.simulation_duration)
    assert meshcat.port() > 0
    for path in ("iiwa14/iiwa_link_7", "tool/tool_body", "bunny/bunny"):
        assert meshcat.HasPath(f"/drake/visualizer/{path}"), path
    # The painted bunny: its rest and one part per region of field_force.yaml.
    for part in ("bunny_visual", "bunny_visual_soft", "bunny_visual_firm"):
        assert meshcat.HasPath(f"/drake/visualizer/bunny/bunny/bunny/{part}"), part


def test_the_camera_keeps_its_view_of_the_object_where_the_robot_comes_to_hide_it():
    """A robot pixel in front of where the object was seen keeps the object's earlier depth and
    colour; a pixel where something lies behind it, or a moved camera, keeps nothing."""
    from pydrake.math import RigidTransform, RollPitchYaw

    from teleop_vf.systems.camera import CloudAcquisitionConfig

    for keep in (True, False):
        config = CloudAcquisitionConfig(keep_occluded=keep)
        system, context, *_ = fixed_cloud_acquisition(config, keep_labels=[7])
        first = system.take(context, 1)
        depth, color, label = floor_images()
        label.mutable_data[2:4, 2:5] = 3  # the robot, in front of the object
        depth.mutable_data[2:4, 2:5] = 0.5
        color.mutable_data[2:4, 2:5] = [200, 0, 0, 255]
        label.mutable_data[5, 6] = 3  # something behind where the object was: not hidden
        depth.mutable_data[5, 6] = 2.0
        system.GetInputPort("depth_image").FixValue(context, depth)
        system.GetInputPort("color_image").FixValue(context, color)
        system.GetInputPort("label_image").FixValue(context, label)
        second = system.take(context, 2, first)
        assert len(first.cloud) == 5 * 7
        assert len(second.cloud) == (5 * 7 - 1 if keep else 5 * 7 - 7)
        if keep:
            np.testing.assert_allclose(second.cloud.points[:, 2], 0.0, atol=1e-6)
            assert not (second.cloud.colors == [200, 0, 0]).all(axis=1).any()
        moved = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0.1, 0.25, 1.0])
        system.GetInputPort("camera_pose").FixValue(context, moved)
        assert len(system.take(context, 3, first).cloud) == 5 * 7 - 7
