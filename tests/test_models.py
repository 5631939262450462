"""The shipped iiwa 14 and tool, and the bunny scene: parsing, limits, and a real contact simulation.

The arm is held by the plant's own joint PD (with gravity feed-forward) in a configuration found by
inverse kinematics that puts the tool tip 5 mm inside the bunny's back along the surface normal;
the tip must then make hydroelastic contact with a sane force, and no arm link may touch the bunny.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import BodyIndex, ModelInstanceIndex
from pydrake.solvers import Solve
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder

from teleop_vf.diagrams import models
from teleop_vf.diagrams.models import (
    BUNNY_COLOR,
    BUNNY_SCALE,
    TOOL_TIP_RADIUS,
    add_bunny,
    add_iiwa_with_tool,
    bunny_collision_obj_path,
    bunny_mesh,
    bunny_obj_path,
    filter_arm_bunny_collisions,
    paint_bunny,
    set_iiwa_pd_gains,
)

pytestmark = pytest.mark.drake

POSITION_LIMITS_DEG = [170, 120, 170, 120, 170, 120, 175]
VELOCITY_LIMITS_DEG = [85, 85, 100, 75, 130, 135, 135]
EFFORT_LIMITS = [320, 320, 176, 176, 110, 40, 40]
# At x = 0.6 m with a 90° yaw every joint stays well inside its limits on the back.
X_WB = RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2), [0.6, 0.0, 0.0])
PRESS = 0.005  # commanded depth of the tool tip below the surface, m
Q_NOMINAL = np.array([0.0, 0.1, 0.0, -1.2, 0.0, 1.6, 0.0])  # elbow up, tool pointing down


@dataclass
class Scene:
    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    iiwa: ModelInstanceIndex
    tool: ModelInstanceIndex
    bunny_body: BodyIndex


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("teleop_vf_cache")


def build_scene(cache_dir, approximation: str = "sap", *, tip_only: bool = False) -> Scene:
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(
            time_step=1e-3,
            discrete_contact_approximation=approximation,
            contact_model="hydroelastic_with_fallback",
        ),
        builder,
    )
    iiwa, tool = add_iiwa_with_tool(plant)
    _, bunny_body = add_bunny(plant, bunny_obj_path(BUNNY_SCALE, cache_dir), X_WB)
    set_iiwa_pd_gains(plant, iiwa)
    plant.Finalize()
    filter_arm_bunny_collisions(
        plant, scene_graph, iiwa, bunny_body, tool_instance=tool if tip_only else None
    )
    return Scene(builder.Build(), plant, scene_graph, iiwa, tool, bunny_body)


@pytest.fixture(scope="module")
def scene(cache) -> Scene:
    return build_scene(cache)


def surface_point(xy_B=(0.0, -0.02)) -> tuple[np.ndarray, np.ndarray]:
    """Where a vertical ray at xy_B (bunny frame) first meets the bunny's back, and the outward
    normal there averaged over 15 mm (the tip's scale), both in the world."""
    P, F = bunny_mesh(BUNNY_SCALE)
    a, b, c = (P[F[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    area2 = np.linalg.norm(normal, axis=1)
    normal /= area2[:, None]

    def cross2(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    e1, e2, d = (b - a)[:, :2], (c - a)[:, :2], np.asarray(xy_B) - a[:, :2]
    den = cross2(e1, e2)
    ok = np.abs(den) > 1e-12
    u = np.where(ok, cross2(d, e2) / np.where(ok, den, 1), -1)
    v = np.where(ok, cross2(e1, d) / np.where(ok, den, 1), -1)
    hit = (u >= 0) & (v >= 0) & (u + v <= 1)
    z = a[:, 2] + u * (b - a)[:, 2] + v * (c - a)[:, 2]
    top = np.flatnonzero(hit)[np.argmax(z[hit])]
    p_B = np.array([xy_B[0], xy_B[1], z[top]])
    near = (np.linalg.norm((a + b + c) / 3 - p_B, axis=1) < 0.015) & (normal @ normal[top] > 0)
    n_B = (area2[near, None] * normal[near]).sum(axis=0)
    n_B /= np.linalg.norm(n_B)
    return X_WB @ p_B, X_WB.rotation() @ n_B


def solve_tip_ik(plant, p_W, n_W, q_guess) -> np.ndarray:
    """Joint positions with tool_tip at p_W and the tool axis along −n_W, near q_guess."""
    ik = InverseKinematics(plant)  # joint limits included
    tip = plant.GetFrameByName("tool_tip")
    ik.AddPositionConstraint(tip, np.zeros(3), plant.world_frame(), p_W - 1e-5, p_W + 1e-5)
    ik.AddAngleBetweenVectorsConstraint(plant.world_frame(), -n_W, tip, [0, 0, 1], 0.0, 1e-3)
    prog = ik.get_mutable_prog()
    prog.AddQuadraticErrorCost(np.eye(7), Q_NOMINAL, ik.q())
    prog.SetInitialGuess(ik.q(), q_guess)
    result = Solve(prog)
    assert result.is_success(), result.get_solution_result()
    return result.GetSolution(ik.q())


def hold(scene: Scene, q_start, q_hold, duration: float):
    """Simulate the arm starting at q_start, held at q_hold by in-plant PD + gravity feed-forward.

    Returns the plant context at the end, the magnitude of the hydroelastic contact force every
    50 ms, and the wall time.
    """
    plant, iiwa = scene.plant, scene.iiwa
    context = scene.diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, iiwa, q_start)
    plant.get_desired_state_input_port(iiwa).FixValue(plant_context, np.r_[q_hold, np.zeros(7)])
    at_hold = plant.CreateDefaultContext()
    plant.SetPositions(at_hold, iiwa, q_hold)
    plant.get_actuation_input_port(iiwa).FixValue(
        plant_context, -plant.CalcGravityGeneralizedForces(at_hold)
    )
    simulator = Simulator(scene.diagram, context)
    simulator.Initialize()
    samples = []
    start = time.perf_counter()
    for t in np.arange(0.05, duration + 1e-9, 0.05):
        simulator.AdvanceTo(t)
        results = plant.get_contact_results_output_port().Eval(plant_context)
        samples.append(
            sum(
                np.linalg.norm(results.hydroelastic_contact_info(i).F_Ac_W().translational())
                for i in range(results.num_hydroelastic_contacts())
            )
        )
    return plant_context, np.array(samples), time.perf_counter() - start


# ---------------------------------------------------------------------------------------------


def test_iiwa_has_seven_torque_actuators_with_the_data_sheet_limits(scene):
    plant, iiwa = scene.plant, scene.iiwa
    actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices(iiwa)]
    assert [a.name() for a in actuators] == [f"iiwa_joint_{i}" for i in range(1, 8)]
    assert plant.num_positions(iiwa) == 7 and plant.num_actuated_dofs(iiwa) == 7
    for actuator, q_max, v_max, effort in zip(
        actuators, POSITION_LIMITS_DEG, VELOCITY_LIMITS_DEG, EFFORT_LIMITS
    ):
        joint = actuator.joint()
        np.testing.assert_allclose(np.degrees(joint.position_upper_limits()), [q_max])
        np.testing.assert_allclose(np.degrees(joint.position_lower_limits()), [-q_max])
        np.testing.assert_allclose(np.degrees(joint.velocity_upper_limits()), [v_max])
        assert actuator.effort_limit() == effort
        assert joint.default_damping() == 0.5
        assert actuator.default_rotor_inertia() > 0 and actuator.default_gear_ratio() >= 100
    # Reflected rotor inertia dominates the joint-space inertia of joint 1 (about 3.4 kg·m²).
    reflected = [a.default_rotor_inertia() * a.default_gear_ratio() ** 2 for a in actuators]
    np.testing.assert_allclose(reflected[:4], 3.382, rtol=1e-3)


def test_kinematics_and_mass_match_the_public_description(scene):
    plant = scene.plant
    context = plant.CreateDefaultContext()
    X_W7 = plant.EvalBodyPoseInWorld(context, plant.GetBodyByName("iiwa_link_7"))
    np.testing.assert_allclose(X_W7.translation(), [0, 0, 1.261], atol=1e-12)
    np.testing.assert_allclose(X_W7.rotation().matrix(), np.eye(3), atol=1e-12)
    X_WTip = plant.GetFrameByName("tool_tip").CalcPoseInWorld(context)
    np.testing.assert_allclose(X_WTip.translation(), [0, 0, 1.261 + 0.045 + 0.13], atol=1e-12)
    centre = plant.GetFrameByName("tool_tip_center").CalcPoseInWorld(context).translation()
    assert np.isclose(X_WTip.translation()[2] - centre[2], TOOL_TIP_RADIUS)
    masses = [plant.GetBodyByName(f"iiwa_link_{i}").default_mass() for i in range(1, 8)]
    np.testing.assert_allclose(masses, [5.76, 6.35, 3.5, 3.5, 3.5, 1.8, 1.2])
    # Joints 2, 4, 6 turn about ±y at q = 0, the others about z.
    axes = []
    for i in range(1, 8):
        joint = plant.GetJointByName(f"iiwa_joint_{i}")
        R_WF = joint.frame_on_parent().CalcPoseInWorld(context).rotation()
        axes.append(R_WF @ joint.revolute_axis())
    np.testing.assert_allclose(
        np.abs(axes), np.tile([[0, 0, 1], [0, 1, 0]], (4, 1))[:7], atol=1e-12
    )


def test_tool_tip_is_compliant_hydroelastic_and_arm_bunny_pairs_are_filtered(scene):
    plant, inspector = scene.plant, scene.scene_graph.model_inspector()
    (tip,) = [
        g
        for g in plant.GetCollisionGeometriesForBody(plant.GetBodyByName("tool_body"))
        if inspector.GetName(g).endswith("tip")
    ]
    # pydrake cannot read the compliance type itself; a modulus is what only compliant geometry
    # carries, and the contact test below shows the pair is compliant-rigid (rigid-rigid gives
    # no hydroelastic contact).
    properties = inspector.GetProximityProperties(tip)
    assert properties.HasProperty("hydroelastic", "compliance_type")
    assert 1e6 <= properties.GetProperty("hydroelastic", "hydroelastic_modulus") <= 5e6
    assert properties.GetProperty("hydroelastic", "resolution_hint") == 0.008
    bunny = plant.GetCollisionGeometriesForBody(plant.get_body(scene.bunny_body))
    assert len(bunny) == 1
    bunny_properties = inspector.GetProximityProperties(bunny[0])
    assert bunny_properties.HasProperty("hydroelastic", "compliance_type")
    assert not bunny_properties.HasProperty("hydroelastic", "hydroelastic_modulus")
    arm = [
        g
        for body in plant.GetBodyIndices(scene.iiwa)
        for g in plant.GetCollisionGeometriesForBody(plant.get_body(body))
    ]
    assert len(arm) >= 8
    assert all(inspector.CollisionFiltered(g, bunny[0]) for g in arm)
    assert not inspector.CollisionFiltered(tip, bunny[0])


def test_the_shaft_touches_the_bunny_unless_filtered_too(scene, cache):
    for tip_only in (False, True):
        built = scene if not tip_only else build_scene(cache, tip_only=True)
        plant, inspector = built.plant, built.scene_graph.model_inspector()
        (bunny,) = plant.GetCollisionGeometriesForBody(plant.get_body(built.bunny_body))
        tool = {
            inspector.GetName(g): g
            for g in plant.GetCollisionGeometriesForBody(plant.GetBodyByName("tool_body"))
        }
        assert set(tool) == {"tool::tip", "tool::shaft"}
        assert not inspector.CollisionFiltered(tool["tool::tip"], bunny)
        assert inspector.CollisionFiltered(tool["tool::shaft"], bunny) == tip_only


def test_bunny_obj_is_a_z_up_table_top_object_written_once(cache, monkeypatch):
    path = bunny_obj_path(BUNNY_SCALE, cache)
    assert path.parent == cache and f"{BUNNY_SCALE:g}" in path.name and path.suffix == ".obj"
    stamp = path.stat().st_mtime_ns
    assert bunny_obj_path(BUNNY_SCALE, cache) == path and path.stat().st_mtime_ns == stamp
    lines = path.read_text().splitlines()
    rows = {
        kind: [line.split()[1:] for line in lines if line.split()[:1] == [kind]]
        for kind in ("v", "vn", "f")
    }
    vertices = np.array(rows["v"], dtype=float)
    normals = np.array(rows["vn"], dtype=float)
    faces = np.array([[int(corner.split("/")[0]) for corner in face] for face in rows["f"]])
    # Drake's VTK renderer refuses an OBJ without normals.
    assert normals.shape == vertices.shape
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    assert faces.min() == 1 and faces.max() == len(vertices)
    assert abs(vertices[:, 2].min()) < 1e-6
    height = vertices[:, 2].max()
    assert 0.25 < height < 0.30  # the 0.153 m scan, scaled by 1.8
    np.testing.assert_allclose((vertices.min(0) + vertices.max(0))[:2], 0, atol=1e-6)
    # Outward winding survives the rotation: the enclosed volume is positive.
    a, b, c = (vertices[faces[:, i] - 1] for i in range(3))
    assert np.einsum("ij,ij->", a, np.cross(b, c)) / 6 > 0
    monkeypatch.setenv("TELEOP_VF_CACHE", str(cache / "env"))
    assert bunny_obj_path(1.0).parent == cache / "env"
    with pytest.raises(ValueError):
        bunny_obj_path(0.0, cache)
    assert models.default_cache_dir() == cache / "env"


def test_the_collision_mesh_is_the_scan_decimated_once_and_the_same_every_time(cache):
    """bunny_collision_obj_path: the scan itself at 0 triangles; else about that many triangles
    within a few mm of the scan, written beside it once, and the same bytes when made again."""
    assert bunny_collision_obj_path(BUNNY_SCALE, 0, cache) == bunny_obj_path(BUNNY_SCALE, cache)
    path = bunny_collision_obj_path(BUNNY_SCALE, 2000, cache)
    assert path.parent == cache and path.name.endswith("_tri2000.obj")
    stamp, text = path.stat().st_mtime_ns, path.read_bytes()
    assert bunny_collision_obj_path(BUNNY_SCALE, 2000, cache).stat().st_mtime_ns == stamp
    points, faces = models.decimated_bunny_mesh(BUNNY_SCALE, 2000)
    assert 1900 <= len(faces) <= 2000
    path.unlink()
    assert bunny_collision_obj_path(BUNNY_SCALE, 2000, cache).read_bytes() == text
    # Every scan vertex lies near the coarse surface: 0.5 mm on average, under 4 mm.
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(points.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(faces.astype(np.int32))
    scene.add_triangles(mesh)
    scan, _ = models.bunny_mesh(BUNNY_SCALE)
    distance = scene.compute_distance(o3d.core.Tensor(scan.astype(np.float32))).numpy()
    assert distance.mean() < 0.001 and distance.max() < 0.004
    with pytest.raises(ValueError):
        bunny_collision_obj_path(BUNNY_SCALE, -1, cache)


def test_pressing_the_tip_into_the_bunny_gives_hydroelastic_contact_only_at_the_tip(scene, caplog):
    plant, inspector = scene.plant, scene.scene_graph.model_inspector()
    p_W, n_W = surface_point()
    q_press = solve_tip_ik(plant, p_W - PRESS * n_W, n_W, Q_NOMINAL)
    q_hover = solve_tip_ik(plant, p_W + 0.01 * n_W, n_W, q_press)
    upper = plant.GetPositionUpperLimits()
    assert np.all(np.abs(q_press) < 0.8 * upper)

    with caplog.at_level(logging.WARNING, logger="drake"):
        # Held 1 cm above the surface: no contact at all.
        context, force, _ = hold(scene, q_hover, q_hover, 0.2)
        assert not force.any()
        # Moved in to the 5 mm press and held there.
        context, force, _ = hold(scene, q_hover, q_press, 0.6)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]

    results = plant.get_contact_results_output_port().Eval(context)
    assert results.num_point_pair_contacts() == 0
    assert results.num_hydroelastic_contacts() == 1
    info = results.hydroelastic_contact_info(0)
    names = {
        inspector.GetName(info.contact_surface().id_M()),
        inspector.GetName(info.contact_surface().id_N()),
    }
    assert names == {"tool::tip", "bunny::bunny_collision"}
    normal_force = abs(info.F_Ac_W().translational() @ n_W)
    assert 1.0 < normal_force < 50.0
    # Steady: the last 0.2 s vary by less than 5 %.
    assert np.ptp(force[-4:]) < 0.05 * force[-1]
    # The tip really is inside the surface, by less than the commanded 5 mm (the arm gives).
    p_WTip = plant.GetFrameByName("tool_tip").CalcPoseInWorld(context).translation()
    depth = (p_W - p_WTip) @ n_W
    assert 0.0005 < depth < PRESS


def test_a_depth_camera_sees_the_bunny_where_the_model_puts_it(cache):
    """The OBJ loads in Drake's VTK renderer (it needs normals) and stands where X_WB puts it."""
    from pydrake.common.schema import Transform
    from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
    from pydrake.math import RollPitchYaw
    from pydrake.systems.sensors import ApplyCameraConfig, CameraConfig

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    add_bunny(plant, bunny_obj_path(BUNNY_SCALE, cache), X_WB)
    plant.Finalize()
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    p_W, _ = surface_point()
    height = 0.8
    config = CameraConfig(
        width=64, height=48, name="above", renderer_name="vtk", rgb=False, depth=True
    )
    # Looking straight down (camera z along world −z) from above the surface point.
    config.X_PB = Transform(RigidTransform(RollPitchYaw(np.pi, 0, 0), [p_W[0], p_W[1], height]))
    ApplyCameraConfig(config=config, builder=builder)
    camera = builder.GetSubsystemByName("rgbd_sensor_above")
    builder.ExportOutput(camera.depth_image_32F_output_port(), "depth")
    diagram = builder.Build()
    depth = np.array(diagram.GetOutputPort("depth").Eval(diagram.CreateDefaultContext()).data)
    centre = depth[24, 32, 0]
    assert abs(centre - (height - p_W[2])) < 0.005
    assert not np.isfinite(depth[0, 0, 0]) or depth[0, 0, 0] > height - 0.05  # table level: nothing


def _area(points: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (points[faces[:, i]] for i in range(3))
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def test_painting_splits_the_visual_by_region_along_the_region_borders():
    P_B, F = bunny_mesh(BUNNY_SCALE)
    top, _ = surface_point()

    def ball(center, radius):
        return lambda p: np.linalg.norm(p - center, axis=1) <= radius

    red, blue = (0.9, 0.1, 0.1, 1.0), (0.1, 0.2, 0.9, 1.0)
    # "later" overlaps "first" and holds only what "first" leaves it.
    regions = [
        ("first", ball(top, 0.02), red),
        ("later", ball(top + np.array([0, 0.02, 0]), 0.02), blue),
    ]
    parts = paint_bunny(BUNNY_SCALE, X_WB, regions)
    assert [p.name for p in parts] == ["bunny_visual", "bunny_visual_first", "bunny_visual_later"]
    assert [p.rgba for p in parts] == [BUNNY_COLOR, red, blue]
    # The parts tile the surface: splitting faces keeps the area, and the part's faces are
    # where their region says, the first region winning the overlap.
    assert sum(_area(p.points, p.faces) for p in parts) == pytest.approx(_area(P_B, F), rel=1e-9)
    for part in parts:
        np.testing.assert_allclose(np.linalg.norm(part.normals, axis=1), 1, atol=1e-9)
        a, b, c = (part.points[part.faces[:, i]] for i in range(3))
        outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), part.normals[part.faces[:, 0]])
        assert (outward > 0).mean() > 0.99  # the winding still faces out
    centroid = {
        p.name: (p.points[p.faces].mean(axis=1) @ X_WB.rotation().matrix().T + X_WB.translation())
        for p in parts
    }
    assert regions[0][1](centroid["bunny_visual_first"]).all()
    later = centroid["bunny_visual_later"]
    assert regions[1][1](later).all() and not regions[0][1](later).any()
    rest = centroid["bunny_visual"]
    assert not (regions[0][1](rest) | regions[1][1](rest)).any()
    # Three splits: faces along a border are an eighth of the mesh's edges.
    edge = np.linalg.norm(P_B[F[:, 0]] - P_B[F[:, 1]], axis=1).max()
    first = parts[1]
    corners = first.points[first.faces] @ X_WB.rotation().matrix().T + X_WB.translation()
    outside = ~regions[0][1](corners.reshape(-1, 3)).reshape(-1, 3)
    border = first.faces[outside.any(axis=1)]
    assert len(border)
    assert np.linalg.norm(
        first.points[border[:, 0]] - first.points[border[:, 1]], axis=1
    ).max() <= (edge / 8 + 1e-9)
    # The painted area is the ball's cap, to within the border's faces.
    cap = _area(first.points, first.faces)
    fine = paint_bunny(BUNNY_SCALE, X_WB, regions[:1], levels=5)[1]
    assert cap == pytest.approx(_area(fine.points, fine.faces), rel=0.03)
    # No region: the one mesh.
    (whole,) = paint_bunny(BUNNY_SCALE, X_WB, [])
    assert len(whole.faces) == len(F)


def test_a_painted_bunny_keeps_one_collision_mesh_and_renders_its_colours(cache):
    """Each part is a visual geometry with illustration and perception colours; the camera
    sees the painted patch in its colour and the rest in the bunny's."""
    from pydrake.common.schema import Transform
    from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams, Rgba
    from pydrake.math import RollPitchYaw
    from pydrake.systems.sensors import ApplyCameraConfig, CameraConfig

    p_W, _ = surface_point()
    red = (0.9, 0.1, 0.1, 1.0)
    parts = paint_bunny(
        BUNNY_SCALE, X_WB, [("patch", lambda p: np.linalg.norm(p - p_W, axis=1) < 0.02, red)]
    )
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    _, body = add_bunny(plant, bunny_obj_path(BUNNY_SCALE, cache), X_WB, visuals=parts)
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    assert len(plant.GetCollisionGeometriesForBody(plant.get_body(body))) == 1
    visuals = plant.GetVisualGeometriesForBody(plant.get_body(body))
    assert [inspector.GetName(g) for g in visuals] == [
        "bunny::bunny_visual",
        "bunny::bunny_visual_patch",
    ]
    for geometry, rgba in zip(visuals, (BUNNY_COLOR, red)):
        for properties in (
            inspector.GetIllustrationProperties(geometry),
            inspector.GetPerceptionProperties(geometry),
        ):
            assert properties.GetProperty("phong", "diffuse") == Rgba(*rgba)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    config = CameraConfig(width=64, height=48, name="above", renderer_name="vtk", rgb=True)
    # 12 cm above the patch, looking down (2 mm a pixel): the patch is 20 pixels across.
    config.X_PB = Transform(
        RigidTransform(RollPitchYaw(np.pi, 0, 0), [p_W[0], p_W[1], p_W[2] + 0.12])
    )
    ApplyCameraConfig(config=config, builder=builder)
    camera = builder.GetSubsystemByName("rgbd_sensor_above")
    builder.ExportOutput(camera.color_image_output_port(), "color")
    diagram = builder.Build()
    rgb = np.array(diagram.GetOutputPort("color").Eval(diagram.CreateDefaultContext()).data)
    centre = rgb[22:27, 30:35, :3].reshape(-1, 3).astype(float)
    chroma = centre / centre.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(
        chroma, np.tile(np.array(red[:3]) / sum(red[:3]), (25, 1)), atol=0.03
    )
    beside = rgb[22:27, [12, 14, 50, 52], :3].reshape(-1, 3).astype(float)  # 2 cm beside it
    chroma = beside / beside.sum(axis=1, keepdims=True)
    beige = np.array(BUNNY_COLOR[:3]) / sum(BUNNY_COLOR[:3])
    np.testing.assert_allclose(chroma, np.tile(beige, (20, 1)), atol=0.03)
