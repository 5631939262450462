"""The station's scenario: what is simulated, where, with which gains, fields and operator script.

A :class:`Scenario` is a dataclass read from YAML with pydrake's ``yaml_load_typed`` (see
:func:`load_scenario` and ``configs/station_test.yaml``); it embeds Drake's own config structs
(``MultibodyPlantConfig``, ``CameraConfig``, ``DrakeLcmParams``) and ours
(:class:`teleop_vf.control.admittance.AdmittanceGains`,
:class:`teleop_vf.systems.camera.CloudAcquisitionConfig`).

Coordinates. Everything in a scenario is in the world frame W (z up, metres; the iiwa's base at
the origin), except field specifications: the field YAML files (``configs/field_*.yaml``) use the
raw scan's coordinates (manipulation's ``bun_zipper_res2.ply``: y up, metres, unscaled), so that
one spec serves every placement. :func:`scan_to_world` gives the similarity transform from scan
coordinates to W for a :class:`BunnyPlacement`, and :func:`field_spec_in_world` maps a spec's
geometric selectors through it. A :class:`FieldSource` says which frame its file uses.

Painting. The station paints every sphere or box region of the scenario's field specs onto the
bunny's visual in the region's ``color`` (else :data:`PAINT_PALETTE`'s, by its order in the
spec), so the camera sees the annotation; a :class:`FieldSource` with ``segment: color`` then
finds its regions in the camera's cloud by that colour's chromaticity instead of by geometry
(:func:`color_segmented`), as the paper's Φ maps (p, c) to behaviours.
"""

import dataclasses as dc
import typing
from pathlib import Path

import numpy as np
from pydrake.common.schema import Rotation, Transform
from pydrake.common.yaml import yaml_load_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.sensors import CameraConfig

from teleop_vf.control.admittance import AdmittanceGains
from teleop_vf.control.schedule import SetpointSchedule
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.regions import (
    BoxSelector,
    ColorSelector,
    CreaseSelector,
    SphereSelector,
    chromaticity,
)
from teleop_vf.field.spec import FieldSpec, load_spec
from teleop_vf.systems.camera import CloudAcquisitionConfig

from .models import BUNNY_COLOR, BUNNY_SCALE

__all__ = [
    "PAINT_PALETTE",
    "BunnyPlacement",
    "FieldSource",
    "ForceKnot",
    "PaintedRegion",
    "ScanToWorld",
    "Scenario",
    "TimedSetpoints",
    "TimedTwist",
    "color_segmented",
    "field_spec_in_world",
    "load_scenario",
    "region_colors",
    "scan_to_world",
]

#: Paint colours (RGB 0–255) of a spec's regions without a ``color``, by their order: red, blue
#: and green are at least 0.44 apart in chromaticity from each other and from the bunny's own
#: colour; the rest need a smaller ``color_tol`` beside them.
PAINT_PALETTE: tuple[tuple[int, int, int], ...] = (
    (220, 40, 40),
    (40, 80, 220),
    (30, 190, 50),
    (210, 30, 210),
    (30, 170, 200),
    (230, 200, 20),
)
#: Regions that can be painted: those selected by geometry.
_PAINTABLE = (SphereSelector, BoxSelector)

#: Elbow up, tool pointing down, over the bunny's back (joint positions, rad).
DEFAULT_IIWA_POSITIONS = [0.0, 0.1, 0.0, -1.2, 0.0, 1.6, 0.0]


@dc.dataclass
class BunnyPlacement:
    """The bunny's base on the table: position (m), yaw about world z (degrees), scale of the scan;
    and the triangles of its contact surface (``collision_triangles``; 0: the scan's own 16,301).

    At x = 0.6 m with a 90° yaw every joint stays within 73 % of its limit along a path on the
    back; at x = 0.55 m without the yaw, joint 6 reached its limit and the force spiked to 30 N.
    A decimated contact surface (:func:`teleop_vf.diagrams.models.bunny_collision_obj_path`)
    makes the plant's contact query cheaper; the camera and Meshcat still see the scan.
    """

    x: float = 0.6
    y: float = 0.0
    yaw_deg: float = 90.0
    scale: float = BUNNY_SCALE
    collision_triangles: int = 0

    def X_WB(self) -> RigidTransform:
        return RigidTransform(
            RotationMatrix.MakeZRotation(np.radians(self.yaw_deg)), [self.x, self.y, 0.0]
        )


