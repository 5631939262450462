"""The arm's kinematics in compiled calls: a fixed-base serial chain of revolute joints
(:class:`SerialChain`: tool pose and Jacobian) and the tool force that joint torques balance
(:func:`tool_force_from_joint_torques`, what a torque-sensing arm such as the iiwa measures)."""

import math
from dataclasses import dataclass

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous


@dataclass(frozen=True)
class SerialChain:
    """A fixed-base serial chain of revolute joints, for kinematics in one compiled call.

    Element k is the fixed transform ``fixed[k]`` (4 × 4, homogeneous) followed by a rotation
    by q[``q_index[k]``] about the unit ``axes[k]`` (in the frame reached so far); after the last
    element ``tip`` (4 × 4) reaches the tool frame. The chain's Jacobian columns are ordered as
    q, so ``q_index`` is a permutation of range(n).
    """

    fixed: np.ndarray  # (n, 4, 4)
    axes: np.ndarray  # (n, 3)
    q_index: np.ndarray  # (n,) int64
    tip: np.ndarray  # (4, 4)

    def __post_init__(self) -> None:
        n = len(self.axes)
        if self.fixed.shape != (n, 4, 4) or self.tip.shape != (4, 4):
            raise ValueError("a chain needs one 4 × 4 transform per joint and one for the tip")
        if sorted(self.q_index.tolist()) != list(range(n)):
            raise ValueError("q_index must be a permutation of the joints")

    def kinematics(
        self, q: np.ndarray, J: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The tool frame's origin and z axis in the base frame at q and, into ``J`` when given
        (6 × n), its spatial-velocity Jacobian (rows: angular, then translational)."""
        p, z = np.empty(3), np.empty(3)
        _chain_kinematics(
            readonly_contiguous(q, np.float64),
            self.fixed,
            self.axes,
            self.q_index,
            self.tip,
            p,
            z,
            np.empty((0, 0)) if J is None else J,
        )
        return p, z, J


@numba.njit(cache=True)
def _times(A, B):  # pragma: no cover
    """A B for 4 × 4 rigid transforms (the last row is [0, 0, 0, 1])."""
    C = np.zeros((4, 4))
    for r in range(3):
        for m in range(4):
            C[r, m] = A[r, 0] * B[0, m] + A[r, 1] * B[1, m] + A[r, 2] * B[2, m]
        C[r, 3] += A[r, 3]
    C[3, 3] = 1.0
    return C


@numba.njit(cache=True)
def _chain_kinematics(q, fixed, axes, q_index, tip, p, z, J):  # pragma: no cover
    """:meth:`SerialChain.kinematics` (J skipped when it has no rows)."""
    n = len(axes)
    T = np.eye(4)
    origins = np.empty((n, 3))
    world_axes = np.empty((n, 3))
    R = np.empty((4, 4))
    for k in range(n):
        T = _times(T, fixed[k])
        a = axes[k]
        for r in range(3):
            origins[k, r] = T[r, 3]
            world_axes[k, r] = T[r, 0] * a[0] + T[r, 1] * a[1] + T[r, 2] * a[2]
        angle = q[q_index[k]]
        c, s = math.cos(angle), math.sin(angle)
        # Rodrigues: R = c I + s [a]x + (1 - c) a aᵀ.
        for r in range(3):
            for m in range(3):
                R[r, m] = (1.0 - c) * a[r] * a[m] + (c if r == m else 0.0)
            R[r, 3] = 0.0
            R[3, r] = 0.0
        R[3, 3] = 1.0
        R[0, 1] -= s * a[2]
        R[0, 2] += s * a[1]
        R[1, 0] += s * a[2]
        R[1, 2] -= s * a[0]
        R[2, 0] -= s * a[1]
        R[2, 1] += s * a[0]
        T = _times(T, R)
    T = _times(T, tip)
    for r in range(3):
        p[r] = T[r, 3]
        z[r] = T[r, 2]
    if J.shape[0] == 0:
        return
    for k in range(n):
        col = q_index[k]
        w = world_axes[k]
        dx, dy, dz = p[0] - origins[k, 0], p[1] - origins[k, 1], p[2] - origins[k, 2]
        J[0, col], J[1, col], J[2, col] = w[0], w[1], w[2]
        J[3, col] = w[1] * dz - w[2] * dy
        J[4, col] = w[2] * dx - w[0] * dz
        J[5, col] = w[0] * dy - w[1] * dx


def tool_force_from_joint_torques(J: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The force (3, world) on the tool that joint torques ``tau`` (n) balance, J (6 × n, rows
    angular then translational) the tool frame's spatial-velocity Jacobian: the translational
    part of the least-squares wrench w with Jᵀ w = τ, w = (J Jᵀ)⁻¹ J τ. With contact on the tool
    alone, τ = Jᵀ w exactly (the force part does not depend on where on the tool it acts), so
    this is the force a wrist sensor would read, from what a torque-sensing arm such as the
    iiwa measures at its joints."""
    out = np.empty(3)
    _tool_force(readonly_contiguous(J, np.float64), readonly_contiguous(tau, np.float64), out)
    return out


@numba.njit(cache=True)
def _tool_force(J, tau, out):  # pragma: no cover
    """:func:`tool_force_from_joint_torques` into ``out``: J Jᵀ w = J τ by Gaussian
    elimination with partial pivoting, as LAPACK's gesv, written out (numba's ``@`` and
    ``np.linalg.solve`` compile bindings to BLAS and LAPACK: the dearest compile of the package,
    for a 6 × 6 system). A zero pivot (a singular J) raises, as ``np.linalg.solve`` does."""
    m, n = J.shape
    A = np.empty((m, m + 1))  # [J Jᵀ | J τ]
    for r in range(m):
        for s in range(m):
            acc = 0.0
            for c in range(n):
                acc += J[r, c] * J[s, c]
            A[r, s] = acc
        acc = 0.0
        for c in range(n):
            acc += J[r, c] * tau[c]
        A[r, m] = acc
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if A[p, c] == 0.0:
            raise FloatingPointError("J Jᵀ is singular: the tool's force is not determined")
        if p != c:
            for k in range(c, m + 1):
                A[c, k], A[p, k] = A[p, k], A[c, k]
        for r in range(c + 1, m):
            f = A[r, c] / A[c, c]
            for k in range(c + 1, m + 1):
                A[r, k] -= f * A[c, k]
    w = np.empty(m)
    for r in range(m - 1, -1, -1):
        acc = A[r, m]
        for k in range(r + 1, m):
            acc -= A[r, k] * w[k]
        w[r] = acc / A[r, r]
    out[0] = w[3]
    out[1] = w[4]
    out[2] = w[5]
