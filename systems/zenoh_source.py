"""The station's zenoh link inside the simulation.

:class:`ZenohCommandSource` polls a :class:`teleop_vf.link.station_link.StationLink` in a periodic event and
holds the admitted command on the fixture's ``operator_command`` port; :class:`StatePublisher`
publishes the station's state, feedback and diagnostics. Both run on the simulation's thread:
pydrake keeps the GIL inside ``AdvanceTo``, so the link reads ring channels with ``try_recv``
(an empty poll costs well under a microsecond), never callbacks. The link's clock is simulated time.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from teleop_vf.control.fixture import LIMIT_REASONS
from teleop_vf.link.protocol import HOLD_REASONS
from teleop_vf.link.station_link import StationLink
from teleop_vf.systems.fixture import OPERATOR_COMMAND, OPERATOR_COMMAND_SIZE, STATUS_FIELDS
from teleop_vf.systems.safety import SAFETY_STATUS_FIELDS, safety_status_stops

__all__ = ["LINK_STATUS_FIELDS", "StatePublisher", "ZenohCommandSource"]

#: The entries of :class:`ZenohCommandSource`'s ``link_status`` output: the sequence number of
#: the command applied (−1: none yet) and why the link holds, as an index into
#: :data:`teleop_vf.link.protocol.HOLD_REASONS` (−1: it does not hold).
LINK_STATUS_FIELDS = ("seq_applied", "hold_reason")

# The source's discrete state: the operator command, then the link status.
_LINK = slice(OPERATOR_COMMAND_SIZE, OPERATOR_COMMAND_SIZE + len(LINK_STATUS_FIELDS))
_SEQ, _HOLD = OPERATOR_COMMAND_SIZE, OPERATOR_COMMAND_SIZE + 1
_HOLD_CODE = {reason: float(i) for i, reason in enumerate(HOLD_REASONS)}


def _held(reason: str | None) -> np.ndarray:
    value = np.zeros(_HOLD + 1)
    value[OPERATOR_COMMAND.assist] = np.nan
    value[_SEQ] = -1.0
    value[_HOLD] = -1.0 if reason is None else _HOLD_CODE[reason]
    return value


def hold_reason(link_status: np.ndarray) -> str | None:
    """The hold reason of a ``link_status`` value (None: the link passes a command)."""
    code = round(float(link_status[1]))
    return None if code < 0 else HOLD_REASONS[code]


class ZenohCommandSource(LeafSystem):
    """Input ``tool_pose`` (RigidTransform X_WT, to turn tool-frame commands into the world);
    outputs ``operator_command`` (:class:`teleop_vf.systems.fixture.OperatorCommandLayout`, as
    :class:`teleop_vf.systems.fixture.FixtureFilter` takes it): the link's admitted command, or
    zero velocity with the deadman released (enable 0) while the link holds (no command,
    timeout, deadman, operator lost); and ``link_status`` (:data:`LINK_STATUS_FIELDS`), the
    newest poll's outcome, for the state messages.

    Every ``poll_period`` seconds (simulated) a periodic event calls ``link.poll(t)``, which
    only drains ring channels (non-blocking); its outcome is discrete state.
    :meth:`close` closes the link.
    """

    def __init__(self, link: StationLink, poll_period: float = 0.005) -> None:
        super().__init__()
        self._link = link
        self._pose = self.DeclareAbstractInputPort(
            "tool_pose", AbstractValue.Make(RigidTransform())
        )
        self._command = self.DeclareDiscreteState(_held("no_command"))
        self.DeclarePeriodicDiscreteUpdateEvent(poll_period, 0.0, self._poll)
        state = {self.discrete_state_ticket(self._command)}
        self.DeclareVectorOutputPort(
            "operator_command",
            OPERATOR_COMMAND_SIZE,
            self.CalcOperatorCommand,
            prerequisites_of_calc=state,
        )
        self.DeclareVectorOutputPort(
            "link_status",
            len(LINK_STATUS_FIELDS),
            self.CalcLinkStatus,
            prerequisites_of_calc=state,
        )

    @property
    def link(self) -> StationLink:
        return self._link

    def _poll(self, context, discrete_state) -> None:
        command, hold = self._link.poll(context.get_time())
        value = _held(hold)
        # The last applied command's number stays until another is applied.
        value[_SEQ] = context.get_discrete_state(self._command).get_value()[_SEQ]
        if command is not None:
            c = OPERATOR_COMMAND
            linear = np.asarray(command.linear, float)
            angular = np.asarray(command.angular, float)
            if command.frame == "tool":
                R = self._pose.Eval(context).rotation().matrix()
                linear, angular = R @ linear, R @ angular
            value[c.linear], value[c.angular] = linear, angular
            value[c.enable] = 1.0
            value[c.assist] = math.nan if command.assist is None else command.assist
            value[_SEQ] = command.seq
        discrete_state.set_value(self._command, value)

    def CalcOperatorCommand(self, context, output: BasicVector) -> None:
        value = context.get_discrete_state(self._command).get_value()
        output.SetFromVector(value[:OPERATOR_COMMAND_SIZE])

    def CalcLinkStatus(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._command).get_value()[_LINK])

    def close(self) -> None:
        """Close the link (undeclares its subscribers and publishers; the session stays)."""
        self._link.close()


class StatePublisher(LeafSystem):
    """Publishes the station's ``state`` every ``state_period`` (50 Hz by default) and
    ``feedback`` with it, and ``diag`` every ``diag_period`` seconds, simulated time.

    Input ports: ``tool_position``, ``tool_velocity``, ``contact_force`` (3 each),
    ``normal_force``, ``in_contact``, ``force_setpoint`` (1 each), ``fixture_status``
    (:data:`teleop_vf.systems.fixture.STATUS_FIELDS`), ``link_status`` (the applied sequence
    number and the link's hold reason, :data:`LINK_STATUS_FIELDS`) and ``fixture_field`` (for
    region names); ``safety_status`` (optional: the safety monitor's,
    :data:`teleop_vf.systems.safety.SAFETY_STATUS_FIELDS`). Beyond the protocol's fields,
    ``state`` carries ``retreat`` (a hold that lifts the tool off, ``on_hold: retreat``),
    ``direction`` (the stroke's unit direction at the contact point, zero without a direction
    field), ``tool_axis_error_deg`` (the tool axis' angle from the orientation field's, null
    without one) and ``protective_stop`` (the monitor's stop: then ``hold_reason`` is its cause, before the link's
    and the fixture's reasons); ``diag`` carries ``protective_stops`` ({cause: count}).
    """

    def __init__(
        self,
        link: StationLink,
        state_period: float = 0.02,
        diag_period: float = 1.0,
    ) -> None:
        super().__init__()
        self._link = link
        self._ports = {}
        for name, size in (
            ("tool_position", 3),
            ("tool_velocity", 3),
            ("contact_force", 3),
            ("normal_force", 1),
            ("in_contact", 1),
            ("force_setpoint", 1),
            ("fixture_status", len(STATUS_FIELDS)),
            ("link_status", len(LINK_STATUS_FIELDS)),
        ):
            self._ports[name] = self.DeclareVectorInputPort(name, size)
        self._field = self.DeclareAbstractInputPort("fixture_field", AbstractValue.Make(None))
        self._safety = self.DeclareVectorInputPort("safety_status", len(SAFETY_STATUS_FIELDS))
        self.DeclarePeriodicPublishEvent(state_period, 0.0, self._publish_state)
        self.DeclarePeriodicPublishEvent(diag_period, 0.0, self._publish_diag)

    def _publish_state(self, context) -> None:
        get = {name: port.Eval(context) for name, port in self._ports.items()}
        status = dict(zip(STATUS_FIELDS, get["fixture_status"], strict=True))
        field = self._field.Eval(context)
        region = int(status["region"])
        name = field.region_names[region] if field is not None and region >= 0 else None
        hold = hold_reason(get["link_status"])
        reason = int(status["reason"])
        if hold is None and status["hold"] > 0.5:
            hold = LIMIT_REASONS[reason] if reason >= 0 else "no_field"
        self._link.set_diag(
            fixture_steps={
                "in_obstacle": int(status["obstacle_steps"]),
                "steered_by_waiting_field": int(status["steered_steps"]),
            }
        )
        stop = None
        if self._safety.HasValue(context):
            stop, stops = safety_status_stops(self._safety.Eval(context))
            self._link.set_diag(protective_stops=stops)
            hold = stop or hold
        t = context.get_time()
        self._link.publish_state(
            {
                "t": t,
                "seq_applied": int(get["link_status"][0]),
                "tool_position": get["tool_position"].tolist(),
                "tool_velocity": get["tool_velocity"].tolist(),
                "contact": bool(get["in_contact"][0] > 0.5),
                "normal_force": float(get["normal_force"][0]),
                # 0 during a retreat (the controller's port carries a negative setpoint then).
                "force_setpoint": max(float(get["force_setpoint"][0]), 0.0),
                "speed_setpoint": float(status["speed_setpoint"]),
                "region": name,
                "guidance": [status["guidance_x"], status["guidance_y"], status["guidance_z"]],
                "hold": hold is not None,
                "hold_reason": hold,
                "retreat": bool(status["retreat"] > 0.5),
                "direction": [status["direction_x"], status["direction_y"], status["direction_z"]],
                "tool_axis_error_deg": float(status["tool_axis_error_deg"]),
                "protective_stop": stop is not None,
            }
        )
        self._link.publish_feedback(
            {"t": t, "force": get["contact_force"].tolist(), "torque": [0.0, 0.0, 0.0]}
        )

    def _publish_diag(self, context) -> None:
        self._link.publish_diag(context.get_time())
