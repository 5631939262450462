"""A scripted operator on the fixture's ``operator_command`` port, where a zenoh link would feed
it: the scenario's timed twists and assist timeline, or an operator script, played in C++."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from teleop_vf.control.schedule import SetpointSchedule
from teleop_vf.systems.fixture import OPERATOR_COMMAND, OPERATOR_COMMAND_SIZE

__all__ = ["ScriptedOperator"]


class ScriptedOperator(Diagram):
    """A scripted operator on the fixture's ``operator_command`` port (the port a zenoh link
    feeds): the schedule's timed twists as the linear command, no angular command, and from a
    timeline of (t, assist, enable) knots the guidance weight (negative: the fixture's default,
    sent as NaN) and the deadman (piecewise constant; before the first knot: enabled, default
    assist). Output ``operator_command`` (:class:`~teleop_vf.systems.fixture.OperatorCommandLayout`)
    depends on time only.

    The script is a zero-order hold played by Drake's ``TrajectorySource``, so the output is
    evaluated in C++ at every control step, not by a Python call.
    """

    def __init__(self, schedule: SetpointSchedule, assist=()) -> None:
        super().__init__()
        knots = sorted(assist, key=lambda k: k[0])
        self._assist_times = np.array([k[0] for k in knots], float)
        self._assist = np.array([np.nan if k[1] < 0 else k[1] for k in knots], float)
        self._enable = np.array([float(k[2]) for k in knots], float)
        self._schedule = schedule
        times = np.union1d(schedule.twist_times, self._assist_times)
        first = min(0.0, float(times[0])) if len(times) else 0.0
        # A knot before the script (its value: no command yet) and one after its last change,
        # which a zero-order hold needs to hold the last value.
        breaks = np.concatenate([[first - 1.0], times, [(times[-1] if len(times) else 0) + 1.0]])
        values = np.column_stack([self.command(t) for t in breaks[:-1]])
        values = np.column_stack([values, values[:, -1]])
        builder = DiagramBuilder()
        source = builder.AddNamedSystem(
            "script", TrajectorySource(PiecewisePolynomial.ZeroOrderHold(breaks, values))
        )
        builder.ExportOutput(source.get_output_port(), "operator_command")
        builder.BuildInto(self)

    def command(self, t: float) -> np.ndarray:
        """The ``operator_command`` value at time t."""
        value = np.zeros(OPERATOR_COMMAND_SIZE)
        c = OPERATOR_COMMAND
        value[c.linear] = self._schedule.velocity(t)
        value[c.enable], value[c.assist] = 1.0, np.nan
        i = int(np.searchsorted(self._assist_times, t, side="right")) - 1
        if i >= 0:
            value[c.enable], value[c.assist] = self._enable[i], self._assist[i]
        return value
