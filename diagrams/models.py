"""Models of the station: the shipped iiwa 14 and probe tool, and the bunny as a table-top object.

Pure helpers over a :class:`MultibodyPlant` that has not been finalised yet (the collision filter
works before or after ``Finalize()``, but before any context exists):

- :func:`bunny_obj_path` converts the Stanford bunny scan (PLY) into a cached OBJ, the format
  Drake loads, scaled, z-up and standing on z = 0; :func:`bunny_collision_obj_path` makes a
  coarser copy of it (quadric decimation) for contact, cached beside it;
- :func:`add_bunny` adds it welded to the world as a rigid-hydroelastic mesh;
- :func:`paint_bunny` splits its visual into one coloured mesh per annotated region, so that the
  camera and Meshcat see the regions (the collision mesh stays one);
- :func:`add_iiwa_with_tool` parses ``models/`` (package ``teleop_vf_models``) and welds the arm
  to the world and the tool to its flange;
- :func:`filter_arm_bunny_collisions` lets only the tool touch the bunny;
- :func:`set_iiwa_pd_gains` arms the plant's own joint PD controllers;
- :func:`compensate_gravity` lets the plant compensate the arm's gravity itself.

The tool tip is compliant hydroelastic and the bunny rigid hydroelastic, so their contact is
hydroelastic. The arm's links have no hydroelastic properties; against the bunny they would fall
back to point contact with the mesh's convex hull (a phantom surface), hence the filter.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import (
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    CollisionFilterDeclaration,
    GeometrySet,
    InMemoryMesh,
    Mesh,
    ProximityProperties,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import (
    BodyIndex,
    ModelInstanceIndex,
    PdControllerGains,
    RigidBody,
    SpatialInertia,
)

from teleop_vf import paths
from teleop_vf.field.mesh import vertex_normals

__all__ = [
    "BUNNY_COLOR",
    "BUNNY_SCALE",
    "IIWA_KD",
    "IIWA_KP",
    "IIWA_URL",
    "MODELS_DIR",
    "MODELS_PACKAGE",
    "TOOL_TIP_RADIUS",
    "TOOL_URL",
    "X_7_TOOL",
    "BunnyVisual",
    "add_bunny",
    "add_iiwa_with_tool",
    "bunny_collision_obj_path",
    "bunny_mesh",
    "bunny_obj_path",
    "compensate_gravity",
    "decimated_bunny_mesh",
    "default_cache_dir",
    "filter_arm_bunny_collisions",
    "iiwa_body_indices",
    "models_package_map_path",
    "paint_bunny",
    "set_iiwa_pd_gains",
]

MODELS_DIR = paths.MODELS_DIR
MODELS_PACKAGE = "teleop_vf_models"
IIWA_URL = f"package://{MODELS_PACKAGE}/iiwa14/iiwa14.urdf"
TOOL_URL = f"package://{MODELS_PACKAGE}/tool/tool.sdf"

# The tool's mounting face sits on the flange, 45 mm along iiwa_link_7's z axis.
X_7_TOOL = RigidTransform([0.0, 0.0, 0.045])
# Radius of the tool's sphere tip; frame tool_tip is its far pole, tool_tip_center its centre.
TOOL_TIP_RADIUS = 0.01

# The scan is 0.153 m tall once z-up; 1.8 makes a 0.276 m table-top bunny.
BUNNY_SCALE = 1.8
# The bunny's own diffuse colour (RGBA): the free region's when it is painted.
BUNNY_COLOR = (0.85, 0.78, 0.66, 1.0)
# Bump when the conversion changes, so that stale cached OBJ files are not reused.
_BUNNY_OBJ_VERSION = 2
# The scan's triangles once degenerate ones are dropped (bun_zipper_res2).
_BUNNY_TRIANGLES = 16301

# In-plant joint PD gains, N·m/rad and N·m·s/rad: twice the stiffness that first held the arm
# in contact (its deflection under a contact force that changes along the path makes the tip's
# speed waver), and damping 2.4·√(kp·m) with m a nominal inertia per joint (4/3 of the first
# ratio): a tip that friction held back and let go overshoots its setpoint less. What each
# choice costs and gains: docs/simulation.md, "The arm's joint PD".
IIWA_KP = 2.0 * np.array([4000.0, 4000.0, 3000.0, 3000.0, 1500.0, 1000.0, 500.0])
IIWA_KD = 2.4 * np.sqrt(IIWA_KP * np.array([4.0, 4.0, 3.5, 3.5, 1.4, 1.2, 1.2]))


def models_package_map_path() -> Path:
    """The ``models/`` folder (package ``teleop_vf_models``) shipped in the repository."""
    if not (MODELS_DIR / "package.xml").is_file():
        raise FileNotFoundError(
            f"{MODELS_DIR}: no package.xml; teleop_vf's models/ folder ships with the repository "
            "(install it in editable mode)"
        )
    return MODELS_DIR


def default_cache_dir() -> Path:
    """Where converted assets go: ``$TELEOP_VF_CACHE``, else ``~/.cache/teleop_vf``."""
    configured = os.environ.get("TELEOP_VF_CACHE")
    return Path(configured).expanduser() if configured else Path.home() / ".cache" / "teleop_vf"


def bunny_mesh(scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The bunny scan's mesh as written by :func:`bunny_obj_path`, in the bunny's frame B.

    Turned z-up (y-up → z-up, a +90° turn about x), scaled, centred in x and y on its bounding
    box and standing on z = 0; unused vertices and degenerate triangles removed. Vertices (V, 3)
    in metres and triangles (F, 3), wound counter-clockwise seen from outside.
    """
    from teleop_vf.experiments.data import load_bunny_mesh

    vertices, faces = load_bunny_mesh()
    faces = faces[
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    ]
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    # (x, y, z) -> (x, -z, y): a proper rotation, so the triangles keep their outward winding.
    points = scale * np.column_stack([vertices[used, 0], -vertices[used, 2], vertices[used, 1]])
    low, high = points.min(axis=0), points.max(axis=0)
    points -= [(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2]]
    return points, faces


