"""The independent safety monitor: :class:`SafetyMonitor` watches the measured arm and tool and
makes protective stops (the rule is :meth:`teleop_vf.control.safety.SafetyCheck.step`)."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from teleop_vf.control.monitor_step import MonitorStep
from teleop_vf.control.safety import CAUSES, LATCH_SIZE, Latch, SafetyCheck, SafetyConfig
from teleop_vf.systems.fixture import OPERATOR_COMMAND, OPERATOR_COMMAND_SIZE

__all__ = ["SAFETY_STATUS_FIELDS", "SafetyMonitor", "safety_status_stops"]

#: ``safety_status``: stopped (0/1), cause (index in CAUSES, −1 none), one counter per cause.
SAFETY_STATUS_FIELDS = ("stopped", "cause", *(f"stops_{c}" for c in CAUSES))

# Discrete state: the latch's vector, then the identity of the field of the last check.
_FIELD = LATCH_SIZE


def safety_status_stops(status: np.ndarray) -> tuple[str | None, dict[str, int]]:
    """The cause of the current stop (None: none) and the stops so far by cause, from a
    ``safety_status`` vector."""
    cause = CAUSES[int(status[1])] if status[0] > 0.5 else None
    return cause, {c: int(n) for c, n in zip(CAUSES, status[2:], strict=True) if n > 0}


class SafetyMonitor(LeafSystem):
    """Input ports: ``iiwa_state`` (2n, measured), ``tool_velocity`` (3, measured tip),
    ``contact_force`` (3, measured), ``tool_position`` (3), ``fixture_field`` (abstract; the
    forbidden regions and the scan's edge, sampled here on its own, not taken from the fixture
    filter) and ``operator_command`` (:class:`OperatorCommandLayout`; its enable re-arms a stop).

    Output ports: ``protective_stop`` (3: active 0/1, cause index, ``config.brake_time``) for
    the controller and
    ``safety_status`` (:data:`SAFETY_STATUS_FIELDS`).

    Every ``config.period`` it checks the measured arm and where the tool lies on the field in
    one compiled call (:class:`teleop_vf.control.monitor_step.MonitorStep`: its rule for the
    forbidden regions, the scan's edge and the distance off the scan; :meth:`SafetyCheck.step`
    for the latch). ``forbidden_regions`` names the regions that count (None: every obstacle
    region but the scan's edge).
    """

    def __init__(
        self,
        config: SafetyConfig,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
        forbidden_regions: tuple[str, ...] | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self._step = MonitorStep(
            SafetyCheck(config, lower, upper, velocity_limit), forbidden_regions
        )
        n = len(lower)
        self._n = n
        self._iiwa_state = self.DeclareVectorInputPort("iiwa_state", 2 * n)
        self._velocity = self.DeclareVectorInputPort("tool_velocity", 3)
        self._force = self.DeclareVectorInputPort("contact_force", 3)
        self._position = self.DeclareVectorInputPort("tool_position", 3)
        self._field = self.DeclareAbstractInputPort("fixture_field", AbstractValue.Make(None))
        self._command = self.DeclareVectorInputPort("operator_command", OPERATOR_COMMAND_SIZE)
        self._state = self.DeclareDiscreteState(np.r_[Latch().to_vector(), 0.0])
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        ticket = {self.discrete_state_ticket(self._state)}
        self.DeclareVectorOutputPort(
            "protective_stop", 3, self.CalcProtectiveStop, prerequisites_of_calc=ticket
        )
        self.DeclareVectorOutputPort(
            "safety_status",
            len(SAFETY_STATUS_FIELDS),
            self.CalcSafetyStatus,
            prerequisites_of_calc=ticket,
        )

    def _update(self, context, discrete_state) -> None:
        old = context.get_discrete_state(self._state).get_value()
        field = self._field.Eval(context)
        # The field's identity (an address, exact in a float) marks the first check on a new one.
        identity = float(id(field)) if field is not None else 0.0
        x = self._iiwa_state.Eval(context)
        n = self._n
        new = discrete_state.get_mutable_value(self._state)
        self._step.step(
            old[:_FIELD],
            field,
            self._position.Eval(context),
            self._velocity.Eval(context),
            self._force.Eval(context),
            x[:n],
            x[n:],
            enable=bool(self._command.Eval(context)[OPERATOR_COMMAND.enable] > 0.5),
            new_field=identity != old[_FIELD],
            out=new[:_FIELD],
        )
        new[_FIELD] = identity

    def CalcProtectiveStop(self, context, output: BasicVector) -> None:
        s = context.get_discrete_state(self._state).get_value()
        output.SetAtIndex(0, s[0])
        output.SetAtIndex(1, s[1])
        output.SetAtIndex(2, self.config.brake_time)

    def CalcSafetyStatus(self, context, output: BasicVector) -> None:
        s = context.get_discrete_state(self._state).get_value()
        output.SetFromVector(np.r_[s[0], s[1], s[4:_FIELD]])