@dc.dataclass
class TimedTwist:
    """From time ``t`` (s) on, the operator commands tool velocity ``v`` (m/s, world)."""

    t: float = 0.0
    v: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])


@dc.dataclass
class ForceKnot:
    """The force setpoint is ``f`` (N) at time ``t`` (s), linear in between knots."""

    t: float = 0.0
    f: float = 10.0


@dc.dataclass
class TimedSetpoints:
    """The scenario's timed setpoints (its ``operator`` section): timed twists and a force
    profile, played as a :class:`~teleop_vf.control.schedule.SetpointSchedule`."""

    twists: list[TimedTwist] = dc.field(default_factory=list)
    force: list[ForceKnot] = dc.field(default_factory=lambda: [ForceKnot()])

    def schedule(self) -> SetpointSchedule:
        return SetpointSchedule(
            twist_times=[w.t for w in self.twists],
            twists=np.asarray([w.v for w in self.twists], float).reshape(-1, 3),
            force_times=[k.t for k in self.force],
            forces=[k.f for k in self.force],
        )


#: The frame of a field spec's coordinates, and how a field finds its regions in the cloud
#: (:class:`FieldSource`; the YAML schema holds them as strings).
SourceFrame = typing.Literal["scan", "world"]
SegmentBy = typing.Literal["geometry", "color"]


@dc.dataclass
class FieldSource:
    """A field specification file and the frame of its coordinates: ``scan`` (the raw bunny
    scan's, mapped with :func:`field_spec_in_world`) or ``world``. A relative path is relative
    to the scenario file.

    ``segment`` says how the cloud's regions are found: ``geometry`` (the spec's selectors) or
    ``color`` (each sphere or box region by the chromaticity of the colour the station paints
    it with, within ``color_tol``; see :func:`color_segmented`)."""

    spec: str = ""
    frame: str = "scan"  # a SourceFrame
    segment: str = "geometry"  # a SegmentBy
    color_tol: float = 0.2

    def geometry(self, bunny: BunnyPlacement) -> FieldSpec:
        """The spec in the world frame with its selectors as written (what is painted)."""
        spec = load_spec(self.spec)
        if self.frame == "scan":
            return field_spec_in_world(spec, scan_to_world(bunny))
        if self.frame == "world":
            return spec
        allowed = " or ".join(map(repr, typing.get_args(SourceFrame)))
        raise ValueError(f"field {self.spec}: frame must be {allowed}, got {self.frame!r}")

    def load(self, bunny: BunnyPlacement) -> FieldSpec:
        """The spec the field computation uses on the camera's cloud."""
        spec = self.geometry(bunny)
        if self.segment == "geometry":
            return spec
        if self.segment == "color":
            try:
                return color_segmented(spec, self.color_tol)
            except ValueError as e:
                raise ValueError(f"field {self.spec}: {e}") from None
        allowed = " or ".join(map(repr, typing.get_args(SegmentBy)))
        raise ValueError(f"field {self.spec}: segment must be {allowed}, got {self.segment!r}")


def _default_camera() -> CameraConfig:
    # Across the bunny from the robot, looking down at it.
    return CameraConfig(
        name="scene",
        width=640,
        height=480,
        renderer_name="vtk",
        renderer_class="RenderEngineVtk",
        rgb=True,
        depth=True,
        label=True,
        X_PB=Transform(
            translation=[1.25, 0.0, 0.7],
            rotation=Rotation(RollPitchYaw(np.radians([-131.743, 0.0, 90.0]))),
        ),
    )