def bunny_obj_path(scale: float, cache_dir: Path | None = None) -> Path:
    """The Stanford bunny as a z-up table-top OBJ, ``scale`` times the scan's size, written once.

    The scan (0.153 m tall) is turned z-up, scaled, centred in x and y on its bounding box and
    set on z = 0, so that a pose X_WB places its base on a table; it carries vertex normals, which
    Drake's VTK renderer (the depth camera) requires. The file name holds the scale; an existing
    file is reused. The folder defaults to :func:`default_cache_dir`.
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"the bunny's scale must be positive, got {scale}")
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"bunny_v{_BUNNY_OBJ_VERSION}_scale{scale:g}.obj"
    if path.is_file():
        return path
    points, faces = bunny_mesh(float(scale))
    _write_obj(
        path, "Stanford bunny scan (bun_zipper_res2), z-up, base on z = 0, metres", points, faces
    )
    return path


def _write_obj(path: Path, header: str, points: np.ndarray, faces: np.ndarray) -> None:
    """An OBJ with area-weighted vertex normals, written atomically (concurrent writers leave
    one complete file)."""
    normals = vertex_normals(points, faces)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# {header}; by teleop_vf",
        *(f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in points),
        *(f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals),
        *(f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in faces + 1),
    ]
    partial = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    partial.write_text("\n".join(lines) + "\n")
    os.replace(partial, path)


def decimated_bunny_mesh(scale: float, triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bunny_mesh` decimated to about ``triangles`` triangles by quadric error
    (Garland–Heckbert, open3d's ``simplify_quadric_decimation``: each edge collapse keeps the
    surface where the squared distances to the original planes are least), degenerate
    triangles and unused vertices removed. Deterministic: the same input gives the same mesh."""
    import open3d as o3d  # (imported where used: its import is dear)

    points, faces = bunny_mesh(float(scale))
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(points), o3d.utility.Vector3iVector(faces.astype(np.int32))
    )
    mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(triangles))
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices, float), np.asarray(mesh.triangles, np.int64)


