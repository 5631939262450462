"""The virtual fixture between the operator and the controller.

:class:`FixtureFilter` samples the current :class:`teleop_vf.control.fixture.FixtureField` at the tool's
position and passes the operator's command through :func:`teleop_vf.control.fixture.filter_command`
once per control period, and turns the tool axis it commands toward an orientation field's
(:func:`teleop_vf.control.tool_axis.step_tool_axis`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from teleop_vf.control.admittance import RETREAT_SETPOINT
from teleop_vf.control.fixture import LIMIT_REASONS, FixtureConfig, filter_command, within_walls
from teleop_vf.control.fixture_step import STATUS_FIELDS, STATUS_INDEX, FixtureStep, StepLayout
from teleop_vf.control.tool_axis import lean_axis, step_tool_axis

__all__ = [
    "OPERATOR_COMMAND",
    "OPERATOR_COMMAND_SIZE",
    "OVERRIDE_FIELDS",
    "STATUS_FIELDS",
    "STATUS_INDEX",
    "FixtureFilter",
    "OperatorCommandLayout",
    "no_overrides",
]


class OperatorCommandLayout:
    """Entries of the ``operator_command`` vector: ``linear`` (3, m/s, world), ``angular``
    (3, rad/s, world), ``enable`` (the deadman, 0/1) and ``assist`` (α; NaN: the fixture's
    default)."""

    linear = slice(0, 3)
    angular = slice(3, 6)
    enable = 6
    assist = 7
    size = 8


OPERATOR_COMMAND = OperatorCommandLayout()
OPERATOR_COMMAND_SIZE = OPERATOR_COMMAND.size

#: The entries of the ``fixture_overrides`` input, in order: ``assist``, a guidance weight α
#: that replaces the operator's (clipped to [0, 1]; NaN or negative: the operator's own, else
#: the scenario's), and the fixture's switches (:class:`teleop_vf.control.fixture.FixtureConfig`):
#: above 0.5 on, else off, NaN the scenario's.
OVERRIDE_FIELDS = (
    "assist",
    "force_regulation",
    "speed_regulation",
    "guidance",
    "forbidden",
    "stroke",
    "orientation",
)
_SWITCHES = OVERRIDE_FIELDS[1:]


def no_overrides() -> np.ndarray:
    """A ``fixture_overrides`` value that changes nothing (all NaN)."""
    return np.full(len(OVERRIDE_FIELDS), math.nan)


_STEP = StepLayout()
_LIMIT_CODE = {reason: float(i) for i, reason in enumerate(LIMIT_REASONS)}
_ZERO3 = np.zeros(3)


# Discrete state layout: velocity, force setpoint, normal, then the status.
_V, _F, _N, _STATUS = slice(0, 3), 3, slice(4, 7), slice(7, 7 + len(STATUS_FIELDS))
_SIZE = 7 + len(STATUS_FIELDS)
_S = {name: 7 + i for i, name in enumerate(STATUS_FIELDS)}


class FixtureFilter(LeafSystem):
    """Input ports:
      - ``operator_command`` (:class:`OperatorCommandLayout`);
      - ``tool_position`` (3, world): the tool tip, taken as the contact point;
      - ``fixture_field`` (abstract FixtureField or None);
      - ``fixture_overrides`` (:data:`OVERRIDE_FIELDS`; optional: unconnected, nothing is
        overridden), read at every control step, e.g. from Meshcat's sliders
        (:class:`teleop_vf.systems.visualization.MeshcatFixtureControls`);
      - ``tool_axis`` (3, optional): the measured tool axis, for ``tool_axis_error_deg``;
      - ``waiting_field`` (abstract FixtureField or None; optional): a newer field that waits
        because it would put the tool inside a forbidden region
        (:class:`teleop_vf.systems.fields.FieldComputation`). While the tool is inside one of
        its forbidden regions or within ``config.obstacle_margin`` of one, and not inside one
        of the field in use, the command comes from the waiting field's sample: its walls lead
        the tool out of the region at the escape speed and on to the margin, so that the next
        field is taken with the tool clear. The status reports the field in use.

    Output ports (held between updates, so one period of delay and no algebraic loop):
      - ``tool_velocity_command`` (3, m/s, world), ``force_setpoint`` (1, N;
        :data:`teleop_vf.control.admittance.RETREAT_SETPOINT` during a retreat hold, which the controller
        takes as "lift off along the command"), ``surface_normal`` (3, the cloud's normal at the
        contact point), ``hold`` (1: 1 while the fixture holds, so the controller holds the
        tip where the hold began) and ``tool_axis_command`` (3, unit: the tool axis to track,
        against ``surface_normal``) for the controller;
      - ``fixture_status`` (:data:`STATUS_FIELDS`).

    The common step (a field in use and no waiting one, the deadman held, the tool on the
    scan, every value finite) runs in one compiled call (:class:`FixtureStep`, which calls the
    same compiled functions); every other, or every step with ``compiled=False``, in Python,
    with the same values.

    A tool farther than ``config.off_scan_distance`` from its contact point (the sample's
    surface point) holds with reason ``off_scan``: it is off the surface the camera saw.

    The normal sent on is the cloud's, low-pass filtered with ``normal_time_constant`` (s; the
    nearest cloud point's normal jumps by a few degrees from point to point on a noisy scan, and
    every jump would jolt the tool). The tool axis commanded is the orientation field's at the
    contact point, turned at most ``config.axis_rate_deg`` per second relative to the surface
    and kept within ``config.max_tilt_deg`` of −n; without the field (or with the switch off) it
    returns to −n at that rate and then stays there. Without a field (before the first cloud is
    processed) it
    holds: zero velocity,
    ``config.default_force`` and ``initial_normal`` (never a retreat: the tool has not touched
    anything yet). The last force setpoint and a retreat's lift are state, so a hold keeps the
    one and a retreat ends at ``config.retreat_distance``.
    """

    def __init__(
        self,
        config: FixtureConfig | None = None,
        initial_normal=(0.0, 0.0, 1.0),
        normal_time_constant: float = 0.03,
        compiled: bool = True,
    ) -> None:
        super().__init__()
        self._config = config or FixtureConfig()
        self._compiled = bool(compiled)
        if not normal_time_constant >= 0:
            raise ValueError("normal_time_constant must not be negative")
        self._normal_gain = min(1.0, self._config.control_period / max(normal_time_constant, 1e-12))
        self._command = self.DeclareVectorInputPort("operator_command", OPERATOR_COMMAND_SIZE)
        self._tool_position = self.DeclareVectorInputPort("tool_position", 3)
        self._field = self.DeclareAbstractInputPort("fixture_field", AbstractValue.Make(None))
        self._overrides = self.DeclareVectorInputPort("fixture_overrides", len(OVERRIDE_FIELDS))
        self._tool_axis = self.DeclareVectorInputPort("tool_axis", 3)
        self._waiting = self.DeclareAbstractInputPort("waiting_field", AbstractValue.Make(None))
        self._axis_step = math.radians(self._config.axis_rate_deg) * self._config.control_period
        self._step = FixtureStep(self._normal_gain, self._axis_step)
        self._configs: dict[tuple, FixtureConfig] = {}
        self._by_bytes: dict[bytes, FixtureConfig] = {}
        initial = np.zeros(_SIZE)
        initial[_F] = self._config.default_force
        n = np.asarray(initial_normal, float)
        initial[_N] = n / np.linalg.norm(n)
        initial[_S["region"]] = -1.0  # none
        initial[_S["hold"]] = 1.0
        initial[_S["reason"]] = -1.0  # no field
        initial[_S["tool_axis_error_deg"]] = math.nan
        # One state group per output, so that the outputs are state output ports (read without
        # a Python call); the update writes all six (``hold`` repeats the status's).
        self._groups = [
            self.DeclareDiscreteState(initial[part])
            for part in (_V, slice(_F, _F + 1), _N, _STATUS, slice(_S["hold"], _S["hold"] + 1))
        ]
        self._groups.append(self.DeclareDiscreteState(-initial[_N]))  # the commanded tool axis
        self.DeclarePeriodicDiscreteUpdateEvent(self._config.control_period, 0.0, self._update)
        for name, group in zip(
            (
                "tool_velocity_command",
                "force_setpoint",
                "surface_normal",
                "fixture_status",
                "hold",
                "tool_axis_command",
            ),
            self._groups,
            strict=True,
        ):
            self.DeclareStateOutputPort(name, group)

    @property
    def config(self) -> FixtureConfig:
        return self._config

    def _overridden(self, overrides: np.ndarray) -> FixtureConfig:
        """The scenario's config with the switches of ``overrides`` (one per combination)."""
        raw = overrides[1:].tobytes()
        config = self._by_bytes.get(raw)
        if config is not None:
            return config
        key = tuple(None if math.isnan(v) else bool(v > 0.5) for v in overrides[1:].tolist())
        config = self._configs.get(key)
        if config is None:
            changes = {k: v for k, v in zip(_SWITCHES, key, strict=True) if v is not None}
            config = dataclasses.replace(self._config, **changes)
            self._configs[key] = config
        if len(self._by_bytes) < 64:  # the sliders' values: a handful
            self._by_bytes[raw] = config
        return config

    def _update(self, context, discrete_state) -> None:
        # (discrete_state holds the current state on entry: a step without a field keeps it.)
        field = self._field.Eval(context)
        if field is None:
            return
        command = self._command.Eval(context)
        x = self._tool_position.Eval(context)
        alpha = float(command[OPERATOR_COMMAND.assist])
        assist = None if math.isnan(alpha) else alpha
        config = self._config
        if self._overrides.HasValue(context):
            overrides = self._overrides.Eval(context)
            config = self._overridden(overrides)
            alpha = float(overrides[0])
            if alpha >= 0.0:  # (False for NaN)
                assist = min(alpha, 1.0)
        waiting = self._waiting.Eval(context) if self._waiting.HasValue(context) else None
        if self._compiled and waiting is None and command[OPERATOR_COMMAND.enable] > 0.5:
            if self._compiled_update(context, discrete_state, field, command, x, config, assist):
                return
        self._python_update(context, discrete_state, field, command, x, config, assist, waiting)

    def _compiled_update(self, context, discrete_state, field, command, x, config, assist) -> bool:
        """The common step in one compiled call (:class:`FixtureStep`); False when it is not
        the common one, with nothing written."""
        velocity, force, normal, status, hold, axis = self._groups
        state = context.get_discrete_state()
        step, layout = self._step, _STEP
        inputs = step.inputs
        inputs[layout.x] = x
        inputs[layout.command] = command[OPERATOR_COMMAND.linear]
        inputs[layout.alpha] = config.assist if assist is None else assist
        inputs[layout.force] = state.get_vector(force).get_value()[0]
        inputs[layout.normal] = state.get_vector(normal).get_value()
        inputs[layout.axis] = state.get_vector(axis).get_value()
        old = state.get_vector(status).get_value()
        inputs[layout.obstacle_steps] = old[STATUS_INDEX["obstacle_steps"]]
        inputs[layout.steered_steps] = old[STATUS_INDEX["steered_steps"]]
        measured = self._tool_axis.HasValue(context)
        inputs[layout.tool_axis] = self._tool_axis.Eval(context) if measured else math.nan
        if not step.step(field, config):
            return False
        out = step.out
        discrete_state.set_value(velocity, out[layout.out_velocity])
        discrete_state.get_mutable_value(force)[0] = out[layout.out_force]
        discrete_state.set_value(normal, out[layout.out_normal])
        discrete_state.set_value(status, out[layout.out_status])
        discrete_state.get_mutable_value(hold)[0] = out[layout.out_hold]
        discrete_state.set_value(axis, out[layout.out_axis])
        return True

    def _python_update(
        self, context, discrete_state, field, command, x, config, assist, waiting
    ) -> None:
        """The step in Python: every case (holds, a waiting field, …)."""
        velocity, force, normal, status, hold, axis = self._groups
        state = context.get_discrete_state()
        old = state.get_vector(status).get_value()  # (read-only views of the context's)
        last_normal = state.get_vector(normal).get_value()
        here = field.sample(x)  # (the field in use's, which the status reports)
        sample, region = here, None  # (region: here's, where the waiting field's sample steers)
        if waiting is not None and not here.in_obstacle:
            ahead = waiting.sample(x)
            if ahead.in_obstacle or ahead.obstacle_distance < config.obstacle_margin:
                sample, region = ahead, here.region
        out = filter_command(
            command[OPERATOR_COMMAND.linear],
            sample,
            config,
            assist=assist,
            enabled=bool(command[OPERATOR_COMMAND.enable] > 0.5),
            last_force=float(state.get_vector(force).get_value()[0]),
            lift=float(old[STATUS_INDEX["lift"]]),
            gap=math.dist(x.tolist(), sample.point.tolist()),
        )
        if region is not None:
            # Steered by the waiting field's walls, the command keeps to the field in use's
            # walls too: the tool stays out of both fields' forbidden regions.
            out = within_walls(out, here, config, gap=math.dist(x.tolist(), here.point.tolist()))
        # The normal's first-order filter, on floats.
        k = self._normal_gain
        m, n = last_normal.tolist(), sample.normal.tolist()
        m = [a + k * (b - a) for a, b in zip(m, n, strict=True)]
        norm = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
        m = np.array(m) / norm
        inside = float(sample.in_obstacle and region is None)
        # The tool axis: toward the orientation field's, rate-limited relative to the surface.
        oriented = config.orientation and field.orientation_query is not None
        tilt = math.radians(sample.tilt) if oriented else 0.0
        max_tilt = math.radians(config.max_tilt_deg)
        axis_command = step_tool_axis(
            state.get_vector(axis).get_value(),
            last_normal,
            m,
            tilt,
            sample.tilt_direction,
            self._axis_step,
            max_tilt,
        )
        target = lean_axis(m, tilt, sample.tilt_direction, max_tilt) if oriented else _ZERO3
        error = math.nan
        if oriented and self._tool_axis.HasValue(context):
            z = self._tool_axis.Eval(context)
            cos = float(z @ target) / max(float(np.linalg.norm(z)), 1e-300)
            error = math.degrees(math.acos(min(max(cos, -1.0), 1.0)))
        discrete_state.set_value(velocity, out.velocity)
        discrete_state.get_mutable_value(force)[0] = (
            RETREAT_SETPOINT if out.retreat else out.force_setpoint
        )
        discrete_state.set_value(normal, m)
        discrete_state.set_value(axis, axis_command)
        discrete_state.get_mutable_value(status)[:] = (
            float(field.region_names.index(out.region if region is None else region)),
            float(out.hold),
            _LIMIT_CODE[out.reason],
            out.speed_setpoint,
            out.assist,
            inside,
            old[STATUS_INDEX["obstacle_steps"]] + inside,
            *out.guidance.tolist(),
            float(out.retreat),
            out.lift,
            out.stroke,
            *out.direction.tolist(),
            math.degrees(tilt),
            *target.tolist(),
            error,
            old[STATUS_INDEX["steered_steps"]] + (region is not None),
        )
        discrete_state.get_mutable_value(hold)[0] = float(out.hold)
