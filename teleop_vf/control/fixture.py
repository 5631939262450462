"""The virtual-fixture control law: from the operator's commanded tool velocity, the tool's contact
point and the fixture fields to a tangential velocity and a normal-force setpoint for the hybrid
force/motion controller (Bilaloglu, Löw, Calinon, "Diffusion-based Virtual Fixtures": a diffused
contact force or tangential speed per surface point, a guidance flow to the targets, obstacles the
tool must never enter).

:class:`FixtureField` is built once per camera cloud from the computed fields and answers one
contact point per control step (:meth:`FixtureField.sample`); :func:`filter_command` is a pure
function of the operator command, that sample and a :class:`FixtureConfig`.

"Inside an obstacle" means what it means everywhere in the package (``FieldQuery.at(x).region``,
the agents' obstacle entries): the nearest cloud point is an obstacle point, so the obstacle
territory is the union of the obstacle points' Voronoi cells. For the tool, that is the nearest
cloud point of its contact point on the scanned surface: the tool's position projected onto the
cloud's local surface (``FixtureSample.point``). The tool runs a few millimetres off a noisy
cloud, and where the cloud is sparse, the cells' borders are steep: a tool's own nearest point
would change with the force loop's motion along the normal, which no tangential wall can stop.
Two layers keep the tool out:

- the fixture proper keeps a smooth distance d to the obstacle's border points at least the
  margin, by the paper's kind of constraint on the velocity along its gradient; being smooth, it
  lets the tool slide along the border without catching on the corners of the cells;
- a hard backstop that cannot be crossed. The cell of obstacle point o lies in every half-space
  H(o, q) = {z : |z − o| ≤ |z − q|} of a non-obstacle point q, and from the contact point y,
  H(o, q) = {y + δ : δ·u ≥ b} with u = (o − q)/|o − q| and b = (|y − o|² − |y − q|²)/(2|o − q|).
  A sample carries the few nearest such half-spaces ("facets") and a radius within which no other
  obstacle cell lies: a step δ with δ·u < b for every facet and |δ| below that radius cannot end
  inside an obstacle, whatever the shape of its boundary.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal, get_args

import numba
import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from teleop_vf.arrays import freeze_fields, set_state_readonly
from teleop_vf.field.grid import UniformGrid
from teleop_vf.field.pipeline import FieldResult
from teleop_vf.field.query import (
    QUERY_NEIGHBORS,
    FieldQuery,
    grid_knn,
    interpolate_neighbors,
    query_grid,
)
from teleop_vf.field.regions import boundary_of, clear_of
from teleop_vf.field.tangent import tangent_basis

#: Non-obstacle points per obstacle point that the clearance compares it with.
CLEARANCE_FREE = 4
#: Facets (nearest obstacle half-spaces) per sample.
OBSTACLE_FACETS = 6
#: Tangent directions in which a sample measures how the surface ahead rises (at 360°/8 apart).
RISE_DIRECTIONS = 8
#: The rise (sine of the slope against the motion) from which the climb limit acts: 15°; below
#: it a noisy cloud's normals would slow motion on flat ground.
RISE_ONSET = math.sin(math.radians(15.0))

#: Why a command was limited or held (``FilteredCommand.reason``): "scan_edge" when the
#: nearest forbidden region limiting or escaping is the scan's edge (:data:`SCAN_EDGE`),
#: "off_scan" a hold of a tool farther than ``off_scan_distance`` from the scanned surface.
#: "climb" when the surface ahead rises against the motion and slows it (see :func:`filter_command`).
LIMIT_REASONS = (
    "free",
    "obstacle",
    "escape",
    "non_finite",
    "disabled",
    "scan_edge",
    "off_scan",
    "climb",
)

#: The name of the band along the scan's open boundary that the tool must stay out of (the
#: camera did not see beyond it): a forbidden region like the others, a wall at the scan's edge.
SCAN_EDGE = "scan_edge"

#: What a hold does (``FixtureConfig.on_hold``): stand still in contact, or lift off and stay.
OnHold = Literal["hold", "retreat"]
ON_HOLD: tuple[OnHold, ...] = get_args(OnHold)

#: Commands beyond this (m/s, per component) are scaled down to it before any arithmetic, so
#: that huge finite inputs cannot overflow; every later cap is far below.
_COMMAND_CEILING = 1.0e3


@dataclass(frozen=True)
class FixtureConfig:
    """Constants and switches of the control law.

    ``default_force`` (N) and ``default_speed`` (m/s) stand in where no force or speed field
    exists; ``default_speed`` is also the operator's full-scale speed (a command of that speed or
    more means "as fast as the fixture allows"). ``max_force`` and ``max_speed`` are hard caps.
    ``assist`` is the default guidance weight α ∈ [0, 1]. ``obstacle_margin`` (m, e.g. the tool
    tip's radius) is kept between the contact point and every obstacle; it must exceed one
    period's travel at ``max_speed``. ``escape_speed`` (m/s) is the outward speed inside an
    obstacle; within the margin a wall pushes the tool back out, at a speed rising from 0 at
    the margin, as the square of the depth, to ``escape_speed`` at the obstacle's border.
    Each switch acts only where its field exists.

    ``on_hold`` (:data:`ON_HOLD`) is what a hold does: "hold" stands still and keeps the force
    setpoint; "retreat" lifts the tool off along the surface normal at ``retreat_speed`` (m/s)
    until it has risen ``retreat_distance`` (m) since the hold began, and then stands still,
    pressing nothing (see :func:`filter_command`).

    ``off_scan_distance`` (m): a tool farther than that from the scanned surface holds (reason
    "off_scan"). ``backstop_margin`` (m): the hard backstop keeps at least this, and one period
    at ``max_speed``, from an obstacle cell — what the arm's own bounded motion and a new
    cloud's border noise may add to the commanded step. ``wall_deceleration`` (m/s²): toward
    an obstacle the command is never faster than a stop at this deceleration before the margin
    (or the backstop's) would allow, so the arm, whose tracking lags its command, arrives
    there slowly instead of being stopped dead at it; along a wall (not moving away from the
    nearest) it is no faster than that stop allows within the least room left, and at least
    ``wall_slide_speed`` (m/s), so that a ragged border turning into its path finds it slow.
    ``climb_speed`` (m/s): the fastest the tool may move into the surface ahead where it rises
    against the motion (a concave corner, the foot of a slope): the force loop absorbs a rise
    at that rate, where a tool sliding on at full speed would be driven into the slope in a few
    milliseconds.

    Stroke (a direction field): at weight a = α·clip(c / ``stroke_confidence``, 0, 1), with c
    the field's confidence, the command's part across the stroke direction is scaled by
    1 − a·``stroke_damping`` ∈ [0, 1] (see :func:`filter_command`). Orientation (an orientation
    field): the tool axis the controller tracks leans at most ``max_tilt_deg`` off −n and turns
    at most ``axis_rate_deg`` (degrees per second) relative to the surface
    (:mod:`teleop_vf.control.tool_axis`).
    """

    default_force: float = 10.0
    max_force: float = 30.0
    default_speed: float = 0.05
    max_speed: float = 0.1
    assist: float = 0.5
    obstacle_margin: float = 0.005
    escape_speed: float = 0.02
    control_period: float = 0.001
    force_regulation: bool = True
    speed_regulation: bool = True
    guidance: bool = True
    forbidden: bool = True
    on_hold: OnHold = "hold"
    retreat_distance: float = 0.03
    retreat_speed: float = 0.02
    off_scan_distance: float = 0.03
    backstop_margin: float = 0.0015
    wall_deceleration: float = 0.5
    stroke: bool = True
    stroke_damping: float = 0.95
    stroke_confidence: float = 0.5
    climb_speed: float = 0.01
    wall_slide_speed: float = 0.02
    orientation: bool = True
    axis_rate_deg: float = 60.0
    max_tilt_deg: float = 45.0

    def __post_init__(self) -> None:
        for name in (
            "default_force",
            "max_force",
            "default_speed",
            "max_speed",
            "assist",
            "obstacle_margin",
            "escape_speed",
            "control_period",
            "retreat_distance",
            "retreat_speed",
            "off_scan_distance",
            "backstop_margin",
            "wall_deceleration",
            "stroke_damping",
            "stroke_confidence",
            "climb_speed",
            "wall_slide_speed",
            "axis_rate_deg",
            "max_tilt_deg",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"FixtureConfig.{name} must be a finite number, got {v!r}")
        for name in (
            "max_force",
            "default_speed",
            "max_speed",
            "escape_speed",
            "control_period",
            "retreat_speed",
            "off_scan_distance",
            "wall_deceleration",
            "stroke_confidence",
            "climb_speed",
            "wall_slide_speed",
            "axis_rate_deg",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"FixtureConfig.{name} must be positive")
        if self.on_hold not in ON_HOLD:
            raise ValueError(
                f"FixtureConfig.on_hold must be one of {', '.join(ON_HOLD)}, got {self.on_hold!r}"
            )
        if self.backstop_margin < 0:
            raise ValueError("FixtureConfig.backstop_margin must not be negative")
        if self.retreat_distance < 0:
            raise ValueError("FixtureConfig.retreat_distance must not be negative")
        if self.retreat_speed > self.max_speed:
            raise ValueError("FixtureConfig.retreat_speed must not exceed max_speed")
        if not 0.0 <= self.default_force <= self.max_force:
            raise ValueError("FixtureConfig.default_force must be in [0, max_force]")
        if not 0.0 <= self.assist <= 1.0:
            raise ValueError("FixtureConfig.assist must be in [0, 1]")
        if not 0.0 <= self.stroke_damping <= 1.0:
            raise ValueError("FixtureConfig.stroke_damping must be in [0, 1]")
        if self.stroke_confidence > 1.0:
            raise ValueError("FixtureConfig.stroke_confidence must be in (0, 1]")
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise ValueError("FixtureConfig.max_tilt_deg must be in (0, 90)")
        if self.escape_speed > self.max_speed:
            raise ValueError("FixtureConfig.escape_speed must not exceed max_speed")
        if self.obstacle_margin <= self.max_speed * self.control_period:
            raise ValueError(
                "FixtureConfig.obstacle_margin must exceed one control period at max_speed "
                f"({self.max_speed * self.control_period:.3g} m)"
            )


@dataclass(frozen=True)
class FixtureSample:
    """The fixture at one contact point.

    ``point`` is the contact point projected onto the local surface, ``normal`` its unit normal,
    ``index`` its nearest cloud point and ``region`` that point's region name ("free" for Ω0).
    ``force`` (N) and ``speed`` (m/s) are the diffused setpoints, None without that field.
    ``flow`` is the unit tangent guidance direction (zero inside targets, where no target is
    reachable and without a guidance field; ``guided`` tells the last case apart).

    Obstacles: ``obstacle_distance`` is the smooth distance to the nearest obstacle's border
    (m; 0 inside, inf without obstacles; see :meth:`FixtureField.sample`) and
    ``obstacle_direction`` the unit tangent along which it shrinks fastest (toward the obstacle;
    outward inside one; zero without obstacles). The hard backstop: ``obstacle_facets`` holds
    rows (b, u) of the nearest obstacle half-spaces {y + δ : δ·u ≥ b} (see the module
    docstring), nearest first, and no other obstacle cell lies within ``obstacle_free_radius``
    of the point (0 inside an obstacle, inf without obstacles). ``obstacle_region`` names the
    obstacle region nearest to the point (the one it is in, inside one; "" without obstacles).

    Stroke: ``direction`` is the direction field's unit tangent at the point (a line: its sign
    carries no meaning for the law) and ``direction_confidence`` its confidence in [0, 1]; both
    zero without a direction field. Orientation: ``tool_axis`` is the orientation field's unit
    tool axis, ``tilt`` (degrees) off −n toward the unit tangent ``tilt_direction``; the axis is
    zero without an orientation field.

    Ahead: ``surface_rise`` holds rows (s, e) for :data:`RISE_DIRECTIONS` unit tangents e: s
    is how steeply the surface rises against a motion along e within the field's
    ``lookahead`` (the largest max(0, −m·e) over the normals m there; the sine of the slope);
    empty without a field behind the sample.
    """

    index: int
    point: np.ndarray
    normal: np.ndarray
    region: str
    force: float | None
    speed: float | None
    flow: np.ndarray
    guided: bool
    in_obstacle: bool
    obstacle_distance: float
    obstacle_direction: np.ndarray
    obstacle_facets: np.ndarray  # (k, 4): b, u
    obstacle_free_radius: float
    obstacle_region: str = ""
    direction: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction_confidence: float = 0.0
    tool_axis: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tilt: float = 0.0
    tilt_direction: np.ndarray = field(default_factory=lambda: np.zeros(3))
    surface_rise: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def __post_init__(self) -> None:
        freeze_fields(self)


@dataclass(frozen=True)
class FilteredCommand:
    """The command for the hybrid force/motion controller at the contact point.

    ``velocity`` (m/s, world frame) is tangent to the surface, ``force_setpoint`` (N) acts along
    the normal, ``speed_setpoint`` (m/s) is the speed the fixture allowed, ``assist`` the guidance
    weight applied, ``guidance`` the unit guidance direction used (zero if none). ``hold`` means
    stand still; ``reason`` is one of :data:`LIMIT_REASONS`.

    ``retreat`` marks a hold that lifts off (``on_hold: retreat``): then ``velocity`` points
    along the outward normal (or is zero once the lift is done), ``force_setpoint`` is 0 and
    the controller must not press (it is told so by a negative setpoint), and ``lift`` (m) is
    how far the retreat has lifted the tool since the hold began, this step included.

    ``stroke`` is the stroke weight applied (0 without a direction field, in a hold or with the
    switch off) and ``direction`` the unit stroke direction used (zero if none).
    """

    velocity: np.ndarray
    force_setpoint: float
    speed_setpoint: float
    assist: float
    region: str
    hold: bool
    reason: str
    guidance: np.ndarray
    retreat: bool = False
    lift: float = 0.0
    stroke: float = 0.0
    direction: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        freeze_fields(self)


@numba.njit(cache=True)
def _dot(a, b):  # pragma: no cover
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True)
def _tangent_unit(v, n):  # pragma: no cover
    """The unit direction of v's component tangent to the unit normal n (zero if there is none,
    relative to |v|)."""
    vn = _dot(v, n)
    t = np.empty(3)
    for a in range(3):
        t[a] = v[a] - vn * n[a]
    tt = np.sqrt(_dot(t, t))
    if not tt > 1e-9 * max(1.0, np.sqrt(_dot(v, v))):
        return np.zeros(3)
    return t / tt


@dataclass(frozen=True)
class ForbiddenBand:
    """A forbidden band as one cloud's fixture walls it off: per point of that cloud, its
    distance (m) to the band's source (the scan's open boundary, a crease's points; inf beyond
    ``cap``) after the approach limit of :func:`approach_limited`; the points within ``width``
    form the band. Handed to the next cloud's :func:`approach_limited` as its ``previous``."""

    points: np.ndarray  # (N, 3)
    distance: np.ndarray  # (N,) m, inf beyond cap
    width: float
    cap: float

    def __post_init__(self) -> None:
        freeze_fields(self)

    def __setstate__(self, state: dict) -> None:
        set_state_readonly(self, state)

    @property
    def band(self) -> np.ndarray:
        """The points within ``width`` of the source (bool, N)."""
        return self.distance <= self.width


