"""The iiwa's hybrid force/motion controller and the tool's contact-force sensor.

:class:`HybridForceMotionController` runs :class:`teleop_vf.control.admittance.HybridForceMotionLaw` in a
periodic discrete update (every ``time_step``, the control period) and drives the plant's in-plant joint PD
(``iiwa_desired_state``) with gravity feed-forward on the actuation input
(``iiwa_feedforward_torque``). :class:`ContactForceSensor` sums the contact forces on the tool from
the plant's ``contact_results``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults, MultibodyPlant
from pydrake.multibody.tree import (
    BodyIndex,
    Frame,
    JacobianWrtVariable,
    ModelInstanceIndex,
)
from pydrake.systems.framework import BasicVector, LeafSystem

from teleop_vf.control.admittance import CONTACT, AdmittanceGains, HybridForceMotionLaw
from teleop_vf.control.control_step import MEASURED, ControlStep
from teleop_vf.control.kinematics import SerialChain, tool_force_from_joint_torques

__all__ = ["ContactForceSensor", "HybridForceMotionController", "serial_chain"]


def serial_chain(
    plant: MultibodyPlant, frame: Frame, model_instance: ModelInstanceIndex
) -> SerialChain | None:
    """``frame``'s kinematics as a :class:`teleop_vf.control.kinematics.SerialChain` in ``model_instance``'s
    positions, when the plant's only moving joints are that instance's revolute joints and they
    chain ``frame`` to the world (welds allowed), checked against the plant at random
    configurations; else None."""
    n = plant.num_positions()
    if plant.num_velocities() != n or plant.num_positions(model_instance) != n:
        return None
    order = plant.GetPositionsFromArray(model_instance, np.arange(n, dtype=float)).astype(int)
    rank = {int(start): i for i, start in enumerate(order)}
    elements = []  # (fixed transform, axis, q index) from the tip down to the world
    pending = frame.GetFixedPoseInBodyFrame().GetAsMatrix4()
    body = frame.body()
    child_of = {plant.get_joint(j).child_body().index(): j for j in plant.GetJointIndices()}
    while body.index() != plant.world_body().index():
        joint = plant.get_joint(child_of[body.index()])
        X_MC = joint.frame_on_child().GetFixedPoseInBodyFrame().inverse().GetAsMatrix4()
        X_PF = joint.frame_on_parent().GetFixedPoseInBodyFrame().GetAsMatrix4()
        if joint.num_positions() == 0:
            pending = X_PF @ joint.X_FM().GetAsMatrix4() @ X_MC @ pending
        elif joint.type_name() == "revolute":
            elements.append((X_MC @ pending, joint.revolute_axis(), rank[joint.position_start()]))
            pending = X_PF
        else:
            return None
        body = joint.parent_body()
    if len(elements) != n:
        return None
    # Element k: the fixed part before joint k (base first), then its rotation.
    fixed = [pending]
    for k in range(n - 1, 0, -1):
        fixed.append(elements[k][0])
    chain = SerialChain(
        fixed=np.array(fixed),
        axes=np.array([e[1] for e in elements[::-1]], float),
        q_index=np.array([e[2] for e in elements[::-1]], np.int64),
        tip=elements[0][0],
    )
    context = plant.CreateDefaultContext()
    world = plant.world_frame()
    rng = np.random.default_rng(0)
    low, high = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    for _ in range(5):
        q = rng.uniform(np.maximum(low, -3.0), np.minimum(high, 3.0))
        plant.SetPositions(context, model_instance, q)
        J = np.empty((6, n))
        p, z, _ = chain.kinematics(q, J)
        X = frame.CalcPoseInWorld(context)
        J_plant = plant.CalcJacobianSpatialVelocity(
            context, JacobianWrtVariable.kV, frame, np.zeros(3), world, world
        )[:, order]
        if not (
            np.allclose(p, X.translation(), atol=1e-9)
            and np.allclose(z, X.rotation().matrix()[:, 2], atol=1e-9)
            and np.allclose(J, J_plant, atol=1e-9)
        ):
            return None
    return chain


class HybridForceMotionController(LeafSystem):
    """Motion along the surface with force regulation along its normal (admittance, diff-IK).

    Input ports:
      - ``iiwa_state`` (2n): measured [q, v] of the arm.
      - ``tool_velocity_command`` (3): tangential tool-tip velocity, world, m/s.
      - ``force_setpoint`` (1): normal force to hold, N; negative (e.g.
        :data:`teleop_vf.control.admittance.RETREAT_SETPOINT`): lift off along the outward part of the
        velocity command, never approaching nor pressing (see :mod:`teleop_vf.control.admittance`).
      - ``surface_normal`` (3): outward surface normal at the contact point, world.
      - ``hold`` (1, optional; unconnected: never): above 0.5 the law holds the tip where the
        hold began (the fixture's hold, see :mod:`teleop_vf.control.admittance`).
      - ``tool_axis_command`` (3, optional; unconnected or zero: −n): the unit tool axis to
        track, against ``surface_normal`` (an orientation fixture's).
      - ``protective_stop`` (3, optional; unconnected: never): [active, cause, brake time (s)]
        from a safety monitor. While active the law is left alone: the joint setpoint follows
        the measured arm with the lag it had, ramped out over the brake time (the joint PD
        damps the arm to rest and lets go of the pressing force gradually), then holds that
        configuration (a category-2 stop); the law restarts from rest (approaching, nothing
        stored) when the stop ends.
      - ``contact_force`` (3): measured force on the tool from the surface, world, N; or,
        with ``contact_input="joint_torques"``, ``contact_joint_torques`` (n): the arm's joint
        torques due to contact (the plant's generalized contact forces of ``iiwa``), from
        which each step recovers that force (:func:`teleop_vf.control.kinematics.tool_force_from_joint_torques`,
        at the measured q), as a torque-sensing arm does.

    Output ports:
      - ``iiwa_desired_state`` (2n): [q_d, v_d] for the plant's joint PD.
      - ``iiwa_feedforward_torque`` (n): gravity compensation for the actuation input.
      - ``tool_pose`` (RigidTransform X_WT), ``tool_position`` (3), ``tool_velocity`` (3),
        ``tool_axis`` (3, unit: the frame's z): the measured pose, tip velocity and axis of
        ``tool_frame``.
      - ``normal_force`` (1): measured force along the (filtered) normal, N; positive presses.
      - ``in_contact`` (1): 1 while regulating force, 0 while approaching or retreating.
      - with ``contact_input="joint_torques"``, ``contact_force`` (3): the force recovered at
        the last step (a state output: no Python call when read).

    ``plant`` is the simulated plant; only its kinematics and gravity are used, in two scratch
    contexts of the controller's own (so one simulation at a time may use a controller).
    ``gravity_feedforward`` false leaves the feed-forward torque zero, for a plant that
    compensates the arm's gravity itself (the station's: see
    :func:`teleop_vf.diagrams.models.compensate_gravity`).
    ``tool_frame`` is the tip frame whose z axis is the tool axis. The null-space posture
    defaults to the plant's default positions of ``iiwa``; the joint limits are the plant's.

    The station's controller (the arm a serial chain, ``contact_input="joint_torques"``, no
    gravity feed-forward) runs each period in one compiled call
    (:class:`teleop_vf.control.control_step.ControlStep`) and stores the measured outputs
    ``tool_position``, ``tool_velocity``, ``tool_axis``, ``normal_force``, ``in_contact`` and
    ``contact_force`` as state: state output ports, read without a Python call, holding the
    values measured at the last control step (at most one period old). Otherwise they are
    computed from the current state when read.
    """

    def __init__(
        self,
        plant: MultibodyPlant,
        iiwa: ModelInstanceIndex,
        tool_frame: Frame,
        gains: AdmittanceGains | None = None,
        time_step: float = 1e-3,
        gravity_feedforward: bool = True,
        contact_input: Literal["force", "joint_torques"] = "force",
    ) -> None:
        super().__init__()
        if contact_input not in ("force", "joint_torques"):
            raise ValueError(f"contact_input must be force or joint_torques, got {contact_input!r}")
        self._from_torques = contact_input == "joint_torques"
        self._gravity = bool(gravity_feedforward)
        self._plant = plant
        self._iiwa = iiwa
        self._frame = tool_frame
        self._world = plant.world_frame()
        n = plant.num_positions(iiwa)
        if plant.num_velocities(iiwa) != n:
            raise ValueError("the arm must have as many velocities as positions")
        self._n = n
        self._context = plant.CreateDefaultContext()  # kinematics at q_d
        self._measured = plant.CreateDefaultContext()  # kinematics at the measured q
        # Columns of the arm's velocities in the plant's Jacobian (all of them if only the arm moves).
        v_start = [
            plant.get_joint(j).velocity_start()
            for j in plant.GetJointIndices(iiwa)
            if plant.get_joint(j).num_velocities() > 0
        ]
        self._columns = None if plant.num_velocities() == n else np.asarray(v_start)
        q_lower = plant.GetPositionLowerLimits()
        q_upper = plant.GetPositionUpperLimits()
        v_upper = plant.GetVelocityUpperLimits()
        q_index = np.asarray(
            [
                plant.get_joint(j).position_start()
                for j in plant.GetJointIndices(iiwa)
                if plant.get_joint(j).num_positions() > 0
            ]
        )
        posture = plant.GetDefaultPositions(iiwa)
        self.law = HybridForceMotionLaw(
            gains or AdmittanceGains(),
            q_lower[q_index],
            q_upper[q_index],
            v_upper[np.asarray(v_start)],
            time_step,
            posture=posture,
        )
        s = self.law.layout
        self._layout = s
        self._zero3 = np.zeros(3)
        self._tip_and_axis = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
        self._zero_torque = np.zeros(plant.num_velocities())
        # The arm's kinematics in one compiled call when the plant is a plain serial chain
        # (instead of three calls into the plant every step).
        self._chain = serial_chain(plant, tool_frame, iiwa)
        self._J = np.empty((6, n))
        self._J_measured = np.empty((6, n))
        # The whole step in one compiled call, its measured outputs stored as state, when the
        # arm is a plain chain sensed through its joint torques with gravity compensated by
        # the plant (the station's controller).
        self._compiled = (
            ControlStep(self.law, self._chain)
            if self._chain is not None and self._from_torques and not self._gravity
            else None
        )

        self._iiwa_state = self.DeclareVectorInputPort("iiwa_state", 2 * n)
        self._hold = self.DeclareVectorInputPort("hold", 1)
        self._axis_command = self.DeclareVectorInputPort("tool_axis_command", 3)
        self._stop = self.DeclareVectorInputPort("protective_stop", 3)
        self._velocity_command = self.DeclareVectorInputPort("tool_velocity_command", 3)
        self._force_setpoint = self.DeclareVectorInputPort("force_setpoint", 1)
        self._surface_normal = self.DeclareVectorInputPort("surface_normal", 3)
        if self._from_torques:
            self._contact_torques = self.DeclareVectorInputPort("contact_joint_torques", n)
            self._force = self.DeclareDiscreteState(3)
        else:
            self._contact_force = self.DeclareVectorInputPort("contact_force", 3)
        if self._compiled is not None:
            # The measured values of the last step, one state group per output port.
            self._measurement = np.zeros(MEASURED.size)
            self._position = self.DeclareDiscreteState(3)
            self._velocity = self.DeclareDiscreteState(3)
            self._axis = self.DeclareDiscreteState(3)
            self._normal_force = self.DeclareDiscreteState(1)
            self._in_contact = self.DeclareDiscreteState(1)

        # The law's flat state, and copies of its [q_d, v_d] and τ_ff, so that the plant's two
        # inputs are state output ports (computed in C++, no Python call per step).
        self._state = self.DeclareDiscreteState(s.size)
        self._desired = self.DeclareDiscreteState(2 * n)
        self._torque = self.DeclareDiscreteState(n)
        # A protective stop: [active, start time, q held (n), q_d − q when it began (n)].
        self._stopping = self.DeclareDiscreteState(2 + 2 * n)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(
            time_step, 0.0, self._update if self._compiled is None else self._compiled_update
        )

        self.DeclareStateOutputPort("iiwa_desired_state", self._desired)
        self.DeclareStateOutputPort("iiwa_feedforward_torque", self._torque)
        state_only = {self.discrete_state_ticket(self._state)}
        measured = {self._iiwa_state.ticket()}
        self.DeclareAbstractOutputPort(
            "tool_pose",
            lambda: AbstractValue.Make(RigidTransform()),
            self.CalcToolPose,
            prerequisites_of_calc=measured,
        )
        if self._compiled is not None:
            self.DeclareStateOutputPort("tool_position", self._position)
            self.DeclareStateOutputPort("tool_velocity", self._velocity)
            self.DeclareStateOutputPort("tool_axis", self._axis)
            self.DeclareStateOutputPort("normal_force", self._normal_force)
            self.DeclareStateOutputPort("in_contact", self._in_contact)
            self.DeclareStateOutputPort("contact_force", self._force)
            return
        self.DeclareVectorOutputPort(
            "tool_position", 3, self.CalcToolPosition, prerequisites_of_calc=measured
        )
        self.DeclareVectorOutputPort(
            "tool_velocity", 3, self.CalcToolVelocity, prerequisites_of_calc=measured
        )
        self.DeclareVectorOutputPort(
            "tool_axis", 3, self.CalcToolAxis, prerequisites_of_calc=measured
        )
        force_ticket = (
            self.discrete_state_ticket(self._force)
            if self._from_torques
            else self._contact_force.ticket()
        )
        self.DeclareVectorOutputPort(
            "normal_force",
            1,
            self.CalcNormalForce,
            prerequisites_of_calc=state_only | {force_ticket},
        )
        self.DeclareVectorOutputPort(
            "in_contact", 1, self.CalcInContact, prerequisites_of_calc=state_only
        )
        if self._from_torques:
            self.DeclareStateOutputPort("contact_force", self._force)

    # -- kinematics ---------------------------------------------------------------------------

    def _kinematics(self, q: np.ndarray):
        """Tip position, tool axis, arm Jacobian (6 × n) and gravity compensation at q."""
        if self._chain is not None and not self._gravity:
            p, z, J = self._chain.kinematics(q, self._J)
            return p, z, J, self._zero_torque
        plant, context = self._plant, self._context
        plant.SetPositions(context, self._iiwa, q)
        # The tip and the point one metre along the tool axis, in one call.
        tip_and_axis = plant.CalcPointsPositions(
            context, self._frame, self._tip_and_axis, self._world
        )
        J = plant.CalcJacobianSpatialVelocity(
            context, JacobianWrtVariable.kV, self._frame, self._zero3, self._world, self._world
        )
        if self._gravity:
            tau = -plant.CalcGravityGeneralizedForces(context)
        else:
            tau = self._zero_torque
        if self._columns is not None:
            J = J[:, self._columns]
            tau = tau[self._columns]
        p = tip_and_axis[:, 0]
        return p, tip_and_axis[:, 1] - p, J, tau

    def _set_measured(self, context, velocities: bool = False) -> None:
        x = self._iiwa_state.Eval(context)
        if velocities:
            self._plant.SetPositionsAndVelocities(self._measured, self._iiwa, x)
        else:
            self._plant.SetPositions(self._measured, self._iiwa, x[: self._n])

    # -- events -------------------------------------------------------------------------------

    def _store(self, discrete_state, x: np.ndarray) -> None:
        n = self._n
        discrete_state.set_value(self._state, x)
        discrete_state.set_value(self._desired, x[: 2 * n])
        discrete_state.set_value(self._torque, x[2 * n : 3 * n])

    def _initialize(self, context, discrete_state) -> None:
        # Hold the measured configuration (inside the limits' margins).
        q = np.clip(self._iiwa_state.Eval(context)[: self._n], self.law.lower, self.law.upper)
        p, z, _, tau = self._kinematics(q)
        x = self.law.initial_state(q, p, z, tau)
        self._store(discrete_state, x)
        if self._compiled is not None:
            self._compiled.measure(
                x, self._iiwa_state.Eval(context), self._contact_torques.Eval(context),
                self._measurement,
            )  # fmt: skip
            self._store_measured(discrete_state)

    def _store_measured(self, discrete_state) -> None:
        m = self._measurement
        discrete_state.set_value(self._force, m[MEASURED.force])
        discrete_state.set_value(self._position, m[MEASURED.position])
        discrete_state.set_value(self._velocity, m[MEASURED.velocity])
        discrete_state.set_value(self._axis, m[MEASURED.axis])
        discrete_state.set_value(self._normal_force, m[MEASURED.normal_force : MEASURED.in_contact])
        discrete_state.set_value(self._in_contact, m[MEASURED.in_contact : MEASURED.axis.start])

    def _measure(self, context) -> tuple[np.ndarray, np.ndarray]:
        """The plant's measured state and the arm's joint torques due to contact: Drake's
        output ports, evaluated (the contact torques come from the plant's contact solve)."""
        return self._iiwa_state.Eval(context), self._contact_torques.Eval(context)

    def _compiled_update(self, context, discrete_state) -> None:
        """:meth:`_update` in one compiled call (:class:`ControlStep`), the measured outputs
        stored as state. A protective stop takes :meth:`_update`'s path (in Python: it is
        rare), then measures at the state it leaves."""
        state, torques = self._measure(context)
        if self._stop.HasValue(context):
            stop = self._stop.Eval(context)
            if stop[0] > 0.5:
                self._protective_stop(context, discrete_state, state[: self._n], float(stop[2]))
                x = discrete_state.get_value(self._state)
                self._compiled.measure(x, state, torques, self._measurement)
                self._store_measured(discrete_state)
                return
            if context.get_discrete_state(self._stopping).get_value()[0] > 0.5:
                discrete_state.get_mutable_value(self._stopping)[0] = 0.0
        x_next = discrete_state.get_mutable_value(self._state)  # written in place
        self._compiled.step(
            context.get_discrete_state(self._state).get_value(),
            state,
            torques,
            self._velocity_command.Eval(context),
            self._force_setpoint.Eval(context)[0],
            self._surface_normal.Eval(context),
            self._hold.HasValue(context) and self._hold.Eval(context)[0] > 0.5,
            x_next,
            self._measurement,
            self._axis_command.Eval(context) if self._axis_command.HasValue(context) else None,
        )
        discrete_state.set_value(self._desired, x_next[: 2 * self._n])
        self._store_measured(discrete_state)

    def _measured_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tip position and the Jacobian (6 × n) at the measured q."""
        if self._chain is not None:
            p, _, J = self._chain.kinematics(q, self._J_measured)
            return p, J
        self._plant.SetPositions(self._measured, self._iiwa, q)
        J = self._plant.CalcJacobianSpatialVelocity(
            self._measured, JacobianWrtVariable.kV, self._frame, self._zero3, self._world,
            self._world,
        )  # fmt: skip
        J = J if self._columns is None else J[:, self._columns]
        return self._frame.CalcPoseInWorld(self._measured).translation(), J

    def _update(self, context, discrete_state) -> None:
        n = self._n
        measured = self._iiwa_state.Eval(context)
        q_m, v_m = measured[:n], measured[n:]
        p_m, J_m = self._measured_kinematics(q_m)
        if self._from_torques:
            force = tool_force_from_joint_torques(J_m, self._contact_torques.Eval(context))
            discrete_state.set_value(self._force, force)
        else:
            force = self._contact_force.Eval(context)
        stop = self._stop.Eval(context) if self._stop.HasValue(context) else None
        if stop is not None and stop[0] > 0.5:
            self._protective_stop(context, discrete_state, q_m, float(stop[2]))
            return
        discrete_state.get_mutable_value(self._stopping)[0] = 0.0
        hold = self._hold.HasValue(context) and self._hold.Eval(context)[0] > 0.5
        x = context.get_discrete_state(self._state).get_value()
        p, z, J, tau = self._kinematics(x[:n])
        x_next = discrete_state.get_mutable_value(self._state)  # written in place
        self.law.step(
            x,
            self._velocity_command.Eval(context),
            self._force_setpoint.Eval(context)[0],
            self._surface_normal.Eval(context),
            force,
            p,
            z,
            J,
            tau,
            out=x_next,
            q=q_m,
            v=v_m,
            p_measured=p_m,
            J_measured=J_m,
            hold=hold,
            axis_command=(
                self._axis_command.Eval(context) if self._axis_command.HasValue(context) else None
            ),
        )
        discrete_state.set_value(self._desired, x_next[: 2 * n])
        if self._gravity:  # else τ_ff stays zero
            discrete_state.set_value(self._torque, x_next[2 * n : 3 * n])

    def _protective_stop(self, context, discrete_state, q_m: np.ndarray, brake: float) -> None:
        """One step of a protective stop: q_held = q + (1 − s) (q_d − q)|_start, s = t/T_brake
        ramping from 0 to 1, then held; the law's state restarts from rest there."""
        n = self._n
        stopping = discrete_state.get_mutable_value(self._stopping)
        t = context.get_time()
        if stopping[0] < 0.5:
            stopping[0], stopping[1] = 1.0, t
            lag = context.get_discrete_state(self._state).get_value()[:n] - q_m
            stopping[2 + n :] = lag
        s = min((t - stopping[1]) / brake, 1.0) if brake > 0 else 1.0
        if s < 1.0 or stopping[0] < 1.5:
            held = q_m + (1.0 - s) * stopping[2 + n :]
            stopping[2 : 2 + n] = np.clip(held, self.law.lower, self.law.upper)
            if s >= 1.0:
                stopping[0] = 2.0  # braked: hold this configuration from now on
        q_hold = stopping[2 : 2 + n].copy()
        p, z, _, tau = self._kinematics(q_hold)
        self._store(discrete_state, self.law.initial_state(q_hold, p, z, tau))

    # -- outputs ------------------------------------------------------------------------------

    def CalcToolPose(self, context, output: AbstractValue) -> None:
        self._set_measured(context)
        output.set_value(self._frame.CalcPoseInWorld(self._measured))

    def _tip_and_axis(self, context) -> tuple[np.ndarray, np.ndarray]:
        """The measured tool tip and tool axis (world): the compiled chain's, else the plant's."""
        if self._chain is not None:
            p, z, _ = self._chain.kinematics(self._iiwa_state.Eval(context)[: self._n])
            return p, z
        self._set_measured(context)
        pose = self._frame.CalcPoseInWorld(self._measured)
        return pose.translation(), pose.rotation().matrix()[:, 2]

    def CalcToolPosition(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._tip_and_axis(context)[0])

    def CalcToolAxis(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._tip_and_axis(context)[1])

    def CalcToolVelocity(self, context, output: BasicVector) -> None:
        self._set_measured(context, velocities=True)
        V = self._frame.CalcSpatialVelocityInWorld(self._measured)
        output.SetFromVector(V.translational())

    def CalcNormalForce(self, context, output: BasicVector) -> None:
        n = context.get_discrete_state(self._state).get_value()[self._layout.normal]
        f = (
            context.get_discrete_state(self._force).get_value()
            if self._from_torques
            else self._contact_force.Eval(context)
        )
        output.SetAtIndex(0, float(f[0] * n[0] + f[1] * n[1] + f[2] * n[2]))

    def CalcInContact(self, context, output: BasicVector) -> None:
        x = context.get_discrete_state(self._state).get_value()
        output.SetAtIndex(0, float(x[self._layout.mode] == CONTACT))


class ContactForceSensor(LeafSystem):
    """The total contact force on the tool from the surface, in the world frame.

    Input ``contact_results`` (the plant's ContactResults); output ``contact_force`` (3, N): the
    sum of the hydroelastic and point-contact forces that bodies ``surface_bodies`` apply on
    bodies ``tool_bodies``.
    """

    def __init__(
        self,
        plant: MultibodyPlant,
        tool_bodies: list[BodyIndex],
        surface_bodies: list[BodyIndex],
    ) -> None:
        super().__init__()
        self._tool_bodies = {int(b) for b in tool_bodies}
        self._surface_bodies = {int(b) for b in surface_bodies}
        if self._tool_bodies & self._surface_bodies:
            raise ValueError("a body cannot be both tool and surface")
        tool = [
            g for b in tool_bodies for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))
        ]
        surface = [
            g
            for b in surface_bodies
            for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))
        ]
        # The sign of F_Ac_W (it acts on the body of geometry M) per ordered geometry pair, so
        # that one lookup classifies a contact.
        self._pair_sign = {(t, u): 1.0 for t in tool for u in surface}
        self._pair_sign.update({(u, t): -1.0 for t in tool for u in surface})
        self._results = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults())
        )
        self.DeclareVectorOutputPort(
            "contact_force",
            3,
            self.CalcContactForce,
            prerequisites_of_calc={self._results.ticket()},
        )

    def CalcContactForce(self, context, output: BasicVector) -> None:
        results = self._results.Eval(context)
        fx = fy = fz = 0.0
        sign_of = self._pair_sign
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            patch = info.contact_surface()
            sign = sign_of.get((patch.id_M(), patch.id_N()))
            if sign is not None:
                f = info.F_Ac_W().translational()
                fx, fy, fz = fx + sign * f[0], fy + sign * f[1], fz + sign * f[2]
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            # contact_force() acts on body B.
            if b in self._tool_bodies and a in self._surface_bodies:
                f = info.contact_force()
                fx, fy, fz = fx + f[0], fy + f[1], fz + f[2]
            elif a in self._tool_bodies and b in self._surface_bodies:
                f = info.contact_force()
                fx, fy, fz = fx - f[0], fy - f[1], fz - f[2]
        output.SetAtIndex(0, fx)
        output.SetAtIndex(1, fy)
        output.SetAtIndex(2, fz)
