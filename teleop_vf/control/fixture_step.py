"""One period of the station's fixture filter in one compiled call (no pydrake).

Every control period the fixture filter samples the field at the tool
(:meth:`teleop_vf.control.fixture.FixtureField.sample`), passes the operator's command through
the law (:func:`teleop_vf.control.fixture.filter_command`), low-pass filters the surface normal,
turns the commanded tool axis toward the orientation field's
(:func:`teleop_vf.control.tool_axis.step_tool_axis`) and reports its status
(:data:`STATUS_FIELDS`). :class:`FixtureStep` does all of it in one kernel that calls the same
compiled functions as those do, for the common case: a field in use, the deadman held, the tool
on the scan, every value finite. Anything else (a hold, a waiting field, a query beyond the
field's grid) it leaves to the filter's own Python path, which gives the same values
(``tests/test_fixture.py`` compares the two).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from teleop_vf.control.fixture import (
    _AT_OBSTACLE,
    _EDGE_REASON,
    _FORCE,
    _NON_FINITE,
    _OBSTACLE_POINTS,
    _SAMPLE_SIZE,
    _SAMPLED,
    LIMIT_REASONS,
    OBSTACLE_FACETS,
    RISE_DIRECTIONS,
    SCAN_EDGE,
    FixtureConfig,
    FixtureField,
    _law,
    _law_params,
    _sample_kernel,
)
from teleop_vf.control.tool_axis import _axis_step, _lean
from teleop_vf.field.query import QUERY_NEIGHBORS

__all__ = ["STATUS_FIELDS", "STATUS_INDEX", "FixtureStep", "StepLayout"]

#: The entries of the fixture's status, in order. ``region`` is the index of the region name in
#: the field's ``region_names`` (0 free, −1 before the first field); ``reason`` the index in
#: :data:`teleop_vf.control.fixture.LIMIT_REASONS` (−1: no field yet); ``obstacle_steps`` counts
#: the control steps so far with the contact point inside an obstacle; ``retreat`` (0/1) marks a
#: hold that lifts off and ``lift`` (m) how far it has lifted so far. ``stroke`` is the stroke
#: weight applied and ``direction_*`` the unit stroke direction at the contact point (zero
#: without a direction field); ``tilt`` (degrees) and ``target_*`` the orientation field's tilt
#: and unit tool axis there (zero without an orientation field, or with the switch off), and
#: ``tool_axis_error_deg`` the angle of the measured tool axis from it (NaN without the field
#: or the measurement). ``steered_steps`` counts the control steps so far whose command came
#: from a waiting field's sample (out of its forbidden regions and their margin).
STATUS_FIELDS = (
    "region",
    "hold",
    "reason",
    "speed_setpoint",
    "assist",
    "in_obstacle",
    "obstacle_steps",
    "guidance_x",
    "guidance_y",
    "guidance_z",
    "retreat",
    "lift",
    "stroke",
    "direction_x",
    "direction_y",
    "direction_z",
    "tilt",
    "target_x",
    "target_y",
    "target_z",
    "tool_axis_error_deg",
    "steered_steps",
)

#: The index of each entry of the status (:data:`STATUS_FIELDS`).
STATUS_INDEX = {name: i for i, name in enumerate(STATUS_FIELDS)}


class StepLayout:
    """The entries of a step's ``inputs`` (the tool ``x``, the operator ``command``'s linear
    part and the guidance weight ``alpha``, the last ``force`` setpoint, filtered ``normal`` and
    commanded ``axis``, the status's two counters, the measured ``tool_axis``: NaN without one)
    and of its ``out`` (the filter's outputs: ``velocity``, ``force``, ``normal``, ``status``,
    ``hold``, ``axis``)."""

    x, command, alpha, force = slice(0, 3), slice(3, 6), 6, 7
    normal, axis, obstacle_steps, steered_steps = slice(8, 11), slice(11, 14), 14, 15
    tool_axis = slice(16, 19)
    inputs = 19
    out_velocity, out_force, out_normal = slice(0, 3), 3, slice(4, 7)
    out_status = slice(7, 7 + len(STATUS_FIELDS))
    out_hold = 7 + len(STATUS_FIELDS)
    out_axis = slice(out_hold + 1, out_hold + 4)
    out = out_hold + 4


_LAYOUT = StepLayout()
_STATUS, _HOLD, _AXIS = _LAYOUT.out_status.start, _LAYOUT.out_hold, _LAYOUT.out_axis.start
_SCAN_EDGE_CODE = LIMIT_REASONS.index(_EDGE_REASON)
# The per-config constants after the law's params (:func:`_law_params`).
_LAW_PARAMS = len(_law_params(FixtureConfig(), True))
_OFF_SCAN, _DEFAULT_FORCE, _MAX_FORCE, _REGULATE_FORCE, _ORIENTED, _MAX_TILT = range(
    _LAW_PARAMS, _LAW_PARAMS + 6
)
_NORMAL_GAIN, _AXIS_STEP = _LAW_PARAMS + 6, _LAW_PARAMS + 7


class FixtureStep:
    """The fixture filter's common step (see the module docstring), with the filter's normal
    gain (its per-step share of the normal's low-pass filter) and axis step (rad per step)."""

    def __init__(self, normal_gain: float, axis_step: float) -> None:
        self._normal_gain = float(normal_gain)
        self._axis_step = float(axis_step)
        self._field: FixtureField | None = None
        self._field_arrays: tuple = ()
        self._constants: dict[tuple, np.ndarray] = {}
        self._last: tuple = (None, None, None)  # (config, field, constants) of the last step
        self.inputs = np.zeros(_LAYOUT.inputs)
        self.out = np.zeros(_LAYOUT.out)

    def _arrays(self, field: FixtureField) -> tuple:
        """The field's arguments of the kernel (built once per field)."""
        if field is not self._field:
            names = field.region_names
            status_region = np.array([names.index(name) for name in names], np.float64)
            edge = np.array([name == SCAN_EDGE for name in names])
            status_region.setflags(write=False)
            edge.setflags(write=False)
            self._field_arrays = (
                field.sample_arrays,
                field.query.region,
                field.obstacle_region,
                status_region,
                edge,
                field.has_force,
                field.speed_query is not None,
            )
            self._field = field
        return self._field_arrays

    def constants(self, config: FixtureConfig, field: FixtureField) -> np.ndarray:
        """The step's constants for a config and a field's kind (built once per pair)."""
        last = self._last
        if last[0] is config and last[1] is field:
            return last[2]
        oriented = bool(config.orientation and field.orientation_query is not None)
        key = (config, field.has_guidance, oriented)
        constants = self._constants.get(key)
        if constants is None:
            constants = np.concatenate(
                [
                    _law_params(config, field.has_guidance),
                    [
                        config.off_scan_distance,
                        config.default_force,
                        config.max_force,
                        float(config.force_regulation),
                        float(oriented),
                        math.radians(config.max_tilt_deg),
                        self._normal_gain,
                        self._axis_step,
                    ],
                ]
            )
            constants.setflags(write=False)
            self._constants[key] = constants
        self._last = (config, field, constants)
        return constants

    def step(self, field: FixtureField, config: FixtureConfig) -> bool:
        """One step from :attr:`inputs` (:class:`StepLayout`, filled by the caller) into
        :attr:`out`; False, with :attr:`out` undefined, when the case is not the common one."""
        return _fixture_step(
            self.inputs, self.constants(config, field), *self._arrays(field), self.out
        )


@numba.njit(cache=True)
def _fixture_step(
    inputs, constants, sampled, region, obstacle_region, status_region, edge, has_force,
    has_speed, out,
):  # fmt: skip  # pragma: no cover
    """:meth:`FixtureStep.step`: the sample, the law and the filter's state, in one call
    (``sampled``: the field's ``sample_arrays``)."""
    x = inputs[0:3].copy()
    for a in range(3):
        if not np.isfinite(x[a]):
            return False
    obstacle_points = sampled[_OBSTACLE_POINTS]
    idx = np.full(QUERY_NEIGHBORS, -1, np.int64)
    d2 = np.empty(QUERY_NEIGHBORS)
    s = np.empty(_SAMPLE_SIZE)
    facets = np.empty((1 + min(OBSTACLE_FACETS, len(obstacle_points)), 4))
    rise = np.empty((RISE_DIRECTIONS, 4))
    code = _sample_kernel(x, idx, d2, -1, *sampled, s, facets, rise)
    if code != _SAMPLED:
        return False
    y, n = s[0:3].copy(), s[3:6].copy()
    gap = np.sqrt(_sq(x[0] - y[0]) + _sq(x[1] - y[1]) + _sq(x[2] - y[2]))
    if not gap <= constants[_OFF_SCAN]:
        return False
    force = s[_FORCE]
    if (has_force and not np.isfinite(force)) or (has_speed and not np.isfinite(s[10])):
        return False
    i = int(s[27])
    n_facets = int(s[28])
    law = np.empty(12)
    reason = _law(
        inputs[3:6].copy(), n, s[7:10].copy(), s[23:26].copy(), y, s[22],
        facets[:n_facets], s[26], s[10], inputs[6], s[29] > 0.5, s[11:14].copy(), s[14],
        rise, constants, law,
    )  # fmt: skip
    if reason == _NON_FINITE:
        return False
    if (reason == _AT_OBSTACLE[0] or reason == _AT_OBSTACLE[1]) and (
        len(obstacle_points) > 0 and edge[obstacle_region[i]]
    ):
        reason = _SCAN_EDGE_CODE
    setpoint = constants[_DEFAULT_FORCE]
    if constants[_REGULATE_FORCE] > 0.5 and has_force:
        setpoint = force
    # The normal's first-order filter.
    k = constants[_NORMAL_GAIN]
    last_normal = inputs[8:11].copy()
    m = np.empty(3)
    for a in range(3):
        m[a] = last_normal[a] + k * (n[a] - last_normal[a])
    norm = np.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
    for a in range(3):
        m[a] = m[a] / norm
    # The tool axis: toward the orientation field's, rate-limited relative to the surface.
    oriented = constants[_ORIENTED] > 0.5
    tilt = np.radians(s[18]) if oriented else 0.0
    max_tilt = constants[_MAX_TILT]
    lean = s[19:22].copy()
    axis = np.empty(3)
    _axis_step(
        inputs[11:14].copy(), last_normal, m.copy(), tilt, lean, constants[_AXIS_STEP],
        max_tilt, axis,
    )  # fmt: skip
    target = np.zeros(3)
    error = np.nan
    if oriented:
        unit = m / np.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
        _lean(unit, tilt, lean.copy(), max_tilt, target)
        z = inputs[16:19]
        if np.isfinite(z[0]):
            zz = max(np.sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2]), 1e-300)
            cos = (z[0] * target[0] + z[1] * target[1] + z[2] * target[2]) / zz
            error = np.degrees(np.arccos(min(max(cos, -1.0), 1.0)))
    inside = s[29]
    out[0:3] = law[0:3]
    out[3] = min(max(setpoint, 0.0), constants[_MAX_FORCE])
    out[4:7] = m
    st = out[_STATUS : _STATUS + len(STATUS_FIELDS)]
    st[0] = status_region[region[i]]
    st[1] = 0.0  # hold
    st[2] = reason
    st[3] = law[3]  # speed setpoint
    st[4] = law[4]  # assist
    st[5] = inside
    st[6] = inputs[14] + inside
    st[7:10] = law[5:8]  # guidance
    st[10] = 0.0  # retreat
    st[11] = 0.0  # lift
    st[12] = law[8]  # stroke
    st[13:16] = law[9:12]
    st[16] = np.degrees(tilt)
    st[17:20] = target
    st[20] = error
    st[21] = inputs[15]
    out[_HOLD] = 0.0
    out[_AXIS : _AXIS + 3] = axis
    return True


@numba.njit(cache=True, inline="always")
def _sq(v):  # pragma: no cover
    return v * v
