"""Meshcat views of the fixture: the field-coloured cloud, the tool's path and the contact force;
and Meshcat controls for the fixture.

:class:`FixtureVisualizer` draws into a pydrake ``Meshcat`` beside the scene's
``MeshcatVisualizer``: under ``/fixture/`` the current field's cloud coloured by its force (or
speed) field with the regions' points tinted (guidance: obstacles red, targets green), the
tool tip's path while in contact and the contact force as a segment from the tip (5 mm per N);
with a direction field its arrows, with an orientation field its tool axes, and the tool's
commanded and actual axis from the tip.
:class:`MeshcatFixtureControls` adds sliders for the assistance α and the fixture's switches and
feeds them to the fixture filter's ``fixture_overrides`` port.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Rgba
from pydrake.math import RigidTransform
from pydrake.perception import BaseField, Fields
from pydrake.perception import PointCloud as DrakePointCloud
from pydrake.systems.framework import BasicVector, LeafSystem

from teleop_vf.control.fixture import FixtureConfig
from teleop_vf.systems.fixture import OVERRIDE_FIELDS

__all__ = ["FixtureVisualizer", "MeshcatFixtureControls", "field_arrows", "field_colors"]

_LOW = np.array([0.15, 0.35, 0.95])  # blue: the field's smallest value
_HIGH = np.array([0.95, 0.25, 0.15])  # red: its largest


def field_colors(field) -> np.ndarray:
    """(N, 3) uint8 colours of a FixtureField's points: the force (else speed) field from blue
    (lowest) to red (highest); guidance fields: obstacle points red, target points green,
    the rest grey."""
    n = len(field.points)
    if field.has_force or field.speed_query is not None:
        query = field.query if field.has_force else field.speed_query
        value = np.asarray(query.value, float)
        span = np.ptp(value)
        w = (value - value.min()) / span if span > 0 else np.zeros(n)
        rgb = (1 - w)[:, None] * _LOW + w[:, None] * _HIGH
    else:
        rgb = np.full((n, 3), 0.7)
    if field.has_guidance:
        flow = np.linalg.norm(np.asarray(field.query.flow), axis=1)
        rgb[flow == 0] = (0.2, 0.8, 0.3)  # targets (and unreached points)
        rgb[np.asarray(field.obstacle)] = (0.9, 0.15, 0.1)
    return (255 * np.clip(rgb, 0, 1)).astype(np.uint8)


#: Arrows drawn of a direction or orientation field: at most this many, m long.
ARROWS = 400
ARROW_LENGTH = 0.012
#: The tool axes drawn from the tip, m.
AXIS_LENGTH = 0.06


def field_arrows(
    points: np.ndarray,
    vectors: np.ndarray,
    count: int = ARROWS,
    length: float = ARROW_LENGTH,
    head: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Line segments (start, end; 3 × M each) along the unit ``vectors`` (N, 3) at about
    ``count`` of the ``points`` (every k-th; zero vectors skipped): with ``head`` an arrow, a
    shaft of ``length`` centred on the point and a two-stroke head at its front; without, a
    segment of ``length`` from the point."""
    points, vectors = np.asarray(points, float), np.asarray(vectors, float)
    keep = np.flatnonzero(np.linalg.norm(vectors, axis=1) > 0.5)
    keep = keep[:: max(1, len(keep) // max(count, 1))]
    p, d = points[keep], vectors[keep]
    if not head or not len(p):
        return p.T, (p + length * d).T
    tail, front = p - 0.5 * length * d, p + 0.5 * length * d
    # The head's strokes: back from the front and sideways (⊥ d, toward the axis d has least
    # of, so that it is defined for any d).
    side = np.cross(d, np.eye(3)[np.argmin(np.abs(d), axis=1)])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    back = front - 0.3 * length * d
    starts = np.concatenate([tail, front, front])
    ends = np.concatenate([front, back + 0.15 * length * side, back - 0.15 * length * side])
    return starts.T, ends.T


class FixtureVisualizer(LeafSystem):
    """Input ports ``fixture_field`` (abstract FixtureField or None), ``tool_position`` (3),
    ``contact_force`` (3, on the tool, N) and ``in_contact`` (1); optional: ``tool_pose``
    (abstract RigidTransform, the tool frame whose z is the tool axis) and
    ``tool_axis_command`` (3, the axis the controller is asked to track; zero: none). Publishes
    every ``period`` seconds; the cloud and the field's arrows (a direction field's directions,
    green; an orientation field's tool axes, cyan) are sent again only when the field changes
    (sub-millisecond). The tool's actual axis (white) and commanded axis (cyan) are drawn from
    the tip back along the shaft."""

    def __init__(self, meshcat: Meshcat, period: float = 1.0 / 30.0, prefix: str = "/fixture"):
        super().__init__()
        self._meshcat = meshcat
        self._prefix = prefix
        self._field_shown = None
        self._path: list[np.ndarray] = []
        self._field = self.DeclareAbstractInputPort("fixture_field", AbstractValue.Make(None))
        self._tool = self.DeclareVectorInputPort("tool_position", 3)
        self._force = self.DeclareVectorInputPort("contact_force", 3)
        self._contact = self.DeclareVectorInputPort("in_contact", 1)
        self._pose = self.DeclareAbstractInputPort(
            "tool_pose", AbstractValue.Make(RigidTransform())
        )
        self._axis_command = self.DeclareVectorInputPort("tool_axis_command", 3)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._draw)
        self.DeclareForcedPublishEvent(self._draw)

    def _draw_arrows(self, field) -> None:
        meshcat, prefix = self._meshcat, self._prefix
        for name, query, color in (
            ("direction", field.direction_query, Rgba(0.1, 0.7, 0.2, 1)),
            ("tool_axes", field.orientation_query, Rgba(0.1, 0.7, 0.9, 1)),
        ):
            if query is None:
                continue
            vectors = np.asarray(query.flow, float)
            if name == "direction":
                starts, ends = field_arrows(query.points, vectors)
            else:  # the shaft (−axis = cos θ n − sin θ t) from the point, where it is tilted
                theta = np.radians(np.asarray(query.value, float))[:, None]
                shaft = np.cos(theta) * np.asarray(query.normals) - np.sin(theta) * vectors
                shaft[np.linalg.norm(vectors, axis=1) < 0.5] = 0.0
                starts, ends = field_arrows(query.points, shaft, ARROWS // 2, head=False)
            meshcat.SetLineSegments(f"{prefix}/{name}", starts, ends, 2.0, color)

    def _draw(self, context) -> None:
        meshcat, prefix = self._meshcat, self._prefix
        field = self._field.Eval(context)
        if field is not None and field is not self._field_shown:
            points = np.asarray(field.points, float)
            cloud = DrakePointCloud(len(points), Fields(BaseField.kXYZs | BaseField.kRGBs))
            cloud.mutable_xyzs()[:] = points.T
            cloud.mutable_rgbs()[:] = field_colors(field).T
            meshcat.SetObject(f"{prefix}/cloud", cloud, point_size=0.004)
            self._draw_arrows(field)
            self._field_shown = field
        tip = np.array(self._tool.Eval(context), float)
        if self._contact.Eval(context)[0] > 0.5:
            if not self._path or np.linalg.norm(tip - self._path[-1]) > 0.001:
                self._path.append(tip)
                if len(self._path) > 1:
                    path = np.array(self._path).T
                    meshcat.SetLineSegments(
                        f"{prefix}/path", path[:, :-1], path[:, 1:], 3.0, Rgba(1.0, 0.8, 0.1, 1)
                    )
        force = np.array(self._force.Eval(context), float)
        end = tip + 0.005 * force
        meshcat.SetLineSegments(
            f"{prefix}/force", tip[:, None], end[:, None], 6.0, Rgba(0.9, 0.1, 0.9, 1)
        )
        if self._pose.HasValue(context):
            axis = self._pose.Eval(context).rotation().matrix()[:, 2]
            back = tip - AXIS_LENGTH * axis
            meshcat.SetLineSegments(
                f"{prefix}/tool_axis", tip[:, None], back[:, None], 4.0, Rgba(1, 1, 1, 1)
            )
        if self._axis_command.HasValue(context):
            command = np.array(self._axis_command.Eval(context), float)
            if np.linalg.norm(command) > 0.5:
                back = tip - AXIS_LENGTH * command
                meshcat.SetLineSegments(
                    f"{prefix}/tool_axis_command",
                    tip[:, None],
                    back[:, None],
                    4.0,
                    Rgba(0.1, 0.7, 0.9, 1),
                )


class MeshcatFixtureControls(LeafSystem):
    """Meshcat sliders for the fixture, polled every ``period`` seconds (and at initialisation)
    into the output ``fixture_overrides`` (:data:`teleop_vf.systems.fixture.OVERRIDE_FIELDS`),
    for :class:`teleop_vf.systems.fixture.FixtureFilter`'s input of that name.

    Sliders (their names are :attr:`ASSIST` and the values of :attr:`SWITCHES`): the assistance
    α from 0 to 1 in steps of 0.05, whose left end (−0.05) defers to the operator's own α (the
    scenario's without one), and one 0/1 slider per switch (force regulation, speed regulation,
    guidance, forbidden regions, stroke, tool orientation), starting at ``config``'s. Sliders
    of those names already in ``meshcat`` are replaced.
    """

    ASSIST = "fixture α (left: operator's)"
    SWITCHES = {
        "force_regulation": "force regulation",
        "speed_regulation": "speed regulation",
        "guidance": "guidance",
        "forbidden": "forbidden regions",
        "stroke": "stroke",
        "orientation": "tool orientation",
    }
    OPERATOR = -0.05  # the α slider's left end

    def __init__(
        self, meshcat: Meshcat, config: FixtureConfig | None = None, period: float = 0.05
    ) -> None:
        super().__init__()
        config = config or FixtureConfig()
        self._meshcat = meshcat
        names = meshcat.GetSliderNames()
        self._sliders = (self.ASSIST, *(self.SWITCHES[k] for k in OVERRIDE_FIELDS[1:]))
        for name in self._sliders:
            if name in names:
                meshcat.DeleteSlider(name)
        meshcat.AddSlider(self.ASSIST, self.OPERATOR, 1.0, 0.05, self.OPERATOR)
        for key in OVERRIDE_FIELDS[1:]:
            meshcat.AddSlider(self.SWITCHES[key], 0.0, 1.0, 1.0, float(getattr(config, key)))
        self._state = self.DeclareDiscreteState(self._read())
        self.DeclareInitializationDiscreteUpdateEvent(self._poll)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._poll)
        self.DeclareVectorOutputPort(
            "fixture_overrides",
            len(OVERRIDE_FIELDS),
            self.CalcFixtureOverrides,
            prerequisites_of_calc={self.discrete_state_ticket(self._state)},
        )

    def _read(self) -> np.ndarray:
        values = np.array([self._meshcat.GetSliderValue(name) for name in self._sliders])
        if values[0] < 0.0:
            values[0] = np.nan  # the operator's α
        return values

    def _poll(self, context, discrete_state) -> None:
        discrete_state.set_value(self._state, self._read())

    def CalcFixtureOverrides(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._state).get_value())
