"""The teleoperation station: the iiwa pressing its tool on the bunny, a depth camera, the
cloud acquisition and the hybrid force/motion controller.

:func:`build_station` returns a diagram whose command inputs are exported, for the fixture filter
or any other source to drive:

- inputs ``tool_velocity_command`` (3, m/s, world), ``force_setpoint`` (1, N),
  ``surface_normal`` (3, world); optional ``hold``, ``protective_stop`` and
  ``tool_axis_command`` (3, world: the tool axis to track, −n without);
- outputs ``iiwa_state``, ``iiwa_desired_state``, ``tool_pose``, ``tool_position``,
  ``tool_velocity``, ``tool_axis``, ``normal_force``, ``contact_force``, ``contact_force_sensed``,
  ``in_contact``, ``query_object`` and, with the camera, ``point_cloud`` and ``cloud_stamp``.

The controller senses contact as the iiwa does, through its joint torques (the plant's
generalized contact forces of the arm, turned into the force on the tool): ``contact_force``.
``contact_force_sensed`` is the same force summed from the plant's contact results, the
check.

:func:`build_scheduled_station` wraps it with a :class:`SetpointScheduleSource` that plays the
scenario's timed setpoints with the bunny mesh's normals.

The bunny's visual is painted with the scenario's regions (:meth:`Scenario.painted_regions`,
one visual geometry per region on the bunny's body, each with illustration and perception
roles), so the camera and Meshcat see them; its collision geometry stays the one mesh.

Contact: only the tool's tip touches the bunny (the arm's links and the tool's shaft are filtered
from it: the links would fall back to point contact with the mesh's convex hull, and the
controller holds the tool along the normal, or within an orientation fixture's cone about it,
so that the shaft stays off the surface). The plant
runs the iiwa's in-plant joint PD on ``iiwa_desired_state`` and compensates the arm's and the
tool's gravity itself (gravity is off for them, :func:`compensate_gravity`, as the iiwa's own
joint controllers compensate it); the controller's feed-forward torque (zero) goes to its
actuation input.

Speed: ``teleop-vf bench-sim`` times the whole loop and the plant alone (docs/performance.md).
``camera_sees_robot: false`` spares the render engine the arm's per-step pose updates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    Box,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant
from pydrake.multibody.tree import BodyIndex, ModelInstanceIndex
from pydrake.solvers import Solve
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.lcm import ApplyLcmBusConfig
from pydrake.systems.sensors import ApplyCameraConfig, RgbdSensor

from teleop_vf.field.mesh import SurfaceNormalLookup, smoothed_vertex_normals
from teleop_vf.systems.camera import CloudAcquisition
from teleop_vf.systems.controller import ContactForceSensor, HybridForceMotionController
from teleop_vf.systems.setpoint_schedule import SetpointScheduleSource

from .models import (
    add_bunny,
    add_iiwa_with_tool,
    bunny_collision_obj_path,
    bunny_mesh,
    bunny_obj_path,
    compensate_gravity,
    filter_arm_bunny_collisions,
    paint_bunny,
    set_iiwa_pd_gains,
)
from .scenario import ScanToWorld, Scenario, scan_to_world

__all__ = [
    "StationHandles",
    "add_station_plant",
    "build_scheduled_station",
    "build_station",
    "bunny_normal_lookup",
    "solve_tool_ik",
]

TOOL_FRAME = "tool_tip"


@dataclass
class StationHandles:
    """What a caller of :func:`build_station` needs to reach inside the diagram."""

    plant: MultibodyPlant
    scene_graph: SceneGraph
    iiwa: ModelInstanceIndex
    tool: ModelInstanceIndex
    bunny_body: BodyIndex
    controller: HybridForceMotionController
    contact_sensor: ContactForceSensor
    camera: RgbdSensor | None
    cloud: CloudAcquisition | None
    X_WB: RigidTransform
    scan_to_world: ScanToWorld
    normals: SurfaceNormalLookup
    q0: np.ndarray
    station: Diagram | None = None  # set by build_scheduled_station
    script: SetpointScheduleSource | None = None


def bunny_normal_lookup(scenario: Scenario) -> SurfaceNormalLookup:
    """Nearest-vertex outward normals of the placed bunny mesh, smoothed over
    ``scenario.normal_smoothing_radius``, in the world frame."""
    points, faces = bunny_mesh(scenario.bunny.scale)
    normals = smoothed_vertex_normals(points, faces, scenario.normal_smoothing_radius)
    X_WB = scenario.bunny.X_WB()
    R = X_WB.rotation().matrix()
    return SurfaceNormalLookup(points @ R.T + X_WB.translation(), normals @ R.T)


def solve_tool_ik(
    plant: MultibodyPlant,
    p_W: np.ndarray,
    n_W: np.ndarray,
    q_guess: np.ndarray,
    *,
    tolerance: float = 1e-4,
) -> np.ndarray:
    """Joint positions near ``q_guess`` with the tool tip at ``p_W`` and its axis along −n_W
    (joint limits respected). Raises RuntimeError when inverse kinematics fails."""
    ik = InverseKinematics(plant)
    tip = plant.GetFrameByName(TOOL_FRAME)
    p_W = np.asarray(p_W, float)
    ik.AddPositionConstraint(
        tip, np.zeros(3), plant.world_frame(), p_W - tolerance, p_W + tolerance
    )
    ik.AddAngleBetweenVectorsConstraint(
        plant.world_frame(), -np.asarray(n_W), tip, [0, 0, 1], 0, 1e-3
    )
    prog = ik.get_mutable_prog()
    prog.AddQuadraticErrorCost(np.eye(len(q_guess)), q_guess, ik.q())
    prog.SetInitialGuess(ik.q(), q_guess)
    result = Solve(prog)
    if not result.is_success():
        raise RuntimeError(f"no arm configuration puts the tool at {p_W.tolist()} along the normal")
    return result.GetSolution(ik.q())


def add_station_plant(
    scenario: Scenario, builder: DiagramBuilder
) -> tuple[MultibodyPlant, SceneGraph, ModelInstanceIndex, ModelInstanceIndex, BodyIndex]:
    """The station's finalised plant in ``builder``: the iiwa with its tool, the (painted) bunny
    and the table, the joint PD gains, gravity compensation and the contact filter. Returns
    (plant, scene_graph, iiwa, tool, bunny_body)."""
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    iiwa, tool = add_iiwa_with_tool(plant)
    X_WB = scenario.bunny.X_WB()
    painted = scenario.painted_regions()
    visuals = (
        paint_bunny(scenario.bunny.scale, X_WB, [(p.name, p.inside, p.rgba) for p in painted])
        if painted
        else ()
    )
    bunny = scenario.bunny
    _, bunny_body = add_bunny(
        plant,
        bunny_obj_path(bunny.scale),
        X_WB,
        visuals=visuals,
        collision_obj_path=bunny_collision_obj_path(bunny.scale, bunny.collision_triangles),
    )
    if scenario.table:
        # Visual (and camera-visible) only: the bunny is welded, so the table needs no contact.
        plant.RegisterVisualGeometry(
            plant.world_body(),
            RigidTransform([X_WB.translation()[0], X_WB.translation()[1], -0.01]),
            Box(1.2, 1.0, 0.02),
            "table_visual",
            np.array([0.55, 0.45, 0.35, 1.0]),
        )
    set_iiwa_pd_gains(plant, iiwa)
    compensate_gravity(plant, iiwa, tool)
    plant.Finalize()
    filter_arm_bunny_collisions(plant, scene_graph, iiwa, bunny_body, tool_instance=tool)
    if not scenario.camera_sees_robot:
        for body in (*plant.GetBodyIndices(iiwa), *plant.GetBodyIndices(tool)):
            for geometry in plant.GetVisualGeometriesForBody(plant.get_body(body)):
                scene_graph.RemoveRole(plant.get_source_id(), geometry, Role.kPerception)
    return plant, scene_graph, iiwa, tool, bunny_body


def build_station(
    scenario: Scenario, meshcat: Meshcat | None = None, *, cloud_colors: bool = True
) -> tuple[Diagram, StationHandles]:
    """The station diagram for ``scenario`` (see the module docstring for its ports);
    ``cloud_colors`` false leaves the camera's cloud without colours (no colour render)."""
    builder = DiagramBuilder()
    plant, scene_graph, iiwa, tool, bunny_body = add_station_plant(scenario, builder)
    X_WB = scenario.bunny.X_WB()

    normals = bunny_normal_lookup(scenario)
    q0 = np.asarray(scenario.iiwa_positions, float)
    if scenario.tool_start:
        start = np.asarray(scenario.tool_start, float)
        q0 = solve_tool_ik(plant, start, normals(start), q0)
    plant.SetDefaultPositions(iiwa, q0)

    controller = builder.AddNamedSystem(
        "controller",
        HybridForceMotionController(
            plant,
            iiwa,
            plant.GetFrameByName(TOOL_FRAME),
            scenario.controller,
            scenario.control_period,
            gravity_feedforward=False,  # compensate_gravity
            contact_input="joint_torques",
        ),
    )
    builder.Connect(plant.get_state_output_port(iiwa), controller.GetInputPort("iiwa_state"))
    builder.Connect(
        controller.GetOutputPort("iiwa_desired_state"), plant.get_desired_state_input_port(iiwa)
    )
    builder.Connect(
        controller.GetOutputPort("iiwa_feedforward_torque"), plant.get_actuation_input_port(iiwa)
    )
    sensor = builder.AddNamedSystem(
        "contact_force_sensor",
        ContactForceSensor(plant, list(plant.GetBodyIndices(tool)), [bunny_body]),
    )
    builder.Connect(plant.get_contact_results_output_port(), sensor.get_input_port(0))
    # The controller senses contact as the iiwa does, through its joint torques: a C++ port,
    # where the contact-results sensor would cost a Python call every step. The sensor
    # stays as an independent check (exported, evaluated only when asked).
    builder.Connect(
        plant.get_generalized_contact_forces_output_port(iiwa),
        controller.GetInputPort("contact_joint_torques"),
    )

    camera = cloud = None
    if scenario.camera_enabled:
        camera, cloud = _add_camera(
            scenario, builder, plant, scene_graph, bunny_body, colors=cloud_colors
        )

    if meshcat is not None:
        # 32 Hz, the frame rate of the recording teleop's run makes (Drake's default is 64 Hz).
        params = MeshcatVisualizerParams(role=Role.kIllustration, publish_period=1.0 / 32.0)
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)

    for name in ("tool_velocity_command", "force_setpoint", "surface_normal"):
        builder.ExportInput(controller.GetInputPort(name), name)
    for name in ("hold", "protective_stop", "tool_axis_command"):  # optional: unconnected, never
        builder.ExportInput(controller.GetInputPort(name), name)
    builder.ExportOutput(plant.get_state_output_port(iiwa), "iiwa_state")
    for name in (
        "iiwa_desired_state",
        "tool_pose",
        "tool_position",
        "tool_velocity",
        "tool_axis",
        "normal_force",
        "in_contact",
    ):
        builder.ExportOutput(controller.GetOutputPort(name), name)
    builder.ExportOutput(controller.GetOutputPort("contact_force"), "contact_force")
    builder.ExportOutput(sensor.get_output_port(0), "contact_force_sensed")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    if cloud is not None:
        builder.ExportOutput(cloud.GetOutputPort("point_cloud"), "point_cloud")
        builder.ExportOutput(cloud.GetOutputPort("cloud_stamp"), "cloud_stamp")

    diagram = builder.Build()
    diagram.set_name("station")
    handles = StationHandles(
        plant=plant,
        scene_graph=scene_graph,
        iiwa=iiwa,
        tool=tool,
        bunny_body=bunny_body,
        controller=controller,
        contact_sensor=sensor,
        camera=camera,
        cloud=cloud,
        X_WB=X_WB,
        scan_to_world=scan_to_world(scenario.bunny),
        normals=normals,
        q0=q0,
    )
    return diagram, handles