def bunny_collision_obj_path(
    scale: float, triangles: int = 0, cache_dir: Path | None = None
) -> Path:
    """The bunny's contact geometry as an OBJ: :func:`bunny_obj_path` itself when ``triangles``
    is 0 or at least the scan's (16,301), else :func:`decimated_bunny_mesh` to ``triangles``,
    written once beside it (``bunny_v<version>_scale<scale>_tri<triangles>.obj``) and reused.
    The visual (what the camera sees) stays the scan; only the surface the tool touches is the
    coarser one (docs/simulation.md gives its distance to the scan)."""
    full = bunny_obj_path(scale, cache_dir)
    if triangles < 0:
        raise ValueError(
            f"the collision mesh's triangle count must not be negative, got {triangles}"
        )
    if triangles == 0 or triangles >= _BUNNY_TRIANGLES:
        return full
    path = full.with_name(f"{full.stem}_tri{int(triangles)}.obj")
    if path.is_file():
        return path
    points, faces = decimated_bunny_mesh(scale, triangles)
    header = (
        f"Stanford bunny scan (bun_zipper_res2), z-up, base on z = 0, metres, decimated to "
        f"{len(faces)} triangles for contact"
    )
    _write_obj(path, header, points, faces)
    return path


@dataclass(frozen=True)
class BunnyVisual:
    """One visual part of the bunny: a triangle mesh in the bunny's frame B and its colour."""

    name: str
    points: np.ndarray  # (V, 3) m
    normals: np.ndarray  # (V, 3) unit
    faces: np.ndarray  # (F, 3), counter-clockwise seen from outside
    rgba: tuple[float, float, float, float]

    def obj_text(self) -> str:
        """The part as OBJ text with vertex normals (what Drake's VTK renderer needs)."""
        lines = [
            f"# {self.name}: part of the Stanford bunny's visual, by teleop_vf",
            *(f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in self.points),
            *(f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in self.normals),
            *(f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in self.faces + 1),
        ]
        return "\n".join(lines) + "\n"

    def mesh(self) -> Mesh:
        """An in-memory Drake mesh of the part."""
        return Mesh(InMemoryMesh(mesh_file=MemoryFile(self.obj_text(), ".obj", self.name)))


