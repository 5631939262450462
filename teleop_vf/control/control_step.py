"""One period of the station's controller in one compiled call (no pydrake).

The controller of a torque-sensing arm whose kinematics are a :class:`SerialChain` and whose
gravity the plant compensates does, every control period: the chain's kinematics at the
setpoint q_d (for the law) and at the measured q (for the force and the measured outputs), the
tool force from the joint torques (:func:`teleop_vf.control.kinematics.tool_force_from_joint_torques`),
one step of :class:`teleop_vf.control.admittance.HybridForceMotionLaw` (bounded by the measured
arm: its q, v, tip and Jacobian, as the safety layer's law requires), and the measured tip
position, tip velocity, normal force and contact flag. :class:`ControlStep` runs all of it in
one compiled kernel that calls the same compiled functions as those classes do (the law's
mathematics is theirs), so that a step costs one crossing from Python instead of five, and the
measured outputs can be stored as state (no Python call when they are read).
"""

from __future__ import annotations

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous
from teleop_vf.control.admittance import CONTACT, HybridForceMotionLaw, _law_step
from teleop_vf.control.kinematics import SerialChain, _chain_kinematics, _tool_force

__all__ = ["MEASURED", "ControlStep", "MeasuredLayout"]


class MeasuredLayout:
    """Entries of the measured vector :meth:`ControlStep.step` writes: the tool ``force`` on the
    tip from the joint torques (3, world, N), the tip's ``position`` (3, world, m) and
    ``velocity`` (3, m/s), the ``normal_force`` along the law's filtered normal (N; positive
    presses), ``in_contact`` (1 while the law regulates force, else 0) and the tool ``axis`` (3,
    unit, world: from the flange out of the tip)."""

    force = slice(0, 3)
    position = slice(3, 6)
    velocity = slice(6, 9)
    normal_force = 9
    in_contact = 10
    axis = slice(11, 14)
    size = 14


#: The inputs beside the arm's state and torques (3 n): velocity command (3), force setpoint,
#: surface normal (3), hold, tool-axis command (3).
_EXTRA = 11


MEASURED = MeasuredLayout()


class ControlStep:
    """The law and the chain, stepped together from the measured state; see the module
    docstring. The chain's positions must be the law's joints, in the same order.

    The kernel takes few arguments (each costs the call): the constants (the chain and the
    law's limits and gains) packed in one array, the inputs in another."""

    def __init__(self, law: HybridForceMotionLaw, chain: SerialChain) -> None:
        n = law.layout.n
        if len(chain.axes) != n:
            raise ValueError(f"the chain has {len(chain.axes)} joints, the law {n}")
        self.law = law
        self.chain = chain
        self._constants = np.concatenate(
            [
                np.asarray(chain.fixed, float).ravel(),
                np.asarray(chain.axes, float).ravel(),
                np.asarray(chain.q_index, float),
                np.asarray(chain.tip, float).ravel(),
                law.lower,
                law.upper,
                law.inverse_speed_limit,
                law.posture,
                law._params,
            ]
        )
        self._inputs = np.zeros(3 * n + _EXTRA)

    def step(
        self,
        x: np.ndarray,
        iiwa_state: np.ndarray,
        joint_torques: np.ndarray,
        velocity_command: np.ndarray,
        force_setpoint: float,
        surface_normal: np.ndarray,
        hold: bool,
        out: np.ndarray,
        measured: np.ndarray,
        axis_command: np.ndarray | None = None,
    ) -> None:
        """The law's next state from ``x`` into ``out`` (as :meth:`HybridForceMotionLaw.step`,
        with the kinematics at x's q_d, zero feed-forward torque, the measured arm's q, v, tip
        and Jacobian from ``iiwa_state``, ``hold``, and ``axis_command``: the tool axis to track,
        against ``surface_normal``; None or zero: −n), and the measured values
        at ``iiwa_state`` ([q, v]) and ``joint_torques`` (the arm's torques due to contact)
        into ``measured`` (:class:`MeasuredLayout`; the normal force and the contact flag are
        the new state's). ``out`` and ``measured`` are float64 arrays, written in place."""
        n = self.law.layout.n
        inputs = self._inputs
        inputs[: 2 * n] = iiwa_state
        inputs[2 * n : 3 * n] = joint_torques
        inputs[3 * n : 3 * n + 3] = velocity_command
        inputs[3 * n + 3] = force_setpoint
        inputs[3 * n + 4 : 3 * n + 7] = surface_normal
        inputs[3 * n + 7] = 1.0 if hold else 0.0
        if axis_command is None:
            inputs[3 * n + 8 :] = 0.0
        else:
            inputs[3 * n + 8 :] = axis_command
        _control_step(readonly_contiguous(x, np.float64), inputs, self._constants, out, measured)

    def measure(
        self, x: np.ndarray, iiwa_state: np.ndarray, joint_torques: np.ndarray, measured: np.ndarray
    ) -> None:
        """The measured values alone (e.g. at initialisation), with the normal and mode of the
        law's state ``x``."""
        n = self.law.layout.n
        inputs = self._inputs
        inputs[: 2 * n] = iiwa_state
        inputs[2 * n : 3 * n] = joint_torques
        _measure(readonly_contiguous(x, np.float64), inputs, self._constants, measured)


