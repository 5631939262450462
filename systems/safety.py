"""The independent safety monitor: :class:`SafetyMonitor` watches the measured arm and tool and
makes protective stops (the rule is :meth:`teleop_vf.control.safety.SafetyCheck.step`)."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from teleop_vf.control.fixture import SCAN_EDGE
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

    Every ``config.period`` it checks the measured arm (:meth:`SafetyCheck.step`). The tool is in a
    forbidden region when its nearest cloud point is an obstacle point deeper than
    ``region_tolerance`` in the obstacle territory (``FixtureField.obstacle_depth``); off the
    scan when that region is the scan's edge (:data:`SCAN_EDGE`) or the tool is farther than
    ``off_scan_distance`` from the scanned surface. ``forbidden_regions`` names the regions
    that count (None: every obstacle region but the scan's edge).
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
        self._check = SafetyCheck(config, lower, upper, velocity_limit)
        n = len(lower)
        self._n = n
        self._forbidden = None if forbidden_regions is None else frozenset(forbidden_regions)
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

    def _where(self, context, field) -> tuple[bool, bool]:
        """(in a forbidden region, off the scan) at the tool's position."""
        if field is None:
            return False, False
        p = self._position.Eval(context)
        i, y = field.locate(p)  # (the contact point's cell, as the fixture's sample has it)
        region = field.region_names[field.query.region[i]]
        deep = bool(field.obstacle[i]) and field.obstacle_depth[i] > self.config.region_tolerance
        edge = region == SCAN_EDGE
        forbidden = deep and not edge and (self._forbidden is None or region in self._forbidden)
        far = not math.dist(p.tolist(), y.tolist()) <= self.config.off_scan_distance
        return forbidden, (deep and edge) or far

    def _update(self, context, discrete_state) -> None:
        old = context.get_discrete_state(self._state).get_value()
        field = self._field.Eval(context)
        forbidden, off_scan = self._where(context, field)
        # The field's identity (an address, exact in a float) marks the first check on a new one.
        identity = float(id(field)) if field is not None else 0.0
        x = self._iiwa_state.Eval(context)
        n = self._n
        new = discrete_state.get_mutable_value(self._state)
        self._check.step(
            old[:_FIELD],
            self._velocity.Eval(context),
            self._force.Eval(context),
            x[:n],
            x[n:],
            in_forbidden=forbidden,
            off_scan=off_scan,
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
