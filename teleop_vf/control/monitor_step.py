"""One check of the station's safety monitor in one compiled call (no pydrake).

Every period the monitor finds where the tool lies on the current field (:meth:`MonitorStep.where`:
in a forbidden region, off the scan) and advances its latch by :meth:`SafetyCheck.step`.
:meth:`MonitorStep.step` does both in one kernel for the common case: a field, a finite tool
position whose nearest cloud points lie within the field's grid. Anything else it leaves to
the Python path (:meth:`MonitorStep.where`, then :meth:`SafetyCheck.step`), which gives the same
latch (``tests/test_safety.py`` compares the two).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from teleop_vf.control.fixture import (
    _CONTACT_ARRAYS,
    SCAN_EDGE,
    FixtureField,
    _contact_kernel,
)
from teleop_vf.control.safety import SafetyCheck, _latch_step
from teleop_vf.field.query import QUERY_NEIGHBORS

__all__ = ["MonitorStep"]


class MonitorStep:
    """The monitor's check (``check``'s limits) with the regions that count as forbidden
    (``forbidden_regions``; None: every obstacle region but the scan's edge).

    The tool is in a forbidden region when its contact point's nearest cloud point is an
    obstacle point deeper than ``region_tolerance`` in the obstacle territory
    (``FixtureField.obstacle_depth``); off the scan when that region is the scan's edge
    (:data:`SCAN_EDGE`) or the tool is farther than ``off_scan_distance`` from the surface."""

    def __init__(
        self, check: SafetyCheck, forbidden_regions: tuple[str, ...] | None = None
    ) -> None:
        self.check = check
        self._forbidden = None if forbidden_regions is None else frozenset(forbidden_regions)
        self._field: FixtureField | None = None
        self._field_arrays: tuple = ()

    def where(self, field: FixtureField | None, p: np.ndarray) -> tuple[bool, bool]:
        """(in a forbidden region, off the scan) for a tool at p on ``field``; a position that
        is not finite is off the scan (where the tool is is not known)."""
        if field is None:
            return False, False
        if not np.isfinite(p).all():
            return False, True
        i, y = field.locate(p)  # (the contact point's cell, as the fixture's sample has it)
        deep, region, forbids, edge = self._arrays(field)[:4]
        r = region[i]
        far = not math.dist(p.tolist(), y.tolist()) <= self.check.config.off_scan_distance
        return bool(deep[i] and forbids[r]), bool(deep[i] and edge[r]) or far

    def _arrays(self, field: FixtureField) -> tuple:
        """The rule's arrays on a field, and the kernel's arguments (built once per field): per
        cloud point, deep in an obstacle (beyond ``region_tolerance``) and its region; per
        region, whether it forbids (an obstacle region that counts, not the scan's edge) and
        whether it is the scan's edge."""
        if field is not self._field:
            names = field.region_names
            deep = field.obstacle & (field.obstacle_depth > self.check.config.region_tolerance)
            forbids = np.array(
                [
                    n != SCAN_EDGE and (self._forbidden is None or n in self._forbidden)
                    for n in names
                ]
            )
            edge = np.array([n == SCAN_EDGE for n in names])
            for a in (deep, forbids, edge):
                a.setflags(write=False)
            self._field_arrays = (
                deep,
                field.query.region,
                forbids,
                edge,
                *field.sample_arrays[:_CONTACT_ARRAYS],
            )
            self._field = field
        return self._field_arrays

    def step(
        self,
        latch: np.ndarray,
        field: FixtureField | None,
        p: np.ndarray,
        tip_velocity: np.ndarray,
        contact_force: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        enable: bool,
        new_field: bool,
        out: np.ndarray,
    ) -> None:
        """The latch after one check at the tool position p into ``out``, as
        :meth:`SafetyCheck.step` gives it with :meth:`where`'s answer."""
        check = self.check
        if field is not None and _monitor_step(
            latch, *check.bounds, p, tip_velocity,
            contact_force, q, v, bool(enable), bool(new_field),
            check.config.off_scan_distance, *self._arrays(field), out,
        ):  # fmt: skip
            return
        forbidden, off_scan = self.where(field, p)
        check.step(
            latch, tip_velocity, contact_force, q, v, in_forbidden=forbidden,
            off_scan=off_scan, enable=enable, new_field=new_field, out=out,
        )  # fmt: skip


@numba.njit(cache=True)
def _monitor_step(
    latch, limits, low, high, fast, p, u, f, q, v, enable, new_field, off_scan_distance,
    deep, region, forbids, edge,
    points, normals, value, gradient, flow, spacing, origin, cell, dims, order, start,
    out,
):  # fmt: skip  # pragma: no cover
    """:meth:`MonitorStep.step`'s common case; False, with nothing written, when p is not
    finite or its nearest points lie beyond the grid (``deep``, ``region``, ``forbids`` and
    ``edge`` are :meth:`MonitorStep._arrays`)."""
    x = np.empty(3)
    for a in range(3):
        if not np.isfinite(p[a]):
            return False
        x[a] = p[a]
    idx = np.full(QUERY_NEIGHBORS, -1, np.int64)
    d2 = np.empty(QUERY_NEIGHBORS)
    buf = np.empty(16)
    i = _contact_kernel(
        x, idx, d2, -1, points, normals, value, gradient, flow, spacing, origin, cell, dims,
        order, start, buf,
    )  # fmt: skip
    if i < 0:
        return False
    r = region[i]
    forbidden = deep[i] and forbids[r]
    gap = math.sqrt((x[0] - buf[0]) ** 2 + (x[1] - buf[1]) ** 2 + (x[2] - buf[2]) ** 2)
    off_scan = (deep[i] and edge[r]) or not gap <= off_scan_distance
    _latch_step(
        latch, limits, low, high, fast, u, f, q, v, forbidden, off_scan, enable, new_field, out
    )
    return True
