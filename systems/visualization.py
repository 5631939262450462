"""Meshcat views of the fixture: the field-coloured cloud, the tool's path and the contact force.

:class:`FixtureVisualizer` draws into a pydrake ``Meshcat`` beside the scene's
``MeshcatVisualizer``: under ``/fixture/`` the current field's cloud coloured by its force (or
speed) field with the regions' points tinted (guidance: obstacles red, targets green), the
tool tip's path while in contact and the contact force as a segment from the tip (5 mm per N).
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Rgba
from pydrake.perception import BaseField, Fields
from pydrake.perception import PointCloud as DrakePointCloud
from pydrake.systems.framework import LeafSystem

__all__ = ["FixtureVisualizer", "field_colors"]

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


class FixtureVisualizer(LeafSystem):
    """Input ports ``fixture_field`` (abstract FixtureField or None), ``tool_position`` (3),
    ``contact_force`` (3, on the tool, N) and ``in_contact`` (1). Publishes every ``period``
    seconds; the cloud is sent again only when the field changes (SetObject with a coloured
    point cloud, sub-millisecond)."""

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
        self.DeclarePeriodicPublishEvent(period, 0.0, self._draw)

    def _draw(self, context) -> None:
        meshcat, prefix = self._meshcat, self._prefix
        field = self._field.Eval(context)
        if field is not None and field is not self._field_shown:
            points = np.asarray(field.points, float)
            cloud = DrakePointCloud(len(points), Fields(BaseField.kXYZs | BaseField.kRGBs))
            cloud.mutable_xyzs()[:] = points.T
            cloud.mutable_rgbs()[:] = field_colors(field).T
            meshcat.SetObject(f"{prefix}/cloud", cloud, point_size=0.004)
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
