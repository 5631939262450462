"""The controller's setpoints from a timed schedule, for the station without a fixture.

:class:`SetpointScheduleSource` drives the controller's command inputs directly: the velocity
and force come from a :class:`teleop_vf.control.schedule.SetpointSchedule`, the surface normal
from the nearest vertices of the known object mesh
(:class:`teleop_vf.field.mesh.SurfaceNormalLookup`).
"""

from __future__ import annotations

from pydrake.systems.framework import BasicVector, LeafSystem

from teleop_vf.control.schedule import SetpointSchedule
from teleop_vf.field.mesh import SurfaceNormalLookup

__all__ = ["SetpointScheduleSource"]


class SetpointScheduleSource(LeafSystem):
    """Input ``tool_position`` (3, world); outputs ``tool_velocity_command`` (3, m/s, world),
    ``force_setpoint`` (1, N) and ``surface_normal`` (3, unit, world: the mesh normal at the
    tool).

    The normal is looked up at initialisation and then every ``normal_period`` seconds (the
    tool moves a fraction of a millimetre in 10 ms, and the controller filters the normal).
    """

    def __init__(
        self,
        schedule: SetpointSchedule,
        normals: SurfaceNormalLookup,
        normal_period: float = 0.01,
    ) -> None:
        super().__init__()
        self._schedule = schedule
        self._normals = normals
        self._tool_position = self.DeclareVectorInputPort("tool_position", 3)
        self._normal = self.DeclareDiscreteState(3)
        self.DeclareInitializationDiscreteUpdateEvent(self._look_up)
        self.DeclarePeriodicDiscreteUpdateEvent(normal_period, 0.0, self._look_up)
        time_only = {self.time_ticket()}
        self.DeclareVectorOutputPort(
            "tool_velocity_command",
            3,
            self.CalcToolVelocityCommand,
            prerequisites_of_calc=time_only,
        )
        self.DeclareVectorOutputPort(
            "force_setpoint", 1, self.CalcForceSetpoint, prerequisites_of_calc=time_only
        )
        self.DeclareVectorOutputPort(
            "surface_normal",
            3,
            self.CalcSurfaceNormal,
            prerequisites_of_calc={self.discrete_state_ticket(self._normal)},
        )

    def _look_up(self, context, discrete_state) -> None:
        discrete_state.set_value(self._normal, self._normals(self._tool_position.Eval(context)))

    def CalcToolVelocityCommand(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._schedule.velocity(context.get_time()))

    def CalcForceSetpoint(self, context, output: BasicVector) -> None:
        output.SetAtIndex(0, self._schedule.force(context.get_time()))

    def CalcSurfaceNormal(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._normal).get_value())