def approach_limited(
    points: np.ndarray,
    source: np.ndarray,
    width: float,
    *,
    previous: ForbiddenBand | None = None,
    step: float = 0.0,
    around: np.ndarray | None = None,
    radius: float = math.inf,
) -> ForbiddenBand:
    """The band of ``width`` (m, ≥ 0) around the ``source`` points (bool, one per point of
    ``points``), moving at most ``step`` (m) per cloud; with ``around`` (a point, e.g. the
    tool's) only within ``radius`` (m) of it, the band elsewhere being the cloud's own.

    A band found afresh in each noisy cloud jumps by millimetres from one to the next, and at
    grazing views a piece of it comes and goes; a jump onto a tool standing at its wall puts
    the tool inside at once. With ``previous`` (the last cloud's band) and ``step`` > 0, the
    source comes at most ``step`` nearer to any place per cloud and goes at most ``step``
    farther: a point's distance is its own clipped to its nearest previous point's ± ``step``,
    distances beyond ``cap`` = ``width + 4 step`` counting as that, so that a new piece reaches
    its full band within four clouds and a vanished one leaves it within four. A tool let into
    a band that vanished for one cloud would find it back under it with the next. Where no
    tool is, a band that grows at once costs nothing, and one that grows slowly lets a tool
    come there before it."""
    if not (math.isfinite(width) and width >= 0):
        raise ValueError(f"a band's width must not be negative, got {width}")
    if not (math.isfinite(step) and step >= 0):
        raise ValueError(f"a band's step must not be negative, got {step}")
    source = np.flatnonzero(np.asarray(source, dtype=bool))
    cap = width + 4.0 * step
    distance = np.full(len(points), np.inf)
    if len(source):
        distance, _ = cKDTree(points[source]).query(points, distance_upper_bound=cap, workers=-1)
        distance[source] = 0.0  # (the bound is strict: with cap 0 the source itself is beyond)
    if previous is not None and step > 0 and len(previous.points):
        _, j = cKDTree(previous.points).query(points, workers=-1)
        before = np.minimum(previous.distance[j], cap)
        limited = np.clip(np.minimum(distance, cap), before - step, before + step)
        limited[limited >= cap] = np.inf
        if around is None:
            distance = limited
        else:
            near = np.linalg.norm(points - np.asarray(around, dtype=float), axis=1) <= radius
            distance = np.where(near, limited, distance)
    return ForbiddenBand(points=points, distance=distance, width=float(width), cap=float(cap))