@dc.dataclass
class Scenario:
    """Everything the station needs; see ``configs/station_test.yaml``.

    ``iiwa_positions`` is the arm's initial configuration; if ``tool_start`` (world, m) is set,
    the station replaces it with an inverse-kinematics solution near it that puts the tool tip
    there with the tool axis along the bunny's inward normal. ``camera_enabled`` false leaves the
    camera and cloud out (the fastest simulation).
    """

    simulation_duration: float = 5.0
    plant_config: MultibodyPlantConfig = dc.field(
        default_factory=lambda: MultibodyPlantConfig(
            time_step=0.001,
            discrete_contact_approximation="sap",
            contact_model="hydroelastic_with_fallback",
        )
    )
    iiwa_positions: list[float] = dc.field(default_factory=lambda: list(DEFAULT_IIWA_POSITIONS))
    tool_start: list[float] = dc.field(default_factory=list)
    bunny: BunnyPlacement = dc.field(default_factory=BunnyPlacement)
    #: A visual table top under the bunny (z = 0), seen by the camera; it has no collision.
    table: bool = True
    controller: AdmittanceGains = dc.field(default_factory=AdmittanceGains)
    control_period: float = 0.001
    #: Radius over which the mesh normals of the scripted operator are smoothed, m.
    normal_smoothing_radius: float = 0.015
    camera_enabled: bool = True
    #: Whether the camera renders the arm and the tool (they occlude the bunny, and the cloud
    #: drops their pixels). A rendered moving body costs every plant step a render-engine pose
    #: update, rendering or not; false makes the camera free between captures and its cloud free
    #: of occlusion shadows.
    camera_sees_robot: bool = True
    camera: CameraConfig = dc.field(default_factory=_default_camera)
    cloud: CloudAcquisitionConfig = dc.field(default_factory=CloudAcquisitionConfig)
    fields: list[FieldSource] = dc.field(default_factory=list)
    #: Paint the field specs' sphere and box regions onto the bunny's visual (see the module
    #: docstring); false leaves it one colour.
    paint_regions: bool = True
    operator: TimedSetpoints = dc.field(default_factory=TimedSetpoints)
    lcm_buses: typing.Mapping[str, DrakeLcmParams] = dc.field(
        default_factory=lambda: dict(default=DrakeLcmParams(lcm_url="memq://null"))
    )

    @classmethod
    def load(
        cls: "type[ScenarioT]", filename: str | Path | None = None, *, data: str | None = None
    ) -> "ScenarioT":
        """This kind of scenario from a YAML file and/or string (:func:`load_scenario`)."""
        return load_scenario(filename, data=data, schema=cls)

    def field_sources(self) -> list[FieldSource]:
        """Every field source of the scenario: ``fields`` and, in a scenario with a fixture,
        ``fixture_fields``' (in that order)."""
        fixture = getattr(self, "fixture_fields", None) or {}
        return [*self.fields, *fixture.values()]

    def painted_regions(self) -> list["PaintedRegion"]:
        """The regions the station paints on the bunny, world frame, in the sources' order (a
        face belongs to the first region that holds it); none without ``paint_regions``.

        Raises ValueError when a colour-segmented source's colour is also painted for another
        source's region (within twice its ``color_tol``): give the regions distinct ``color``s.
        """
        if not self.paint_regions:
            return []
        painted: list[PaintedRegion] = []
        owners: list[FieldSource] = []
        for source in self.field_sources():
            spec = source.geometry(self.bunny)
            for region, color in zip(spec.regions, region_colors(spec)):
                if isinstance(region.select, _PAINTABLE):
                    painted.append(PaintedRegion(region.name, region.select, color))
                    owners.append(source)
        chroma = chromaticity(np.array([p.color for p in painted], float).reshape(-1, 3))
        for i, (source, region) in enumerate(zip(owners, painted)):
            if source.segment != "color":
                continue
            near = np.linalg.norm(chroma - chroma[i], axis=1) <= 2 * source.color_tol
            clash = [p.name for j, p in enumerate(painted) if near[j] and owners[j] is not source]
            if clash:
                raise ValueError(
                    f"field {source.spec}: region '{region.name}' is found by colour, but "
                    f"{clash} of another field are painted a colour too close to it; give "
                    "them distinct colours"
                )
        return painted