def _subdivide(
    points: np.ndarray, normals: np.ndarray, faces: np.ndarray, split: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the ``split`` faces 1 → 4 at their edge midpoints (shared midpoints made once;
    normals interpolated), keeping the winding."""
    chosen = faces[split]
    edges = np.concatenate([chosen[:, [0, 1]], chosen[:, [1, 2]], chosen[:, [2, 0]]])
    unique, inverse = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
    mid = len(points) + inverse.reshape(3, -1).T  # (S, 3): midpoints of ab, bc, ca
    n_mid = normals[unique[:, 0]] + normals[unique[:, 1]]
    n_mid /= np.maximum(np.linalg.norm(n_mid, axis=1, keepdims=True), 1e-12)
    points = np.concatenate([points, 0.5 * (points[unique[:, 0]] + points[unique[:, 1]])])
    normals = np.concatenate([normals, n_mid])
    a, b, c = chosen.T
    ab, bc, ca = mid.T
    children = np.concatenate(
        [np.column_stack(t) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
    )
    return points, normals, np.concatenate([faces[~split], children])


def paint_bunny(
    scale: float,
    X_WB: RigidTransform,
    regions: Sequence[tuple[str, Callable[[np.ndarray], np.ndarray], Sequence[float]]],
    *,
    base_color: Sequence[float] = BUNNY_COLOR,
    levels: int = 3,
) -> list[BunnyVisual]:
    """The bunny's visual split by region: the unpainted rest in ``base_color``, then one part
    per region that claims faces, in its RGBA colour (values 0–1).

    ``regions`` are (name, inside, rgba) with ``inside`` mapping (M, 3) world points to an (M,)
    bool mask; a face belongs to the first region holding its centroid. Faces whose corners
    lie in different regions are split ``levels`` times first (1 → 4 at the edge midpoints), so
    the paint follows a region's border to an eighth of the mesh's edge length at the default.
    """
    points, faces = bunny_mesh(float(scale))
    normals = vertex_normals(points, faces)
    R, t = X_WB.rotation().matrix(), X_WB.translation()

    def region_of(p_B: np.ndarray) -> np.ndarray:
        p_W = p_B @ R.T + t
        out = np.zeros(len(p_B), dtype=np.int64)
        for r, (_, inside, _) in reversed(list(enumerate(regions, start=1))):
            out[np.asarray(inside(p_W), dtype=bool)] = r
        return out

    for _ in range(levels if regions else 0):
        corner = region_of(points)[faces]
        split = (corner != corner[:, :1]).any(axis=1)
        if not split.any():
            break
        points, normals, faces = _subdivide(points, normals, faces, split)
    face_region = region_of(points[faces].mean(axis=1))
    parts = []
    colors = [tuple(base_color), *(tuple(rgba) for _, _, rgba in regions)]
    names = ["bunny_visual", *(f"bunny_visual_{name}" for name, _, _ in regions)]
    for r, (name, rgba) in enumerate(zip(names, colors)):
        chosen = faces[face_region == r]
        if not len(chosen):
            continue
        used, local = np.unique(chosen, return_inverse=True)
        parts.append(
            BunnyVisual(name, points[used], normals[used], local.reshape(-1, 3), rgba)  # type: ignore[arg-type]
        )
    return parts


def add_bunny(
    plant: MultibodyPlant,
    obj_path: Path | str,
    X_WB: RigidTransform,
    *,
    name: str = "bunny",
    friction: float = 0.4,
    hunt_crossley_dissipation: float = 5.0,
    resolution_hint: float = 0.01,
    color: tuple[float, float, float, float] = BUNNY_COLOR,
    visuals: Sequence[BunnyVisual] = (),
    collision_obj_path: Path | str | None = None,
) -> tuple[ModelInstanceIndex, BodyIndex]:
    """Add the OBJ at ``obj_path`` welded to the world at ``X_WB`` as a rigid-hydroelastic mesh
    (``collision_obj_path``'s instead, when given, e.g. :func:`bunny_collision_obj_path`).

    The visual is the same mesh in ``color``, or the given ``visuals`` (e.g. from
    :func:`paint_bunny`), each a geometry of its own with illustration and perception roles, so
    the camera and Meshcat both see the colours. Returns the new model instance and the
    bunny's body. The resolution hint is recorded but Drake uses a rigid mesh's own triangles
    as they are.
    """
    instance = plant.AddModelInstance(name)
    body = plant.AddRigidBody(name, instance, SpatialInertia.SolidSphereWithMass(1.0, 0.1))
    plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WB)
    mesh = Mesh(str(obj_path), 1.0)
    collision = mesh if collision_obj_path is None else Mesh(str(collision_obj_path), 1.0)
    properties = ProximityProperties()
    AddRigidHydroelasticProperties(resolution_hint, properties)
    AddContactMaterial(
        dissipation=hunt_crossley_dissipation,
        friction=CoulombFriction(friction, friction),
        properties=properties,
    )
    plant.RegisterCollisionGeometry(
        body, RigidTransform(), collision, f"{name}_collision", properties
    )
    if not visuals:
        plant.RegisterVisualGeometry(
            body, RigidTransform(), mesh, f"{name}_visual", np.array(color)
        )
    for part in visuals:
        plant.RegisterVisualGeometry(
            body, RigidTransform(), part.mesh(), part.name, np.array(part.rgba)
        )
    return instance, body.index()


def add_iiwa_with_tool(
    plant: MultibodyPlant, X_WBase: RigidTransform | None = None
) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    """Parse the shipped iiwa 14 and tool, weld the base at ``X_WBase`` (default: the world
    origin) and the tool to ``iiwa_link_7`` at its flange. Returns (iiwa, tool) model instances."""
    parser = Parser(plant)
    parser.package_map().AddPackageXml(str(models_package_map_path() / "package.xml"))
    (iiwa,) = parser.AddModels(url=IIWA_URL)
    (tool,) = parser.AddModels(url=TOOL_URL)
    plant.WeldFrames(
        plant.world_frame(),
        plant.GetFrameByName("iiwa_link_0", iiwa),
        X_WBase if X_WBase is not None else RigidTransform(),
    )
    plant.WeldFrames(
        plant.GetFrameByName("iiwa_link_7", iiwa),
        plant.GetFrameByName("tool_body", tool),
        X_7_TOOL,
    )
    return iiwa, tool


def iiwa_body_indices(plant: MultibodyPlant, iiwa: ModelInstanceIndex) -> list[BodyIndex]:
    """The arm's bodies, iiwa_link_0 … iiwa_link_7 (the tool is another model instance)."""
    return list(plant.GetBodyIndices(iiwa))


def filter_arm_bunny_collisions(
    plant: MultibodyPlant,
    scene_graph: SceneGraph,
    iiwa_instance: ModelInstanceIndex,
    bunny_body: BodyIndex | RigidBody,
    *,
    tool_instance: ModelInstanceIndex | None = None,
) -> None:
    """Exclude contact between every arm link and the bunny, so only the tool can touch it.

    The links have no hydroelastic properties: against the bunny they would fall back to point
    contact with its convex hull. With ``tool_instance``, the tool's geometries other than its tip
    (the shaft) are excluded too, so that only the tip touches the bunny; that saves the shaft's
    hydroelastic query every step, at the price of a shaft that passes through the bunny
    unnoticed. Call after the geometry is registered and
    before any context is created.
    """
    body = plant.get_body(bunny_body) if isinstance(bunny_body, BodyIndex) else bunny_body
    arm = plant.CollectRegisteredGeometries(
        [plant.get_body(index) for index in plant.GetBodyIndices(iiwa_instance)]
    )
    if tool_instance is not None:
        inspector = scene_graph.model_inspector()
        arm.Add(
            [
                geometry
                for index in plant.GetBodyIndices(tool_instance)
                for geometry in plant.GetCollisionGeometriesForBody(plant.get_body(index))
                if inspector.GetName(geometry)
                != f"{plant.GetModelInstanceName(tool_instance)}::tip"
            ]
        )
    bunny = GeometrySet(plant.GetCollisionGeometriesForBody(body))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(arm, bunny)
    )


def compensate_gravity(plant: MultibodyPlant, *instances: ModelInstanceIndex) -> None:
    """Turn gravity off for the bodies of ``instances`` (before ``Finalize()``): an ideal
    gravity compensation at the measured configuration, as the iiwa's own joint controllers
    provide beneath any commanded torque. A controller then need not compute τ_g every step."""
    gravity = plant.mutable_gravity_field()
    for instance in instances:
        gravity.set_enabled(instance, False)


def set_iiwa_pd_gains(
    plant: MultibodyPlant,
    iiwa: ModelInstanceIndex,
    kp: np.ndarray = IIWA_KP,
    kd: np.ndarray = IIWA_KD,
) -> None:
    """Arm the plant's joint PD controllers on the iiwa's 7 actuators (before ``Finalize()``).

    The plant then adds kp (q_d − q) + kd (v_d − v) to the actuation input; drive the iiwa's
    desired-state input port with [q_d, v_d].
    """
    actuators = [plant.GetJointActuatorByName(f"iiwa_joint_{i}", iiwa) for i in range(1, 8)]
    kp, kd = np.broadcast_to(kp, 7), np.broadcast_to(kd, 7)
    for actuator, p, d in zip(actuators, kp, kd):
        actuator.set_controller_gains(PdControllerGains(p=float(p), d=float(d)))