def scan_edge(
    surface,
    width: float,
    *,
    previous: ForbiddenBand | None = None,
    step: float = 0.0,
    min_extent: float | None = None,
) -> ForbiddenBand:
    """The band of ``width`` (m) along the open boundary ``surface.edge`` of ``surface`` (a
    :class:`teleop_vf.field.surface.Surface`): what the camera did not see beyond, moving at
    most ``step`` per cloud after ``previous`` (:func:`approach_limited`).

    Pieces. Only the boundary's pieces at least ``min_extent`` (m; default ``2 * width``, the
    tip's diameter when ``width`` is its radius) across count: a piece is a connected set of
    boundary points on the surface's neighbour graph, its extent the largest side of its
    bounding box. Smaller pieces are a few missing pixels or noise in one cloud: a tip wider
    than them rests on their rim, and they come and go from cloud to cloud."""
    if not (math.isfinite(width) and width > 0):
        raise ValueError(f"the scan edge's width must be positive, got {width}")
    points = surface.points
    on_edge = np.flatnonzero(np.asarray(surface.edge.mask, dtype=bool))
    min_extent = 2.0 * width if min_extent is None else float(min_extent)
    if len(on_edge) and min_extent > 0:
        graph = surface.operator.weights[on_edge][:, on_edge]
        count, piece = connected_components(graph, directed=False)
        low = np.full((count, 3), np.inf)
        high = np.full((count, 3), -np.inf)
        np.minimum.at(low, piece, points[on_edge])
        np.maximum.at(high, piece, points[on_edge])
        on_edge = on_edge[(high - low).max(axis=1)[piece] >= min_extent]
    source = np.zeros(len(points), dtype=bool)
    source[on_edge] = True
    return approach_limited(points, source, width, previous=previous, step=step)


def _carried(result: FieldResult) -> np.ndarray | None:
    """The unit tangents a result carries to the fixture: a direction field's direction, an
    orientation field's tilt direction, a guidance flow (None for a behaviour field)."""
    if result.orientation is not None:
        return np.asarray(result.orientation.tilt_direction)
    return None if result.flow is None else np.asarray(result.flow)


