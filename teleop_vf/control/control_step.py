"""One period of the station's controller in one compiled call (no pydrake).

The controller of a torque-sensing arm whose kinematics are a :class:`SerialChain` and whose
gravity the plant compensates does, every control period: the chain's kinematics at the
setpoint q_d (for the law) and at the measured q (for the force and the measured outputs), the
tool force from the joint torques (:func:`teleop_vf.control.kinematics.tool_force_from_joint_torques`),
one step of :class:`teleop_vf.control.admittance.HybridForceMotionLaw`, and the measured tip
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
    presses) and ``in_contact`` (1 while the law regulates force, else 0)."""

    force = slice(0, 3)
    position = slice(3, 6)
    velocity = slice(6, 9)
    normal_force = 9
    in_contact = 10
    size = 11


MEASURED = MeasuredLayout()


class ControlStep:
    """The law and the chain, stepped together from the measured state; see the module
    docstring. The chain's positions must be the law's joints, in the same order."""

    def __init__(self, law: HybridForceMotionLaw, chain: SerialChain) -> None:
        n = law.layout.n
        if len(chain.axes) != n:
            raise ValueError(f"the chain has {len(chain.axes)} joints, the law {n}")
        self.law = law
        self.chain = chain
        self._J = np.empty((6, n))
        self._J_measured = np.empty((6, n))
        self._zero_torque = np.zeros(n)

    def step(
        self,
        x: np.ndarray,
        iiwa_state: np.ndarray,
        joint_torques: np.ndarray,
        velocity_command: np.ndarray,
        force_setpoint: float,
        surface_normal: np.ndarray,
        out: np.ndarray,
        measured: np.ndarray,
    ) -> None:
        """The law's next state from ``x`` into ``out`` (as :meth:`HybridForceMotionLaw.step`,
        with the kinematics at x's q_d and zero feed-forward torque), and the measured values
        at ``iiwa_state`` ([q, v]) and ``joint_torques`` (the arm's torques due to contact)
        into ``measured`` (:class:`MeasuredLayout`; the normal force and the contact flag are
        the new state's)."""
        law, chain = self.law, self.chain
        _control_step(
            readonly_contiguous(x, np.float64),
            readonly_contiguous(iiwa_state, np.float64),
            readonly_contiguous(joint_torques, np.float64),
            readonly_contiguous(velocity_command, np.float64),
            float(force_setpoint),
            readonly_contiguous(surface_normal, np.float64),
            chain.fixed,
            chain.axes,
            chain.q_index,
            chain.tip,
            law.lower,
            law.upper,
            law.inverse_speed_limit,
            law.posture,
            law._params,
            self._J,
            self._J_measured,
            self._zero_torque,
            out,
            measured,
        )

    def measure(self, x: np.ndarray, iiwa_state: np.ndarray, joint_torques: np.ndarray,
                measured: np.ndarray) -> None:  # fmt: skip
        """The measured values alone (e.g. at initialisation), with the normal and mode of the
        law's state ``x``."""
        _measure(
            readonly_contiguous(x, np.float64),
            readonly_contiguous(iiwa_state, np.float64),
            readonly_contiguous(joint_torques, np.float64),
            self.chain.fixed,
            self.chain.axes,
            self.chain.q_index,
            self.chain.tip,
            self._J_measured,
            measured,
        )


@numba.njit(cache=True)
def _measure(x, state, torques, fixed, axes, q_index, tip, J, measured):  # pragma: no cover
    """:meth:`ControlStep.measure` (compiled)."""
    n = len(axes)
    p = np.empty(3)
    z = np.empty(3)
    _chain_kinematics(state[:n], fixed, axes, q_index, tip, p, z, J)
    force = np.empty(3)
    _tool_force(J, torques, force)
    v = state[n : 2 * n]
    i, mode_at = 3 * n + 3, 3 * n + 9
    for r in range(3):
        acc = 0.0
        for c in range(n):
            acc += J[3 + r, c] * v[c]
        measured[r] = force[r]
        measured[3 + r] = p[r]
        measured[6 + r] = acc
    measured[9] = force[0] * x[i] + force[1] * x[i + 1] + force[2] * x[i + 2]
    measured[10] = 1.0 if x[mode_at] == CONTACT else 0.0


@numba.njit(cache=True)
def _control_step(
    x,
    state,
    torques,
    command,
    f_d,
    surface_normal,
    fixed,
    axes,
    q_index,
    tip,
    lower,
    upper,
    inverse_speed,
    posture,
    prm,
    J,
    J_measured,
    tau_ff,
    out,
    measured,
):  # pragma: no cover
    """:meth:`ControlStep.step` (compiled)."""
    n = len(axes)
    p = np.empty(3)
    z = np.empty(3)
    _chain_kinematics(x[:n], fixed, axes, q_index, tip, p, z, J)
    p_m = np.empty(3)
    z_m = np.empty(3)
    _chain_kinematics(state[:n], fixed, axes, q_index, tip, p_m, z_m, J_measured)
    force = np.empty(3)
    _tool_force(J_measured, torques, force)
    _law_step(
        x,
        command,
        f_d,
        surface_normal,
        force,
        p,
        z,
        J,
        tau_ff,
        lower,
        upper,
        inverse_speed,
        posture,
        prm,
        out,
    )
    v = state[n : 2 * n]
    i, mode_at = 3 * n + 3, 3 * n + 9
    for r in range(3):
        acc = 0.0
        for c in range(n):
            acc += J_measured[3 + r, c] * v[c]
        measured[r] = force[r]
        measured[3 + r] = p_m[r]
        measured[6 + r] = acc
    measured[9] = force[0] * out[i] + force[1] * out[i + 1] + force[2] * out[i + 2]
    measured[10] = 1.0 if out[mode_at] == CONTACT else 0.0