@dc.dataclass(frozen=True)
class PaintedRegion:
    """A region painted on the bunny: its name, world-frame selector and colour (RGB 0–255)."""

    name: str
    select: SphereSelector | BoxSelector
    color: tuple[float, float, float]

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(M,) bool: which of the (M, 3) world points the region holds."""
        return self.select.mask(PointCloud(points))

    @property
    def rgba(self) -> tuple[float, float, float, float]:
        r, g, b = (float(c) / 255.0 for c in self.color)
        return (r, g, b, 1.0)


def region_colors(spec: FieldSpec) -> list[tuple[float, float, float]]:
    """The paint colour (RGB 0–255) of each region: its ``color``, else the palette's by order."""
    return [
        region.color
        if region.color is not None
        else tuple(float(c) for c in PAINT_PALETTE[i % len(PAINT_PALETTE)])
        for i, region in enumerate(spec.regions)
    ]  # type: ignore[misc]


def color_segmented(spec: FieldSpec, tol: float = 0.2) -> FieldSpec:
    """``spec`` with each region selected by the chromaticity of its paint colour within
    ``tol`` (:class:`ColorSelector` in ``chroma`` space) instead of by its geometry.

    Every region must be a sphere or box (those are painted), and each paint colour must lie
    more than ``2 tol`` in chromaticity from the others and from the bunny's own colour, so a
    point matches at most one; otherwise ValueError.
    """
    if not tol > 0:
        raise ValueError(f"color_tol must be positive, got {tol}")
    colors = region_colors(spec)
    for region in spec.regions:
        if not isinstance(region.select, _PAINTABLE):
            raise ValueError(
                f"region '{region.name}' is selected by {type(region.select).__name__}; only "
                "sphere and box regions are painted, so only they can be found by colour"
            )
    base = tuple(255.0 * c for c in BUNNY_COLOR[:3])
    chroma = chromaticity(np.array([base, *colors], float))
    distance = np.linalg.norm(chroma[:, None] - chroma[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    for i, region in enumerate(spec.regions, start=1):
        j = int(np.argmin(distance[i]))
        if distance[i, j] <= 2 * tol:
            other = "the bunny's own colour" if j == 0 else f"region '{spec.regions[j - 1].name}'"
            raise ValueError(
                f"region '{region.name}': its colour {list(colors[i - 1])} is within "
                f"{distance[i, j]:.2f} (chromaticity) of {other}; colour segmentation with "
                f"color_tol {tol:g} needs more than {2 * tol:g}"
            )
    regions = tuple(
        dc.replace(region, select=ColorSelector(color, tol, "chroma"), color=color)
        for region, color in zip(spec.regions, colors)
    )
    return dc.replace(spec, regions=regions)


ScenarioT = typing.TypeVar("ScenarioT", bound=Scenario)


def load_scenario(
    filename: str | Path | None = None,
    *,
    data: str | None = None,
    defaults: ScenarioT | None = None,
    schema: type[ScenarioT] | None = None,
) -> ScenarioT:
    """A scenario from a YAML file and/or a YAML string (applied after the file), over
    ``defaults`` (default: a new ``schema``, by default :class:`Scenario`; a teleoperation
    scenario is ``schema=TeleopScenario``). Relative paths of the file's field sources
    (``fields`` and ``fixture_fields``) are resolved against the file's folder."""
    if schema is None:
        schema = type(defaults) if defaults is not None else Scenario
    result = defaults if defaults is not None else schema()
    if filename is not None:
        result = yaml_load_typed(
            schema=schema, filename=str(filename), defaults=result, retain_map_defaults=True
        )
        base = Path(filename).resolve().parent
        for source in result.field_sources():
            if source.spec and not Path(source.spec).is_absolute():
                source.spec = str(base / source.spec)
    if data is not None:
        result = yaml_load_typed(
            schema=schema, data=data, defaults=result, retain_map_defaults=True
        )
    return result


# ----------------------------------------------------------------------------------------------
# Scan coordinates → world


@dc.dataclass(frozen=True)
class ScanToWorld:
    """p_W = scale · R p_scan + t: the raw scan's coordinates to the world, for one placement."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, float)
        return self.scale * points @ self.R.T + self.t


# The bunny's OBJ turns the scan z-up: (x, y, z) -> (x, -z, y) (diagrams.models.bunny_mesh).
_R_B_SCAN = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def scan_to_world(bunny: BunnyPlacement) -> ScanToWorld:
    """The transform from the raw scan's coordinates to the world for the bunny's placement,
    matching :func:`teleop_vf.diagrams.models.bunny_mesh` (turned z-up, scaled, centred in x
    and y on its bounding box, base on z = 0) placed at ``bunny.X_WB()``."""
    from teleop_vf.experiments.data import load_bunny_mesh

    vertices, faces = load_bunny_mesh()
    faces = faces[
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    ]
    used = vertices[np.unique(faces)]
    p_B = bunny.scale * used @ _R_B_SCAN.T
    low, high = p_B.min(axis=0), p_B.max(axis=0)
    offset = np.array([(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2]])
    X_WB = bunny.X_WB()
    R_WB = X_WB.rotation().matrix()
    return ScanToWorld(
        scale=float(bunny.scale), R=R_WB @ _R_B_SCAN, t=X_WB.translation() - R_WB @ offset
    )


def field_spec_in_world(spec: FieldSpec, transform: ScanToWorld) -> FieldSpec:
    """``spec`` with its geometry mapped through ``transform``: sphere centres and radii, boxes
    (the rotation must map axes to axes, as for yaws in multiples of 90°), the viewpoint and the
    voxel size, a crease selector's lengths (its tip radius, tolerance and margin: a scan
    spec's lengths are the scan's), the regions' directions (rotated) and an orientation spec's
    ``tilt_direction`` spec. Label, colour and index selectors are unchanged."""
    regions = []
    for region in spec.regions:
        select = region.select
        if isinstance(select, SphereSelector):
            select = SphereSelector(
                tuple(transform(select.center)), transform.scale * select.radius
            )
        elif isinstance(select, BoxSelector):
            R = transform.R
            if not np.allclose(np.abs(R).max(axis=1), 1.0, atol=1e-9):
                raise ValueError(
                    f"region '{region.name}': a box stays a box only for yaws in multiples of 90°"
                )
            corners = transform(np.array([select.min, select.max]))
            select = BoxSelector(tuple(corners.min(axis=0)), tuple(corners.max(axis=0)))
        elif isinstance(select, CreaseSelector):
            k = transform.scale
            select = CreaseSelector(
                k * select.tip_radius, k * select.tolerance, k * select.margin, k * select.clearance
            )
        direction = region.direction
        if direction is not None:
            direction = tuple(float(c) for c in transform.R @ np.asarray(direction, float))
        regions.append(dc.replace(region, select=select, direction=direction))
    cleaning = spec.cleaning
    if cleaning.voxel_size is not None:
        cleaning = dc.replace(cleaning, voxel_size=transform.scale * cleaning.voxel_size)
    viewpoint = None if spec.viewpoint is None else tuple(transform(spec.viewpoint))
    tilt_direction = spec.tilt_direction
    if tilt_direction is not None:
        tilt_direction = field_spec_in_world(tilt_direction, transform)
    return dc.replace(
        spec,
        regions=tuple(regions),
        cleaning=cleaning,
        viewpoint=viewpoint,
        tilt_direction=tilt_direction,
    )