@numba.njit(cache=True)
def _unpack(n, constants):  # pragma: no cover
    """The chain's (fixed, axes, q_index, tip) and the law's (lower, upper, inverse speed
    limit, posture, params) from :class:`ControlStep`'s packed constants."""
    at = 16 * n
    fixed = constants[:at].reshape((n, 4, 4))
    axes = constants[at : at + 3 * n].reshape((n, 3))
    at += 3 * n
    q_index = constants[at : at + n].astype(np.int64)
    at += n
    tip = constants[at : at + 16].reshape((4, 4))
    at += 16
    lower = constants[at : at + n]
    upper = constants[at + n : at + 2 * n]
    inverse_speed = constants[at + 2 * n : at + 3 * n]
    posture = constants[at + 3 * n : at + 4 * n]
    params = constants[at + 4 * n :]
    return fixed, axes, q_index, tip, lower, upper, inverse_speed, posture, params


@numba.njit(cache=True)
def _measured_values(x, inputs, J, p, z, force, measured):  # pragma: no cover
    """The measured entries (:class:`MeasuredLayout`) from the measured chain's Jacobian J,
    tip p and axis z, the force, and the normal and mode of the law's state x."""
    n = J.shape[1]
    i, mode_at = 3 * n + 3, 3 * n + 9
    for r in range(3):
        acc = 0.0
        for c in range(n):
            acc += J[3 + r, c] * inputs[n + c]
        measured[r] = force[r]
        measured[3 + r] = p[r]
        measured[6 + r] = acc
    measured[9] = force[0] * x[i] + force[1] * x[i + 1] + force[2] * x[i + 2]
    measured[10] = 1.0 if x[mode_at] == CONTACT else 0.0
    for r in range(3):
        measured[11 + r] = z[r]


@numba.njit(cache=True)
def _measure(x, inputs, constants, measured):  # pragma: no cover
    """:meth:`ControlStep.measure` (compiled)."""
    n = (len(inputs) - _EXTRA) // 3
    fixed, axes, q_index, tip, _, _, _, _, _ = _unpack(n, constants)
    p, z, J, force = np.empty(3), np.empty(3), np.empty((6, n)), np.empty(3)
    _chain_kinematics(inputs[:n], fixed, axes, q_index, tip, p, z, J)
    _tool_force(J, inputs[2 * n : 3 * n], force)
    _measured_values(x, inputs, J, p, z, force, measured)


@numba.njit(cache=True)
def _control_step(x, inputs, constants, out, measured):  # pragma: no cover
    """:meth:`ControlStep.step` (compiled)."""
    n = (len(inputs) - _EXTRA) // 3
    fixed, axes, q_index, tip, lower, upper, inverse_speed, posture, prm = _unpack(n, constants)
    p, z, J = np.empty(3), np.empty(3), np.empty((6, n))
    _chain_kinematics(x[:n], fixed, axes, q_index, tip, p, z, J)
    p_m, z_m, J_m, force = np.empty(3), np.empty(3), np.empty((6, n)), np.empty(3)
    _chain_kinematics(inputs[:n], fixed, axes, q_index, tip, p_m, z_m, J_m)
    _tool_force(J_m, inputs[2 * n : 3 * n], force)
    _law_step(
        x,
        inputs[3 * n : 3 * n + 3],
        inputs[3 * n + 3],
        inputs[3 * n + 4 : 3 * n + 7],
        inputs[3 * n + 8 : 3 * n + 11],
        force,
        p,
        z,
        J,
        np.zeros(n),
        inputs[:n],
        inputs[n : 2 * n],
        p_m,
        J_m,
        inputs[3 * n + 7] > 0.5,
        lower,
        upper,
        inverse_speed,
        posture,
        prm,
        out,
    )
    _measured_values(out, inputs, J_m, p_m, z_m, force, measured)