def _on_points(
    result: FieldResult, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A result's values, regions and carried tangents (:func:`_carried`) at given points: its
    own arrays when they are its cloud, else interpolated by its query (a field computed on
    another cleaning of the same view; the tangents renormalised)."""
    own = result.surface.points
    flow = _carried(result)
    if own.shape == points.shape and np.array_equal(own, points):
        return np.asarray(result.value), np.asarray(result.segmentation.region), flow
    s = result.surface
    query = FieldQuery(
        s.points, s.normals, result.segmentation.region, result.value, result.gradient,
        s.spacing, flow,
    )  # fmt: skip
    q = query.many(points)
    return q["value"], q["region"], None if flow is None else q["flow"]


#: The roles whose field's cloud carries a :class:`FixtureField`, first present first.
BASE_ORDER = ("guidance", "force", "speed", "direction", "orientation")
#: The field each role's result must carry (the attribute of a FieldResult).
_RESULT_KIND = {
    "guidance": "guidance",
    "force": "behaviour",
    "speed": "behaviour",
    "direction": "direction",
    "orientation": "orientation",
}

_NO_FACETS = np.zeros((0, 4))
_NO_FACETS.setflags(write=False)
#: The largest tilt (degrees) a sample reports: an orientation field's tilts are below 90°.
_TILT_CEILING = 89.0


@dataclass(frozen=True)
class FixtureField:
    """The fixture fields of one cloud, ready for per-step lookups.

    Every field is carried on one *base* cloud (the guidance field's, else the force field's,
    the speed field's, the direction field's, the orientation field's; a field computed on
    another cloud is interpolated onto it): ``query`` answers the geometry, the force (its
    ``value``) and the guidance flow; ``speed_query`` the speed; ``direction_query`` the stroke
    direction (its ``flow``) and confidence (its ``value``); ``orientation_query`` the tilt
    direction (its ``flow``) and the tilt in degrees (its ``value``). The queries' region codes
    index ``region_names`` (0 "free", then the regions of the guidance, force, speed, direction
    and orientation specs; a point takes the first that holds it). For the obstacles
    (see :meth:`sample`): their border points ∂Ω_obstacle (on the surface's neighbour graph, and
    each non-obstacle point's nearest obstacle point); for the backstop, the obstacle points, each one's nearest non-obstacle points and,
    per cloud point, the distance to the nearest obstacle point and the unit tangent toward it
    (inside obstacles: toward the nearest non-obstacle point); per cloud point the region code of
    the nearest obstacle point (``obstacle_region``) and how deep the point lies in the obstacle
    territory (``obstacle_depth``: its distance to the nearest non-obstacle point less half a
    spacing, 0 outside), which an independent monitor compares with its tolerance.
    """

    query: FieldQuery
    speed_query: FieldQuery | None
    direction_query: FieldQuery | None
    orientation_query: FieldQuery | None
    region_names: tuple[str, ...]
    has_force: bool
    has_guidance: bool
    obstacle: np.ndarray  # (N,) bool
    obstacle_points: np.ndarray  # (No, 3)
    obstacle_border: np.ndarray  # (Nb, 3)
    #: Per border point, half its distance to the nearest non-obstacle point: where its cell
    #: meets the free ones (about half a spacing on an even cloud, more where it is sparse).
    obstacle_border_offset: np.ndarray  # (Nb,) m
    obstacle_free_points: np.ndarray  # (No, CLEARANCE_FREE, 3)
    obstacle_gap: np.ndarray  # (N,)
    obstacle_toward: np.ndarray  # (N, 3)
    obstacle_region: np.ndarray  # (N,) region code
    obstacle_depth: np.ndarray  # (N,) m
    reach: float
    #: The obstacle points' uniform grid (:func:`teleop_vf.field.query.query_grid`); the obstacle
    #: points and their free points are stored in its cell order.
    obstacle_grid: UniformGrid
    #: The forbidden regions given as :class:`ForbiddenBand` (name, band), for the next
    #: cloud's approach limit.
    bands: tuple[tuple[str, ForbiddenBand], ...] = ()
    #: How far ahead (m) a sample looks for the surface rising (``FixtureSample.surface_rise``):
    #: about the tool tip's radius, within which a rising surface meets the tip.
    lookahead: float = 0.008

    def __post_init__(self) -> None:
        freeze_fields(self)

    def __getstate__(self) -> dict:
        state = dict(vars(self))
        state.pop("sample_arrays", None)  # (a cache: rebuilt from the read-only arrays)
        return state

    def __setstate__(self, state: dict) -> None:  # (sent from the field worker: read-only again)
        set_state_readonly(self, state)

    @classmethod
    def from_results(
        cls,
        *,
        force: FieldResult | None = None,
        speed: FieldResult | None = None,
        guidance: FieldResult | None = None,
        direction: FieldResult | None = None,
        orientation: FieldResult | None = None,
        reach: float = 0.02,
        forbidden: Mapping[str, np.ndarray | ForbiddenBand] | None = None,
        forbidden_clearance: Mapping[str, float] | None = None,
        lookahead: float = 0.008,
    ) -> FixtureField:
        """Bundle computed fields (each optional, at least one): ``force`` and ``speed`` with a
        behaviour field (N, m/s), ``guidance`` with a guidance field, ``direction`` with a
        direction field (the stroke), ``orientation`` with an orientation field. Facets are
        computed for contact points whose clearance may be below ``reach`` (m); farther away a sample
        carries one looser facet.

        ``forbidden`` maps region names to masks (bool, one per point of the base cloud) of
        obstacle points beyond the guidance field's, e.g. the creases a tool tip cannot follow
        (:class:`CreaseSelector`) or the band along the scan's edge (:data:`SCAN_EDGE`): the
        points of each mask not in another region, nor within its ``forbidden_clearance`` (m,
        by name; 0 if not given) of one of the specs' regions, form a region of that name, and
        the obstacle constraints keep the tool out of it like any obstacle. A mask given as a
        :class:`ForbiddenBand` (its ``band``) is kept with the field (``bands``), for the
        next cloud's approach limit.
        ``lookahead`` (m): how far ahead a sample measures the surface's rise."""
        # Guidance first: its regions get the lowest codes (the order of ``names`` below).
        given = dict(
            guidance=guidance,
            force=force,
            speed=speed,
            direction=direction,
            orientation=orientation,
        )
        for name, r in given.items():
            kind = _RESULT_KIND[name]
            if r is not None and getattr(r, kind) is None:
                raise ValueError(f"the {name} result has no {kind} field")
        if not (math.isfinite(reach) and reach > 0):
            raise ValueError("reach must be positive")
        if not (math.isfinite(lookahead) and lookahead > 0):
            raise ValueError("lookahead must be positive")
        base = next((given[r] for r in BASE_ORDER if given[r] is not None), None)
        if base is None:
            raise ValueError("a fixture needs at least one field")
        points, normals, h = base.surface.points, base.surface.normals, base.surface.spacing
        n = len(points)

        names: list[str] = ["free"]
        code = np.zeros(n, dtype=np.int64)
        values: dict[str, np.ndarray] = {}
        tangents: dict[str, np.ndarray | None] = {}
        for key, r in given.items():
            if r is not None:
                values[key], region, tangents[key] = _on_points(r, points)
                take = (code == 0) & (region > 0)
                code[take] = region[take] + len(names) - 1
                names.extend(r.segmentation.names)
        obstacle = np.zeros(n, dtype=bool)
        if guidance is not None:
            obstacle = np.asarray(guidance.guidance.obstacle, dtype=bool).copy()
        forbidden = dict(forbidden or {})
        clearance = dict(forbidden_clearance or {})
        regions = code > 0  # the specs' regions, which forbidden masks keep clear of
        bands = tuple((k, m) for k, m in forbidden.items() if isinstance(m, ForbiddenBand))
        for name, mask in forbidden.items():
            extra = np.asarray(mask.band if isinstance(mask, ForbiddenBand) else mask, dtype=bool)
            if extra.shape != (n,):
                raise ValueError(f"forbidden {name!r} must be one bool per point ({n})")
            if name in names:
                raise ValueError(f"the forbidden region {name!r} is already a region")
            extra = clear_of(points, extra & (code == 0), regions, clearance.get(name, 0.0))
            if extra.any():
                code[extra] = len(names)
                names.append(name)
                obstacle |= extra
        zeros3 = np.zeros((n, 3))
        flow = None if guidance is None else guidance.flow
        query = FieldQuery(points, normals, code, values.get("force", np.zeros(n)), zeros3, h, flow)
        speed_query = direction_query = orientation_query = None
        if speed is not None:
            speed_query = FieldQuery(points, normals, code, values["speed"], zeros3, h)
        if direction is not None:
            confidence = np.clip(values["direction"], 0.0, 1.0)
            direction_query = FieldQuery(
                points, normals, code, confidence, zeros3, h, tangents["direction"]
            )
        if orientation is not None:
            orientation_query = FieldQuery(
                points, normals, code, values["orientation"], zeros3, h, tangents["orientation"]
            )

        inside, outside = np.flatnonzero(obstacle), np.flatnonzero(~obstacle)
        border = inside
        if forbidden:
            rim = boundary_of(obstacle.astype(np.int64), 1, base.surface.operator.weights)
            if (obstacle & rim).any():
                border = np.flatnonzero(obstacle & rim)
        elif guidance is not None and (obstacle & guidance.boundary).any():
            border = np.flatnonzero(obstacle & guidance.boundary)
        gap, toward = np.full(n, np.inf), np.zeros((n, 3))
        free_of = np.zeros((0, CLEARANCE_FREE), dtype=np.int64)
        nearest_region, depth = np.zeros(n, np.int64), np.zeros(n)
        half = np.full(n, 0.5 * h)  # (without non-obstacle points: half a spacing)
        if len(inside) and len(outside):
            k = min(CLEARANCE_FREE, len(outside))
            dist, j = cKDTree(points[outside]).query(points[inside], k=k, workers=-1)
            dist = np.asarray(dist).reshape(len(inside), k)[:, 0]
            depth[inside] = np.maximum(dist - 0.5 * h, 0.0)
            half[inside] = 0.5 * dist
            free_of = outside[np.asarray(j).reshape(len(inside), k)]
            free_of = np.concatenate([free_of, free_of[:, -1:].repeat(CLEARANCE_FREE - k, 1)], 1)
            gap, j = cKDTree(points[inside]).query(points, workers=-1)
            gap[inside] = 0.0
            if len(border) < len(inside):
                # The rim on the neighbour graph, and every free point's nearest obstacle point
                # (where the cloud is sparse, at a grazing view, the graph misses some).
                border = np.union1d(border, inside[j[outside]])
            nearest_region = code[inside[j]]
            ahead = points[inside[j]]
            ahead[inside] = points[free_of[:, 0]]
            d = ahead - points
            d -= np.einsum("nc,nc->n", d, normals)[:, None] * normals
            norm = np.linalg.norm(d, axis=1, keepdims=True)
            toward = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
        # Cells of at least 8 spacings: the facet search reaches about twice the 7th facet's
        # offset, a few cm, so coarser cells visit fewer empty ones and finer ones more.
        # (Without obstacles the grid is never searched: one point stands in for them.)
        grid = query_grid(points[inside] if len(inside) else points[:1], 4.0 * h)
        by_cell = grid.order if len(inside) else np.zeros(0, np.int64)
        return cls(
            query=query,
            speed_query=speed_query,
            direction_query=direction_query,
            orientation_query=orientation_query,
            region_names=tuple(names),
            has_force=force is not None,
            has_guidance=guidance is not None,
            obstacle=obstacle,
            obstacle_points=points[inside][by_cell],
            obstacle_border=points[border],
            obstacle_border_offset=half[border],
            obstacle_free_points=points[free_of][by_cell],
            obstacle_gap=gap,
            obstacle_toward=toward,
            obstacle_region=nearest_region,
            obstacle_depth=depth,
            reach=float(reach),
            obstacle_grid=grid,
            bands=bands,
            lookahead=float(lookahead),
        )

    @property
    def points(self) -> np.ndarray:
        return self.query.points

    def locate(self, x: np.ndarray) -> tuple[int, np.ndarray]:
        """The contact point of a tool at x (finite): the nearest cloud point of x projected
        onto the local surface, and that projection (:meth:`sample`'s ``index`` and ``point``,
        without the rest of a sample)."""
        _, _, _, i, contact = self._contact(x)
        return i, contact[0:3]

    def _contact(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
        """x (a float64 copy), its nearest cloud points and their squared distances, the
        nearest cloud point of its projection (the contact point's cell, the module docstring)
        and the query there (:func:`_contact_kernel`'s ``out``, read-only); the kd-tree answers
        what lies beyond the grid's reach."""
        x = np.array(x, dtype=np.float64).reshape(3)  # a copy: one type for the kernels
        if not np.isfinite(x).all():
            raise ValueError("query point must be finite")
        q = self.query
        out = np.empty(16)
        idx, d2 = np.full(QUERY_NEIGHBORS, -1, np.int64), np.empty(QUERY_NEIGHBORS)
        near = -1
        while True:
            i = _contact_kernel(x, idx, d2, near, *self.sample_arrays[:_CONTACT_ARRAYS], out)
            if i >= 0:
                out.setflags(write=False)
                return x, idx, d2, i, out
            if i == _NEIGHBORS_FAR:
                idx, d2 = q.neighbors(x)
            else:
                near = q.nearest_index(out[0:3])

    def forbids(self, x: np.ndarray) -> bool:
        """Whether a tool at x is inside a forbidden region: the nearest cloud point of its
        contact point (x projected onto the local surface, as in :meth:`sample`) is an obstacle
        point (x finite)."""
        return bool(self.obstacle[self.locate(x)[0]])

    def sample(self, x: np.ndarray) -> FixtureSample:
        """The fixture at contact point x (one per control step; x finite).

        Smooth distance: d = −τ log Σ_b exp(−(|y − b| − s_b)/τ) over the obstacle border points
        b, with τ = h/4 and s_b half the distance from b to its nearest non-obstacle point
        (``obstacle_border_offset``): a soft minimum (smooth, and within τ·log of the number of
        nearest points below the minimum) of the distances to where b's cell meets the free
        ones, which lies about halfway between neighbours: half a spacing on an even cloud,
        farther where it is sparse (a grazing view), where a fixed half spacing let a tool held
        a margin away stand in b's cell. Its direction is the softmax-weighted mean of the unit
        vectors toward the border points.

        Facets: for each obstacle point o, the tightest half-space H(o, q) over q among o's
        nearest non-obstacle points and p, the contact point's nearest cloud point; the
        :data:`OBSTACLE_FACETS` nearest of them, and the next one's distance as the free
        radius. An o with (|y − o| − |y − p|)/2 beyond that cannot be nearer (take q = p). Far
        from every obstacle, when (g − 2|y − p|)/2 ≥ ``reach`` with g the distance from p to the
        nearest obstacle point, that value is the only facet and the free radius (every obstacle
        cell is at least that far).

        Direction and tool axis: the direction field's interpolated unit direction made tangent
        to n, and its confidence; the orientation field's tilt θ (degrees, in [0, 90)) toward
        its interpolated tilt direction t made tangent to n, and the axis −cos θ n + sin θ t
        (upright, θ = 0, where t vanishes).

        Rise: along each of :data:`RISE_DIRECTIONS` unit tangents e of n, at ``lookahead``/2
        and ``lookahead`` from y, the normals m of the 4 nearest cloud points there (not
        interpolated: a blend would flatten the fold it looks for); s = max(0, −m·e), the
        largest of them. The normals must face the tool's side, as a camera cloud's do
        (oriented toward its viewpoint).
        """
        x, idx, d2, near, _ = self._contact(x)
        q = self.query
        k = 1 + min(OBSTACLE_FACETS, len(self.obstacle_points))
        out = np.empty(_SAMPLE_SIZE)
        facets = np.empty((k, 4))
        rise = np.empty((RISE_DIRECTIONS, 4))
        _sample_kernel(x, idx, d2, near, *self.sample_arrays, out, facets, rise)
        out.setflags(write=False)
        facets.setflags(write=False)
        rise.setflags(write=False)
        i = int(out[_INDEX])
        n_facets = int(out[_FACET_COUNT])
        obstacles = len(self.obstacle_points) > 0
        return FixtureSample(
            index=i,
            point=out[_Y],
            normal=out[_NORMAL],
            region=self.region_names[q.region[i]],
            force=float(out[_FORCE]) if self.has_force else None,
            speed=None if self.speed_query is None else float(out[_SPEED]),
            flow=out[_FLOW],
            guided=self.has_guidance,
            in_obstacle=bool(out[_INSIDE]),
            obstacle_distance=float(out[_DISTANCE]),
            obstacle_direction=out[_DIRECTION],
            obstacle_facets=facets[:n_facets] if n_facets else _NO_FACETS,
            obstacle_free_radius=float(out[_RADIUS]),
            obstacle_region=self.region_names[self.obstacle_region[i]] if obstacles else "",
            direction=out[_STROKE],
            direction_confidence=float(out[_CONFIDENCE]),
            tool_axis=out[_AXIS],
            tilt=float(out[_TILT]),
            tilt_direction=out[_LEAN],
            surface_rise=rise,
        )

    @functools.cached_property
    def sample_arrays(self) -> tuple:
        """The arguments of the compiled sample that the field holds, in its order (built once:
        :class:`teleop_vf.control.fixture_step.FixtureStep` passes them on)."""
        q, g, og = self.query, self.query.grid, self.obstacle_grid

        def value_and_flow(query: FieldQuery | None) -> tuple[np.ndarray, np.ndarray]:
            return (_EMPTY, _EMPTY3) if query is None else (query.value, query.flow)

        return (
            q.points, q.normals, q.value, q.gradient, q.flow, q.spacing,
            g.origin, g.cell, g.dims, g.order, g.start,
            (_EMPTY if self.speed_query is None else self.speed_query.value),
            *value_and_flow(self.direction_query),
            *value_and_flow(self.orientation_query),
            self.obstacle, self.obstacle_points, self.obstacle_border, self.obstacle_border_offset,
            self.obstacle_free_points,
            self.obstacle_gap, self.obstacle_toward,
            og.origin, og.cell, og.dims, og.start,
            self.reach, self.lookahead,
        )  # fmt: skip


# The entries of _sample_kernel's ``out``.
_Y, _NORMAL, _FORCE, _FLOW, _SPEED = slice(0, 3), slice(3, 6), 6, slice(7, 10), 10
_STROKE, _CONFIDENCE, _AXIS, _TILT, _LEAN = slice(11, 14), 14, slice(15, 18), 18, slice(19, 22)
_DISTANCE, _DIRECTION, _RADIUS, _INDEX, _FACET_COUNT, _INSIDE = 22, slice(23, 26), 26, 27, 28, 29
_SAMPLE_SIZE = 30
# The return codes of _sample_kernel (and, negative, _contact_kernel's): done; x's nearest
# points lie beyond the grid's reach; the contact point's nearest does.
_SAMPLED, _NEIGHBORS_FAR, _NEAREST_FAR = 0, -1, -2
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)
_EMPTY3 = np.zeros((0, 3))
_EMPTY3.setflags(write=False)


#: The leading entries of ``FixtureField.sample_arrays`` that :func:`_contact_kernel` reads, and
#: the position of the obstacle points among them.
_CONTACT_ARRAYS, _OBSTACLE_POINTS = 11, 17


@numba.njit(cache=True)
def _contact_kernel(
    x, idx, d2, near, points, normals, value, gradient, flow, spacing, origin, cell, dims, order,
    start, out,
):  # fmt: skip  # pragma: no cover
    """The query at x into ``out`` (:func:`teleop_vf.field.query.interpolate_neighbors`' 16
    entries: the contact point, its normal, …) and the index of the contact point's nearest
    cloud point, which it returns.

    ``idx``/``d2``: x's nearest cloud points, searched on the grid when ``idx[0]`` < 0 (returns
    _NEIGHBORS_FAR when they may lie beyond it: the caller asks the kd-tree and calls again);
    ``near``: the contact point's nearest cloud point, searched likewise when negative
    (_NEAREST_FAR, the contact point in ``out[0:3]``)."""
    k = len(idx)
    if idx[0] < 0 and not grid_knn(x, points, origin, cell, dims, order, start, k, idx, d2):
        return _NEIGHBORS_FAR
    interpolate_neighbors(x, idx, d2, points, normals, value, gradient, flow, spacing, out)
    if near < 0:
        nidx, nd2 = np.empty(k, np.int64), np.empty(k)
        if not grid_knn(out[0:3].copy(), points, origin, cell, dims, order, start, k, nidx, nd2):
            return _NEAREST_FAR
        near = nidx[0]
    return near


@numba.njit(cache=True)
def _sample_kernel(
    x, idx, d2, near,
    points, normals, value, gradient, flow, spacing,
    origin, cell, dims, order, start,
    speed_value, direction_value, direction_flow, orientation_value, orientation_flow,
    obstacle, obstacle_points, obstacle_border, obstacle_border_offset, obstacle_free_points,
    obstacle_gap, obstacle_toward, obstacle_origin, obstacle_cell, obstacle_dims, obstacle_start,
    reach, lookahead,
    out, facets, rise,
):  # fmt: skip  # pragma: no cover
    """:meth:`FixtureField.sample` at x in one call, into ``out`` (the entries ``_Y`` …),
    ``facets`` (1 + the facets asked for, 4) and ``rise`` (RISE_DIRECTIONS, 4).

    ``idx``, ``d2`` and ``near`` as :func:`_contact_kernel` takes them; returns its negative
    codes (the contact point in ``out[_Y]``), else _SAMPLED. The other fields' queries share
    the field's points, so x's neighbours serve them all."""
    buf = np.empty(16)
    near = _contact_kernel(
        x, idx, d2, near, points, normals, value, gradient, flow, spacing, origin, cell, dims,
        order, start, buf,
    )  # fmt: skip
    y, n = buf[0:3].copy(), buf[3:6].copy()
    out[0:3] = y
    if near < 0:
        return near
    i = near
    out[3:6] = n
    out[6] = buf[6]
    guide = _tangent_unit(buf[10:13].copy(), n)
    out[7:10] = guide
    out[10:30] = 0.0
    out[10] = np.nan
    if len(speed_value):
        interpolate_neighbors(
            x, idx, d2, points, normals, speed_value, gradient, flow, spacing, buf
        )
        out[10] = buf[6]
    if len(direction_value):
        interpolate_neighbors(
            x, idx, d2, points, normals, direction_value, gradient, direction_flow, spacing, buf
        )
        stroke = _tangent_unit(buf[10:13].copy(), n)
        if stroke[0] != 0.0 or stroke[1] != 0.0 or stroke[2] != 0.0:
            out[11:14] = stroke
            out[14] = min(max(buf[6], 0.0), 1.0)
    if len(orientation_value):
        interpolate_neighbors(
            x, idx, d2, points, normals, orientation_value, gradient, orientation_flow, spacing,
            buf,
        )  # fmt: skip
        lean = _tangent_unit(buf[10:13].copy(), n)
        tilt = 0.0
        if lean[0] != 0.0 or lean[1] != 0.0 or lean[2] != 0.0:
            tilt = min(max(buf[6], 0.0), _TILT_CEILING)
        theta = np.radians(tilt)
        for a in range(3):
            out[15 + a] = np.sin(theta) * lean[a] - np.cos(theta) * n[a]
            out[19 + a] = lean[a]
        out[18] = tilt
    out[27] = i
    inside = obstacle[i]
    out[29] = 1.0 if inside else 0.0
    if len(obstacle_points) == 0:
        out[22], out[26] = np.inf, np.inf
    elif inside:
        if guide[0] != 0.0 or guide[1] != 0.0 or guide[2] != 0.0:
            out[23:26] = guide
        else:
            out[23:26] = _tangent_unit(obstacle_toward[i].copy(), n)
    else:
        p = points[i]
        coarse = 0.5 * obstacle_gap[i] - np.sqrt(_dot(y - p, y - p))
        if coarse >= reach:
            facets[0, 0] = coarse
            facets[0, 1:] = obstacle_toward[i]
            out[26], out[28] = coarse, 1.0
        else:
            _facet_kernel(
                y, p, obstacle_points, obstacle_free_points, obstacle_origin, obstacle_cell,
                obstacle_dims, obstacle_start, facets,
            )  # fmt: skip
            for r in range(len(facets)):
                facets[r, 0] = max(facets[r, 0], 0.0)
            out[26], out[28] = facets[len(facets) - 1, 0], len(facets) - 1
        smooth = np.empty(4)
        _smooth_kernel(y, obstacle_border, obstacle_border_offset, 0.25 * spacing, smooth)
        out[22] = max(smooth[0], 0.0)
        out[23:26] = _tangent_unit(smooth[1:].copy(), n)
    _rise_kernel(y, n, points, normals, origin, cell, dims, order, start, lookahead, rise)
    return _SAMPLED


@numba.njit(cache=True)
def _rise_kernel(
    y, n, points, normals, origin, cell, dims, order, start, lookahead, out
):  # pragma: no cover
    """``FixtureSample.surface_rise`` into out (RISE_DIRECTIONS, 4): for unit tangents e_k of n
    at 360°/K apart, s_k = max(0, −m·e_k) over the normals m of the 4 nearest cloud points of
    y + (L/2) e_k and of y + L e_k."""
    k = out.shape[0]
    e1, e2 = tangent_basis(n)
    idx = np.empty(4, np.int64)
    d2 = np.empty(4)
    x = np.empty(3)
    for j in range(k):
        phi = 2.0 * np.pi * j / k
        e = np.cos(phi) * e1 + np.sin(phi) * e2
        rise = 0.0
        for step in (0.5, 1.0):
            for c in range(3):
                x[c] = y[c] + step * lookahead * e[c]
            if not grid_knn(x, points, origin, cell, dims, order, start, 4, idx, d2):
                continue  # nothing near enough to tell: no rise counted there
            for i in range(4):
                m = normals[idx[i]]
                rise = max(rise, -_dot(m, e) / max(np.sqrt(_dot(m, m)), 1e-300))
        out[j, 0] = rise
        out[j, 1:] = e


@numba.njit(cache=True)
def _smooth_kernel(y, border, offset, tau, out):  # pragma: no cover
    """The smooth distance of :meth:`FixtureField.sample` into out[0] and its direction (toward
    the border, not normalised) into out[1:4]: the soft minimum over the border points b of
    |y − b| less b's ``offset``. Terms beyond 40τ past the nearest are negligible (e^-40
    relative) and skipped."""
    r_min = np.inf
    for i in range(len(border)):
        r = np.sqrt(
            (y[0] - border[i, 0]) ** 2 + (y[1] - border[i, 1]) ** 2 + (y[2] - border[i, 2]) ** 2
        )
        r_min = min(r_min, r - offset[i])
    total = 0.0
    out[1:] = 0.0
    for i in range(len(border)):
        r = np.sqrt(
            (y[0] - border[i, 0]) ** 2 + (y[1] - border[i, 1]) ** 2 + (y[2] - border[i, 2]) ** 2
        )
        if r - offset[i] > r_min + 40.0 * tau:
            continue
        w = np.exp(-(r - offset[i] - r_min) / tau)
        total += w
        if r > 0.0:
            for a in range(3):
                out[1 + a] += w * (border[i, a] - y[a]) / r
    out[0] = r_min - tau * np.log(total)


@numba.njit(cache=True)
def _facet_kernel(
    y, p, obstacle_points, free_points, origin, cell, dims, start, out
):  # pragma: no cover
    """The len(out) nearest facets (b, u) over obstacle points, nearest first, into out (rows
    beyond the obstacle count get b = inf); see :meth:`FixtureField.sample`. The points,
    stored in the cell order of a :class:`~teleop_vf.field.grid.UniformGrid` (``origin``,
    ``cell``, ``dims``, ``start``; rows of cells along z are contiguous), are visited cell by
    cell in shells around y's cell until the next shell lies beyond the pruning distance,
    which no point nearer than it can beat."""
    r_p = np.sqrt((y[0] - p[0]) ** 2 + (y[1] - p[1]) ** 2 + (y[2] - p[2]) ** 2)
    out[:, 0] = np.inf
    out[:, 1:] = 0.0
    bound = np.array([np.inf])  # the pruning distance², shared with _facet_cells
    q, u = np.empty(3), np.empty(3)  # scratch
    nx, ny, nz = dims[0], dims[1], dims[2]
    hx = min(max(int(np.floor((y[0] - origin[0]) / cell)), 0), nx - 1)
    hy = min(max(int(np.floor((y[1] - origin[1]) / cell)), 0), ny - 1)
    hz = min(max(int(np.floor((y[2] - origin[2]) / cell)), 0), nz - 1)
    for shell in range(max(nx, ny, nz)):
        # A point in this shell is at least (shell − 1) cells from y along some axis.
        if shell > 1 and ((shell - 1) * cell) ** 2 >= bound[0]:
            break
        z0, z1 = max(hz - shell, 0), min(hz + shell, nz - 1)
        for ix in range(max(hx - shell, 0), min(hx + shell, nx - 1) + 1):
            for iy in range(max(hy - shell, 0), min(hy + shell, ny - 1) + 1):
                row = (ix * ny + iy) * nz
                if abs(ix - hx) == shell or abs(iy - hy) == shell:
                    a, b = start[row + z0], start[row + z1 + 1]  # a whole row of the shell
                    _facet_cells(y, p, r_p, obstacle_points, free_points, a, b, bound, q, u, out)
                    continue
                for iz in (hz - shell, hz + shell):
                    if 0 <= iz < nz and (shell > 0 or iz == hz - shell):
                        a, b = start[row + iz], start[row + iz + 1]
                        _facet_cells(
                            y, p, r_p, obstacle_points, free_points, a, b, bound, q, u, out
                        )


@numba.njit(cache=True)
def _facet_cells(
    y, p, r_p, obstacle_points, free_points, a, b, bound, q, u, out
):  # pragma: no cover
    """Offer the obstacle points a…b−1 to the nearest facets in out (see _facet_kernel)."""
    m = free_points.shape[1]
    k = out.shape[0]
    for i in range(a, b):
        o = obstacle_points[i]
        r2 = (y[0] - o[0]) ** 2 + (y[1] - o[1]) ** 2 + (y[2] - o[2]) ** 2
        if r2 >= bound[0]:
            continue
        top = -np.inf
        for j in range(m + 1):
            for c in range(3):
                q[c] = free_points[i, j, c] if j < m else p[c]
            yq2 = (y[0] - q[0]) ** 2 + (y[1] - q[1]) ** 2 + (y[2] - q[2]) ** 2
            oq = np.sqrt((o[0] - q[0]) ** 2 + (o[1] - q[1]) ** 2 + (o[2] - q[2]) ** 2)
            f = (r2 - yq2) / (2.0 * oq)
            if f > top:
                top = f
                for c in range(3):
                    u[c] = (o[c] - q[c]) / oq
        if top >= out[k - 1, 0]:
            continue
        r = k - 1  # insertion into the sorted rows
        while r > 0 and out[r - 1, 0] > top:
            out[r] = out[r - 1]
            r -= 1
        out[r, 0] = top
        out[r, 1:] = u
        lim = max(2.0 * out[k - 1, 0] + r_p, 0.0)
        bound[0] = lim * lim


# Reason codes of the compiled law, in the order of LIMIT_REASONS.
_FREE, _OBSTACLE, _ESCAPE, _NON_FINITE, _CLIMB = 0, 1, 2, 3, 7
_AT_OBSTACLE = (_OBSTACLE, _ESCAPE)
_EDGE_REASON = "scan_edge"


@numba.njit(cache=True)
def _feasible(w, U, c):  # pragma: no cover
    for j in range(len(c)):
        if _dot(w, U[j]) > c[j] + 1e-12:
            return False
    return True


@numba.njit(cache=True)
def _closest_feasible(v, U, c):  # pragma: no cover
    """The velocity closest to v with w·U[j] ≤ c[j] ≥ 0 for all j (U tangent, in one plane). The
    optimum has at most two active constraints, so it is among v, its projections on each
    constraint line, the lines' pairwise intersections and 0 (always feasible)."""
    if _feasible(v, U, c):
        return v.copy()
    best = np.zeros(3)
    best_d = _dot(v, v)
    k = len(c)
    for i in range(k):
        gii = _dot(U[i], U[i])
        if gii < 1e-12:
            continue
        w = v - ((_dot(v, U[i]) - c[i]) / gii) * U[i]
        d = _dot(w - v, w - v)
        if d < best_d and _feasible(w, U, c):
            best, best_d = w, d
        for j in range(i + 1, k):
            gjj = _dot(U[j], U[j])
            gij = _dot(U[i], U[j])
            det = gii * gjj - gij * gij
            if gjj < 1e-12 or det < 1e-9 * gii * gjj:
                continue
            w = ((c[i] * gjj - c[j] * gij) / det) * U[i] + ((c[j] * gii - c[i] * gij) / det) * U[j]
            d = _dot(w - v, w - v)
            if d < best_d and _feasible(w, U, c):
                best, best_d = w, d
    return best


@numba.njit(cache=True)
def _law(
    cmd,
    normal,
    flow,
    nu,
    point,
    distance,
    facets,
    radius,
    speed_field,
    alpha,
    in_obstacle,
    direction,
    confidence,
    rise,
    params,
    out,
):  # pragma: no cover
    """Steps 1–5 of :func:`filter_command` into out = [v (3), speed setpoint, α, flow (3),
    stroke weight, stroke direction (3)]; returns a reason code. params = [default_speed,
    max_speed, obstacle_margin, escape_speed, control_period, regulate speed (0/1; the field's
    speed unless NaN), guide (0/1), forbid (0/1), backstop_margin, stroke (0/1),
    stroke_damping, stroke_confidence, wall_deceleration, climb_speed, wall_slide_speed];
    ``rise`` the sample's ``surface_rise`` rows (s, e)."""
    for a in range(3):
        if not (
            np.isfinite(cmd[a])
            and np.isfinite(normal[a])
            and np.isfinite(flow[a])
            and np.isfinite(nu[a])
            and np.isfinite(point[a])
            and np.isfinite(direction[a])
        ):
            return _NON_FINITE
    for j in range(facets.shape[0]):
        for a in range(4):
            if not np.isfinite(facets[j, a]):
                return _NON_FINITE
    for j in range(rise.shape[0]):
        for a in range(4):
            if not np.isfinite(rise[j, a]):
                return _NON_FINITE
    if np.isnan(radius) or radius < 0.0 or np.isnan(distance) or distance < 0.0:
        return _NON_FINITE
    if np.isinf(speed_field) or not np.isfinite(alpha) or not np.isfinite(confidence):
        return _NON_FINITE
    nn = np.sqrt(_dot(normal, normal))
    if not nn > 1e-6:
        return _NON_FINITE
    n = normal / nn
    v_ref, v_max, margin, escape, period = params[0], params[1], params[2], params[3], params[4]
    regulate, guide, forbid = params[5] > 0, params[6] > 0, params[7] > 0
    backstop = params[8]
    stroke, damping, full = params[9] > 0, params[10], params[11]
    brake2 = 2.0 * params[12]
    climb, slide = params[13], params[14]
    c = cmd.copy()
    top = max(abs(c[0]), abs(c[1]), abs(c[2]))
    if top > _COMMAND_CEILING:
        c *= _COMMAND_CEILING / top

    # 1–2. The operator's tangential command, speed-regulated.
    v_op = c - _dot(c, n) * n
    speed = min(v_ref, v_max)
    if regulate:
        if not np.isnan(speed_field):
            speed = min(max(speed_field, 0.0), v_max)
        mag = np.sqrt(_dot(v_op, v_op))
        v_op *= speed * min(1.0, mag / v_ref) / mag if mag > 0.0 else 0.0

    # 2b. Stroke: the part across the line ±d damped, the part along it kept.
    a_eff = min(max(alpha, 0.0), 1.0)
    d = _tangent_unit(direction, n)
    a_s = 0.0
    if stroke and _dot(d, d) > 0.0:
        a_s = a_eff * min(max(confidence / full, 0.0), 1.0)
        along = _dot(v_op, d)
        keep = 1.0 - a_s * damping
        if keep < 1.0:
            for a in range(3):
                v_op[a] = along * d[a] + keep * (v_op[a] - along * d[a])
    else:
        d[:] = 0.0

    # 3. Guidance.
    f = _tangent_unit(flow, n)
    if not (guide and _dot(f, f) > 0.0):
        a_eff = 0.0
        f[:] = 0.0
    v = (1.0 - a_eff) * v_op + (a_eff * speed) * f
    v -= _dot(v, n) * n

    # 4. Speed cap.
    norm = np.sqrt(_dot(v, v))
    if norm > v_max:
        v *= v_max / norm

    # 4b–5. The climb rows (e·v ≤ climb / s where the surface ahead rises by s), then the
    # forbidden regions': one closest feasible velocity for them all.
    rows = 0
    for j in range(rise.shape[0]):
        if rise[j, 0] > RISE_ONSET:
            rows += 1
    reason = _FREE
    if forbid and in_obstacle:
        u = _tangent_unit(nu, n)
        v = max(escape, _dot(v_op, u)) * u
        reason = _ESCAPE
    else:
        walls = forbid and np.isfinite(distance)
        k = facets.shape[0] + 1 if walls else 0
        U = np.empty((k + rows, 3))
        lim = np.empty(k + rows)
        nearest, least = 0, np.inf  # the wall row with the least room, and that room
        if walls:
            # The smooth distance's row, then the facets' with the backstop's margin: one period.
            U[0] = _tangent_unit(nu, n)
            room = max(0.0, distance - margin)
            lim[0] = min(room / period, np.sqrt(brake2 * room))
            nearest, least = 0, room
            for j in range(k - 1):
                U[j + 1] = facets[j, 1:] - _dot(facets[j, 1:], n) * n
                room = max(0.0, facets[j, 0] - max(v_max * period, backstop))
                lim[j + 1] = min(room / period, np.sqrt(brake2 * room))
                if room < least:
                    nearest, least = j + 1, room
        r = k
        for j in range(rise.shape[0]):
            if rise[j, 0] > RISE_ONSET:
                U[r] = rise[j, 1:] - _dot(rise[j, 1:], n) * n
                lim[r] = climb / rise[j, 0]
                r += 1
        if k + rows > 0:
            w = _closest_feasible(v, U, lim)
            if _dot(w - v, w - v) > 1e-24:
                reason = _CLIMB
                for j in range(k):  # a wall's row that binds names the reason
                    if _dot(U[j], w) >= lim[j] - 1e-9 * (1.0 + abs(lim[j])):
                        reason = _OBSTACLE
            v = w
        if walls and distance < margin:
            # Within the margin (a new cloud's border came to the tool, or the arm's lag carried
            # it in) the wall pushes the tool back out, at escape·(1 − d/m)²: from 0 and flat at
            # the margin, where a tool the operator pushes in rests, to the escape speed at the
            # border. Not where it would cross another row (a passage narrower than two
            # margins): there the closest feasible velocity stands.
            depth = (margin - distance) / margin
            over = _dot(v, U[0]) + escape * depth * depth
            if over > 0.0 and _dot(U[0], U[0]) > 0.0:
                w = v - over * U[0]
                if _feasible(w, U[1:], lim[1:]):
                    v = w
                    reason = _OBSTACLE
        if walls:
            norm = np.sqrt(_dot(v, v))
            if norm * period > 0.5 * radius:  # no step comes near the cells beyond the facets
                v *= 0.5 * radius / (norm * period)
                reason = _OBSTACLE
            # Along a wall, no faster than a stop at the wall's deceleration within the least
            # room (at least slide): a ragged border that turns into the path finds the tool
            # slow. Moving away from the nearest wall is not held back.
            norm = np.sqrt(_dot(v, v))
            cap = max(slide, np.sqrt(brake2 * least))
            if norm > cap and _dot(v, U[nearest]) >= 0.0:
                v *= cap / norm
                reason = _OBSTACLE

    norm = np.sqrt(_dot(v, v))
    if norm > v_max:  # the escape may ask for more
        v *= v_max / norm
    out[0:3] = v
    out[3] = speed
    out[4] = a_eff
    out[5:8] = f
    out[8] = a_s
    out[9:12] = d
    return reason


def _retreat(reason: str, region: str, config: FixtureConfig, normal, lift: float):
    """Lift off along the unit outward normal until ``retreat_distance`` is reached, then stand
    still; a non-finite lift counts as done, an unusable normal stands still."""
    distance, period, done = config.retreat_distance, config.control_period, float(lift)
    done = min(max(done, 0.0), distance) if math.isfinite(done) else distance
    remaining = distance - done
    # (Below a picometre the lift is done: rounding in the sum of the steps.)
    speed = min(config.retreat_speed, remaining / period) if remaining > 1e-12 else 0.0
    velocity = np.zeros(3)
    try:
        n = np.asarray(normal, dtype=np.float64).reshape(3)
        norm = math.sqrt(float(n @ n))
    except (TypeError, ValueError):
        norm = math.nan
    if speed > 0.0 and 1e-6 < norm < math.inf:
        velocity = (speed / norm) * n
        done = min(distance, done + speed * period)
    return FilteredCommand(
        velocity=velocity,
        force_setpoint=0.0,
        speed_setpoint=0.0,
        assist=0.0,
        region=region,
        hold=True,
        reason=reason,
        guidance=np.zeros(3),
        retreat=True,
        lift=done,
    )


def _hold(
    reason: str,
    sample: FixtureSample,
    config: FixtureConfig,
    last_force: float | None,
    lift: float,
):
    """Stand still and keep the last safe force setpoint (or the default); or retreat."""
    region = sample.region
    if config.on_hold == "retreat":
        return _retreat(reason, region, config, sample.normal, lift)
    force = config.default_force
    if last_force is not None and math.isfinite(last_force):
        force = min(max(float(last_force), 0.0), config.max_force)
    return FilteredCommand(
        velocity=np.zeros(3),
        force_setpoint=force,
        speed_setpoint=0.0,
        assist=0.0,
        region=region,
        hold=True,
        reason=reason,
        guidance=np.zeros(3),
    )


@functools.lru_cache(maxsize=64)
def _law_params(config: FixtureConfig, guided: bool) -> np.ndarray:
    """The compiled law's ``params`` for a config (built once: a config is frozen)."""
    params = np.array(
        [
            config.default_speed,
            config.max_speed,
            config.obstacle_margin,
            config.escape_speed,
            config.control_period,
            float(config.speed_regulation),
            float(config.guidance and guided),
            float(config.forbidden),
            config.backstop_margin,
            float(config.stroke),
            config.stroke_damping,
            config.stroke_confidence,
            config.wall_deceleration,
            config.climb_speed,
            config.wall_slide_speed,
        ]
    )
    params.setflags(write=False)
    return params


def filter_command(
    cmd_linear: np.ndarray,
    sample: FixtureSample,
    config: FixtureConfig,
    *,
    assist: float | None = None,
    enabled: bool = True,
    last_force: float | None = None,
    lift: float = 0.0,
    gap: float = 0.0,
) -> FilteredCommand:
    """The fixture's command for one control step (a pure function of its arguments).

    With n the unit normal, P = I − n nᵀ the tangent projection, v_ref = ``default_speed``:

    1. operator: v_t = P v_cmd (the force loop owns the normal direction);
    2. speed: s = clip(speed field, 0, max_speed) if regulated, else
       min(``default_speed``, max_speed);
       v_op = s · min(1, |v_t| / v_ref) · v_t / |v_t| (the operator's direction, the field's
       magnitude scaled by how far the stick is pushed; a released stick stops). Without speed
       regulation v_op = v_t;
    2b. stroke: with d the sample's unit stroke direction and a = α·clip(c/c_s, 0, 1) its
       weight (c its confidence, c_s ``stroke_confidence``; 0 without a direction field or
       with ``stroke`` off), v_op ← (v_op·d) d + (1 − a·β)(v_op − (v_op·d) d), β =
       ``stroke_damping``: the part along the line ±d keeps the operator's sense and size, the
       part across it is damped, not forbidden; |v_op| never grows;
    3. guidance: v = (1 − α) v_op + α s f, with f the unit tangent flow; α = 0 where the flow is
       zero (inside targets, unreached points: the operator alone, as the paper's targets do
       not act inside);
    4. |v| ≤ max_speed (clipped by norm, direction kept);
    4b. climb: for each row (s, e) of the sample's ``surface_rise`` with s above
       :data:`RISE_ONSET`, e·v ≤ ``climb_speed``/s, so that the tool moves no faster than
       ``climb_speed`` into a surface rising ahead at slope θ (s = sin θ); these rows join step
       5's (reason "climb" where only they bind);
    5. forbidden regions, with m the margin and T the period. Outside an obstacle, with d and
       ν the sample's smooth distance and direction: v·ν ≤ min(g/T, √(2 a g)) with the room
       g = max(0, d − m) and a = ``wall_deceleration`` — one period cannot cross the remaining
       distance, a stop at a fits into it, and within the margin nothing goes toward the
       obstacle. The backstop: for each facet (b, u) (a half-space b away along u, see the
       module docstring) the same with the room max(0, b − m_h), m_h = max(max_speed·T,
       ``backstop_margin``), and |v|·T ≤ r/2 with r the
       free radius. v becomes the closest velocity that meets them all (it slides along the
       border; one constraint alone would let it slip, at a corner, through the next), so it is
       never longer than before (the feasible set is convex and holds 0). Then, unless it
       moves away from the wall row with the least room g_min, |v| ≤ max(``wall_slide_speed``,
       √(2 a g_min)), v scaled (still feasible). Within the margin (d < m) the wall pushes
       back: v·ν ≤ −e (1 − d/m)², e = ``escape_speed``, where that keeps the other rows (a
       border that a new cloud brought to a standing tool moves it out before it reaches it,
       and a tool the arm's lag carried in is led back). Inside an obstacle
       v = max(escape_speed, v_op·ν) ν along the outward ν (the obstacle flow), whatever the
       operator pushes inward, capped at max_speed;
    6. force: clip(force field if regulated, else ``default_force``, 0, max_force).

    Non-finite input (command, assist or sample; also a zero normal) → hold with reason
    "non_finite"; ``enabled=False`` → hold with reason "disabled"; ``gap`` (m, the tool's
    distance from the sample's surface point) beyond ``off_scan_distance`` or non-finite → hold
    with reason "off_scan": the tool is off the surface the camera saw. Limits and escapes at
    the scan's edge have the reason "scan_edge" instead of "obstacle" or "escape". A hold has zero velocity and
    keeps ``last_force`` (clipped; the default if None or non-finite) as the force setpoint.

    With ``on_hold: retreat`` a hold retreats instead: ``lift`` is the previous step's
    ``FilteredCommand.lift`` (0 at the first step of a hold), and the velocity is
    min(retreat_speed, (retreat_distance − lift)/T) along the sample's unit normal, so the lift
    never exceeds ``retreat_distance``; the force setpoint is 0 (``retreat`` set). A command
    that is not held has ``lift`` 0, so the next hold starts afresh.
    """
    if not enabled:
        return _hold("disabled", sample, config, last_force, lift)
    if not gap <= config.off_scan_distance:
        return _hold("off_scan", sample, config, last_force, lift)
    force, speed = sample.force, sample.speed
    try:
        cmd = np.array(cmd_linear, dtype=np.float64).reshape(3)  # a copy: one type for _law
        alpha = float(config.assist if assist is None else assist)
        finite = (force is None or math.isfinite(force)) and (speed is None or math.isfinite(speed))
    except (TypeError, ValueError):
        finite = False
    if not finite:
        return _hold("non_finite", sample, config, last_force, lift)
    params = _law_params(config, bool(sample.guided))
    out = np.empty(12)
    code = _law(
        cmd,
        np.asarray(sample.normal, dtype=np.float64),
        np.asarray(sample.flow, dtype=np.float64),
        np.asarray(sample.obstacle_direction, dtype=np.float64),
        np.asarray(sample.point, dtype=np.float64),
        float(sample.obstacle_distance),
        np.asarray(sample.obstacle_facets, dtype=np.float64).reshape(-1, 4),
        float(sample.obstacle_free_radius),
        math.nan if speed is None else float(speed),
        alpha,
        bool(sample.in_obstacle),
        np.asarray(sample.direction, dtype=np.float64),
        float(sample.direction_confidence),
        np.asarray(sample.surface_rise, dtype=np.float64).reshape(-1, 4),
        params,
        out,
    )
    if code == _NON_FINITE:
        return _hold("non_finite", sample, config, last_force, lift)
    out.setflags(write=False)  # (the command's arrays are views of it)
    edge = sample.obstacle_region == SCAN_EDGE
    setpoint = config.default_force
    if config.force_regulation and force is not None:
        setpoint = float(force)
    return FilteredCommand(
        velocity=out[0:3],
        force_setpoint=min(max(setpoint, 0.0), config.max_force),
        speed_setpoint=float(out[3]),
        assist=float(out[4]),
        region=sample.region,
        hold=False,
        reason=_EDGE_REASON if code in _AT_OBSTACLE and edge else LIMIT_REASONS[code],
        guidance=out[5:8],
        stroke=float(out[8]),
        direction=out[9:12],
    )


def within_walls(
    command: FilteredCommand, sample: FixtureSample, config: FixtureConfig, *, gap: float = 0.0
) -> FilteredCommand:
    """``command`` (made on another field's sample, e.g. a waiting field's steering) kept to
    ``sample``'s limits too: its velocity passes :func:`filter_command` on ``sample`` with no
    speed regulation, guidance or stroke, so that only the caps, the climb and the forbidden
    regions' walls act on it, and the tool enters neither field's forbidden regions. Where
    ``sample`` would hold (or the command holds) the command is left as it is; ``reason`` is
    ``sample``'s where its walls changed the velocity."""
    if command.hold:
        return command
    own = filter_command(command.velocity, sample, _limits_only(config), assist=0.0, gap=gap)
    if own.hold or np.array_equal(own.velocity, command.velocity):
        return command
    return dataclasses.replace(command, velocity=own.velocity, reason=own.reason)


@functools.lru_cache(maxsize=32)
def _limits_only(config: FixtureConfig) -> FixtureConfig:
    """``config`` without speed regulation and stroke: :func:`within_walls`' pass."""
    return dataclasses.replace(config, speed_regulation=False, stroke=False)