def _add_camera(scenario, builder, plant, scene_graph, bunny_body, *, colors=True):
    config = scenario.camera
    if not (config.rgb and config.depth):
        raise ValueError("the station's camera needs rgb and depth images")
    segment = scenario.cloud.segment_by_label
    if segment and not config.label:
        raise ValueError("cloud.segment_by_label needs the camera's label image (camera.label)")
    buses = ApplyLcmBusConfig(scenario.lcm_buses, builder)
    ApplyCameraConfig(
        config=config, builder=builder, lcm_buses=buses, plant=plant, scene_graph=scene_graph
    )
    camera = builder.GetSubsystemByName(f"rgbd_sensor_{config.name}")
    core = camera.default_depth_render_camera().core()
    color_core = camera.default_color_render_camera().core()
    if (
        color_core.intrinsics().intrinsic_matrix().tolist()
        != core.intrinsics().intrinsic_matrix().tolist()
        or not color_core.sensor_pose_in_camera_body().IsExactlyEqualTo(
            core.sensor_pose_in_camera_body()
        )
    ):
        raise ValueError("the camera's colour and depth images must be pixel-aligned")
    # MultibodyPlant labels each body's geometry with the body's index.
    cloud = builder.AddNamedSystem(
        "cloud_acquisition",
        CloudAcquisition(
            core.intrinsics(),
            core.sensor_pose_in_camera_body(),
            scenario.cloud,
            keep_labels=[int(bunny_body)] if segment else None,
            colors=colors,
        ),
    )
    builder.Connect(camera.color_image_output_port(), cloud.GetInputPort("color_image"))
    builder.Connect(camera.depth_image_32F_output_port(), cloud.GetInputPort("depth_image"))
    builder.Connect(camera.body_pose_in_world_output_port(), cloud.GetInputPort("camera_pose"))
    if segment:
        builder.Connect(camera.label_image_output_port(), cloud.GetInputPort("label_image"))
    return camera, cloud


def build_scheduled_station(
    scenario: Scenario, meshcat: Meshcat | None = None
) -> tuple[Diagram, StationHandles]:
    """The station driven by the scenario's timed setpoints (twists and force profile) with
    the bunny mesh's nearest normal; exports the station's outputs."""
    builder = DiagramBuilder()
    station_diagram, handles = build_station(scenario, meshcat)
    station = builder.AddSystem(station_diagram)
    script = builder.AddNamedSystem(
        "setpoint_schedule", SetpointScheduleSource(scenario.operator.schedule(), handles.normals)
    )
    builder.Connect(station.GetOutputPort("tool_position"), script.GetInputPort("tool_position"))
    for name in ("tool_velocity_command", "force_setpoint", "surface_normal"):
        builder.Connect(script.GetOutputPort(name), station.GetInputPort(name))
        builder.ExportOutput(script.GetOutputPort(name), name)
    for i in range(station.num_output_ports()):
        port = station.get_output_port(i)
        builder.ExportOutput(port, port.get_name())
    diagram = builder.Build()
    diagram.set_name("scheduled_station")
    handles.station = station
    handles.script = script
    return diagram, handles
