"""The hybrid force/motion control law of the station, in pure numpy (no pydrake).

Admittance around a joint-position controller: the tool-tip
setpoint p_d slides along the surface with the commanded tangential velocity and moves along the
surface normal n by the normal-force error,

    ṗ_d = v_t − k_f (f_d − f_n) n          (in contact)
    ṗ_d = v_t − v_approach n               (approaching, until f_n exceeds a threshold)
    ṗ_d = max(0, v·n) n                    (retreating: a negative force setpoint)

with f_n = f·n the measured force pushing the tool out of the surface. A negative force setpoint
(no contact can pull, so it has no other meaning; :data:`RETREAT_SETPOINT`) asks to lift off: the
setpoint follows only the outward normal part of the velocity command (bounded by
``max_normal_speed``; the tangential setpoint velocity ramps down to zero), never approaches and
never presses, until a setpoint of zero or more sends it back to approaching. The tool axis is turned
towards −n. A damped pseudo-inverse of the tip's spatial-velocity Jacobian turns the task velocity
into joint velocities, a posture term acts in its null space, and the integrated joint setpoint
q_d (clipped to the joint position and velocity limits) goes to the plant's own joint PD, with
gravity feed-forward added on the actuation input by the caller.

:class:`HybridForceMotionLaw` holds the gains and limits and advances a flat state vector
(:class:`StateLayout`) by one control period given the kinematics at q_d, in one compiled
(numba) kernel, as it runs at 1 kHz inside the simulation loop.
"""

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous

__all__ = [
    "APPROACH",
    "CONTACT",
    "RETREAT",
    "RETREAT_SETPOINT",
    "AdmittanceGains",
    "HybridForceMotionLaw",
    "StateLayout",
]

#: Values of the mode entry of the state.
APPROACH = 0.0
CONTACT = 1.0
RETREAT = 2.0

#: The force setpoint that asks the law to retreat (any negative value does).
RETREAT_SETPOINT = -1.0


@dataclass
class AdmittanceGains:
    """Gains and limits of :class:`HybridForceMotionLaw` (units: m, s, N, rad).

    Read from YAML with pydrake's ``yaml_load_typed`` as part of a scenario. ``posture`` is the
    joint configuration the null-space term pulls towards (empty: the initial configuration).
    """

    #: Admittance k_f: normal setpoint speed per newton of force error, m/(N·s) (0.03–0.1 tracked
    #: well on the bunny; the loop tolerated a 50× range).
    force_gain: float = 0.05
    #: Fixed approach speed along −n until the force exceeds ``contact_threshold``, m/s.
    approach_speed: float = 0.03
    #: Measured normal force that ends the approach, N.
    contact_threshold: float = 1.0
    #: Below this force for ``release_time`` the controller goes back to approaching, N and s.
    release_threshold: float = 0.2
    release_time: float = 0.2
    #: Bound on the admittance's normal setpoint speed, m/s.
    max_normal_speed: float = 0.1
    #: Bound on the tangential speed taken from the command, m/s.
    max_tangential_speed: float = 0.15
    #: Bound on the change of the tangential setpoint velocity, m/s² (a stepped command would
    #: jolt the arm and the force with it).
    max_tangential_acceleration: float = 0.5
    #: Task-space feedback of the setpoint error of the integrated joint setpoint, 1/s.
    position_gain: float = 50.0
    #: Turns the tool axis towards −n, rad/s per rad.
    orientation_gain: float = 10.0
    #: Weight of the orientation task against the tip's position (1: equal; smaller lets the
    #: tool tilt off the normal where the arm cannot follow both, e.g. at a joint limit).
    orientation_weight: float = 0.3
    #: Damping λ of the pseudo-inverse Jᵀ (J Jᵀ + λ² I)⁻¹ (m/s and rad/s scale).
    damping: float = 0.01
    #: Null-space pull towards ``posture``, 1/s.
    posture_gain: float = 1.0
    posture: list[float] = field(default_factory=list)
    #: Time constant of the first-order filter on the surface-normal input (0: none), s.
    normal_filter_time: float = 0.02
    #: p_d stays within this distance of the tip at q_d (anti-windup), m.
    max_setpoint_offset: float = 0.02
    #: q_d stays this far inside the joint position limits, rad.
    joint_position_margin: float = 0.05
    #: q̇_d is scaled to stay within this fraction of the joint velocity limits.
    joint_velocity_fraction: float = 0.9
    #: Within this distance of a position limit (beyond the margin) a joint takes a smaller
    #: share of the motion, in proportion to its distance, rad.
    joint_limit_distance: float = 0.3


class StateLayout:
    """Slices of the controller's flat discrete state (n = number of joints)."""

    def __init__(self, n: int = 7) -> None:
        self.n = n
        self.q_d = slice(0, n)  # joint position setpoint
        self.v_d = slice(n, 2 * n)  # joint velocity setpoint
        self.tau_ff = slice(2 * n, 3 * n)  # gravity feed-forward, at the previous q_d
        self.p_d = slice(3 * n, 3 * n + 3)  # tool-tip setpoint, world
        self.normal = slice(3 * n + 3, 3 * n + 6)  # filtered unit surface normal, world
        self.v_t = slice(3 * n + 6, 3 * n + 9)  # tangential setpoint velocity, world
        self.mode = 3 * n + 9  # APPROACH, CONTACT or RETREAT
        self.timer = 3 * n + 10  # time spent below the release threshold in contact
        self.size = 3 * n + 11


class HybridForceMotionLaw:
    """One control period of the admittance force/motion law; see the module docstring.

    ``lower``/``upper`` joint position limits and ``velocity_limit`` (n,) come from the robot
    model; ``time_step`` is the control period. The null-space posture is ``gains.posture``,
    else ``posture`` (e.g. the robot's initial configuration).
    """

    def __init__(
        self,
        gains: AdmittanceGains,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
        time_step: float,
        posture: np.ndarray | None = None,
    ) -> None:
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        velocity_limit = np.asarray(velocity_limit, float)
        n = len(lower)
        if upper.shape != (n,) or velocity_limit.shape != (n,):
            raise ValueError("joint limits must all have the same length")
        if not (time_step > 0 and np.isfinite(time_step)):
            raise ValueError(f"time_step must be positive, got {time_step}")
        if not (
            np.all(upper - lower > 2 * gains.joint_position_margin) and np.all(velocity_limit > 0)
        ):
            raise ValueError("joint limits leave no room inside the margin")
        posture = np.asarray(gains.posture if gains.posture else posture, float)
        if posture.shape != (n,):
            raise ValueError(f"the posture has shape {posture.shape}, expected ({n},)")
        for name in (
            "force_gain",
            "approach_speed",
            "max_normal_speed",
            "position_gain",
            "max_tangential_acceleration",
            "joint_limit_distance",
        ):
            if not getattr(gains, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(gains, name)}")
        self.gains = gains
        self.layout = StateLayout(n)
        self.dt = float(time_step)
        self.lower = lower + gains.joint_position_margin
        self.upper = upper - gains.joint_position_margin
        self.inverse_speed_limit = 1.0 / (gains.joint_velocity_fraction * velocity_limit)
        self.posture = np.clip(posture, self.lower, self.upper)
        tau = gains.normal_filter_time
        g = gains
        self._params = np.array(
            [
                self.dt,
                1.0 if tau <= 0 else self.dt / (tau + self.dt),  # the normal filter's blend
                g.contact_threshold,
                g.release_threshold,
                g.release_time,
                g.max_tangential_speed,
                g.max_tangential_acceleration * self.dt,
                g.max_normal_speed,
                g.force_gain,
                g.approach_speed,
                g.max_setpoint_offset,
                g.orientation_gain,
                g.position_gain,
                g.orientation_weight,
                g.posture_gain,
                1.0 / g.joint_limit_distance,
                g.damping**2,
            ]
        )

    def initial_state(
        self, q: np.ndarray, p_tip: np.ndarray, tool_axis: np.ndarray, tau_ff: np.ndarray
    ) -> np.ndarray:
        """Hold the measured configuration q, approaching along the current tool axis."""
        s = self.layout
        x = np.zeros(s.size)
        x[s.q_d] = np.clip(q, self.lower, self.upper)
        x[s.tau_ff] = tau_ff
        x[s.p_d] = p_tip
        axis = np.asarray(tool_axis, float)
        x[s.normal] = -axis / np.linalg.norm(axis)
        x[s.mode] = APPROACH
        return x

    def normal_force(self, x: np.ndarray, contact_force: np.ndarray) -> float:
        """The measured force along the (filtered) outward normal: positive pushes the tool out."""
        n = x[self.layout.normal]
        return float(contact_force[0] * n[0] + contact_force[1] * n[1] + contact_force[2] * n[2])

    def step(
        self,
        x: np.ndarray,
        velocity_command: np.ndarray,
        force_setpoint: float,
        surface_normal: np.ndarray,
        contact_force: np.ndarray,
        p_tip: np.ndarray,
        tool_axis: np.ndarray,
        J: np.ndarray,
        tau_ff: np.ndarray,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """The next state from the state ``x``, the inputs and the kinematics at x's q_d.

        ``p_tip`` and ``tool_axis`` (unit, pointing from the flange out of the tip) and the
        6 × n spatial-velocity Jacobian ``J`` (rows: angular, then translational, world) are
        evaluated at q_d; ``tau_ff`` (the gravity compensation at q_d) is stored for output.
        A zero or non-finite normal keeps the previous one; a non-finite velocity command or
        force setpoint commands zero. A negative ``force_setpoint`` retreats (module docstring).
        The result is written into ``out`` (not ``x``) when given, else into a new array.
        """
        x_next = np.empty(self.layout.size) if out is None else out
        _law_step(
            readonly_contiguous(x, np.float64),
            np.asarray(velocity_command, np.float64),
            float(force_setpoint),
            np.asarray(surface_normal, np.float64),
            np.asarray(contact_force, np.float64),
            np.asarray(p_tip, np.float64),
            np.asarray(tool_axis, np.float64),
            np.asarray(J, np.float64),
            np.asarray(tau_ff, np.float64),
            self.lower,
            self.upper,
            self.inverse_speed_limit,
            self.posture,
            self._params,
            x_next,
        )
        return x_next


@numba.njit(cache=True)
def _law_step(
    x,
    command,
    f_d,
    surface_normal,
    contact_force,
    p_tip,
    z,
    J,
    tau_ff,
    lower,
    upper,
    inverse_speed,
    posture,
    prm,
    out,
):  # pragma: no cover
    """:meth:`HybridForceMotionLaw.step` into ``out`` (compiled, as it runs every control
    step). ``prm`` is the law's packed gains."""
    n = len(lower)
    i, j, k, mode_at = 3 * n + 3, 3 * n + 6, 3 * n, 3 * n + 9
    dt, blend = prm[0], prm[1]
    contact_threshold, release_threshold, release_time = prm[2], prm[3], prm[4]
    max_speed, max_change, max_normal = prm[5], prm[6], prm[7]
    force_gain, approach, max_offset = prm[8], prm[9], prm[10]
    kr, kp, weight, posture_gain = prm[11], prm[12], prm[13], prm[14]
    inverse_distance, damping2 = prm[15], prm[16]

    # Surface normal: unit, filtered, and kept if the input is unusable.
    mx, my, mz = x[i], x[i + 1], x[i + 2]
    nx, ny, nz = surface_normal[0], surface_normal[1], surface_normal[2]
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if 1e-9 < norm < math.inf:
        a = blend / norm
        mx, my, mz = (
            (1.0 - blend) * mx + a * nx,
            (1.0 - blend) * my + a * ny,
            (1.0 - blend) * mz + a * nz,
        )
        norm = math.sqrt(mx * mx + my * my + mz * mz)
        mx, my, mz = mx / norm, my / norm, mz / norm

    # Contact mode: approach → contact above the threshold; back after a spell without force;
    # retreat while the setpoint is negative, then approach again.
    f_n = contact_force[0] * mx + contact_force[1] * my + contact_force[2] * mz
    if not math.isfinite(f_n):
        f_n = 0.0
    if not math.isfinite(f_d):
        f_d = 0.0
    retreat = f_d < 0.0
    mode, timer = x[mode_at], x[mode_at + 1]
    if retreat:
        mode, timer = RETREAT, 0.0
    elif mode != CONTACT:  # approaching, or ending a retreat
        mode = APPROACH
        if f_n > contact_threshold:
            mode, timer = CONTACT, 0.0
    elif f_n < release_threshold:
        timer += dt
        if timer > release_time:
            mode, timer = APPROACH, 0.0
    else:
        timer = 0.0

    # Tangential setpoint velocity: the command's tangential part, bounded in speed and rate of
    # change.
    vx, vy, vz = command[0], command[1], command[2]
    if not math.isfinite(vx + vy + vz):
        vx = vy = vz = 0.0
    dot = vx * mx + vy * my + vz * mz
    tx, ty, tz = vx - dot * mx, vy - dot * my, vz - dot * mz
    if retreat:
        tx = ty = tz = 0.0
    speed = math.sqrt(tx * tx + ty * ty + tz * tz)
    if speed > max_speed:
        c = max_speed / speed
        tx, ty, tz = c * tx, c * ty, c * tz
    ox, oy, oz = x[j], x[j + 1], x[j + 2]
    dx, dy, dz = tx - ox, ty - oy, tz - oz
    change = math.sqrt(dx * dx + dy * dy + dz * dz)
    if change > max_change:
        c = max_change / change
        tx, ty, tz = ox + c * dx, oy + c * dy, oz + c * dz

    # Normal setpoint velocity: admittance in contact, a fixed speed while approaching, the
    # command's outward part while retreating (net of what the ramping tangential velocity,
    # tangent to an earlier normal, carries along this one: the setpoint never moves inward).
    if retreat:
        inward = tx * mx + ty * my + tz * mz - min(max(dot, 0.0), max_normal)
    elif mode == CONTACT:
        inward = min(max(force_gain * (f_d - f_n), -max_normal), max_normal)
    else:
        inward = approach
    px, py, pz = tx - inward * mx, ty - inward * my, tz - inward * mz
    ex = x[k] + dt * px - p_tip[0]
    ey = x[k + 1] + dt * py - p_tip[1]
    ez = x[k + 2] + dt * pz - p_tip[2]
    # Anti-windup: the setpoint may lead the tip at q_d by at most max_setpoint_offset.
    lead = math.sqrt(ex * ex + ey * ey + ez * ez)
    if lead > max_offset:
        c = max_offset / lead
        ex, ey, ez = c * ex, c * ey, c * ez

    # Task velocities [ω; v], orientation rows weighted: the tool axis turns towards −n,
    # ω = k (z × (−n)); the tip follows p_d (column 0); column 2 is the feed-forward of the
    # commanded motion alone; column 1 is J_w z for the posture's null-space term.
    zx, zy, zz = z[0], z[1], z[2]
    wx = weight * kr * (zz * my - zy * mz)
    wy = weight * kr * (zx * mz - zz * mx)
    wz = weight * kr * (zy * mx - zx * my)
    B = np.empty((6, 3))
    B[0, 0] = B[0, 2] = wx
    B[1, 0] = B[1, 2] = wy
    B[2, 0] = B[2, 2] = wz
    B[3, 0], B[4, 0], B[5, 0] = px + kp * ex, py + kp * ey, pz + kp * ez
    B[3, 2], B[4, 2], B[5, 2] = tx, ty, tz

    # Damped weighted least squares: J⁺ = H J_wᵀ (J_w H J_wᵀ + λ² I)⁻¹ with H = diag(h), the
    # orientation rows weighted (the tip's position has priority where both cannot be met);
    # q̇ = J⁺ B₀ + (I − J⁺ J_w) z with z the posture pull, and the feed-forward J⁺ B₂. Joints
    # near a position limit are used less: h_i is the joint's distance to the nearer limit over
    # joint_limit_distance, in [0.02, 1] (weighted least norm, which hands its share of the task
    # smoothly to the others; a plain clip at the limit would stop it dead and jolt the tool).
    Jw = np.empty((6, n))
    pull = np.empty(n)
    h = np.empty(n)
    for c in range(n):
        q = x[c]
        pull[c] = posture_gain * (posture[c] - q)
        room = min(q - lower[c], upper[c] - q)
        h[c] = min(max(room * inverse_distance, 0.02), 1.0)
        for r in range(6):
            Jw[r, c] = J[r, c] * (weight if r < 3 else 1.0)
    for r in range(6):
        acc = 0.0
        for c in range(n):
            acc += Jw[r, c] * pull[c]
        B[r, 1] = acc
    A = np.empty((6, 6))
    for r in range(6):
        for s in range(r + 1):
            acc = 0.0
            for c in range(n):
                acc += Jw[r, c] * h[c] * Jw[s, c]
            A[r, s] = acc + (damping2 if r == s else 0.0)
    # Cholesky A = L Lᵀ (lower triangle, in place), then L Lᵀ Y = B.
    for r in range(6):
        for s in range(r + 1):
            acc = A[r, s]
            for m in range(s):
                acc -= A[r, m] * A[s, m]
            if r == s:
                if not acc > 0.0:
                    raise FloatingPointError("the damped Jacobian system is not positive definite")
                A[r, r] = math.sqrt(acc)
            else:
                A[r, s] = acc / A[s, s]
    for col in range(3):
        for r in range(6):
            acc = B[r, col]
            for m in range(r):
                acc -= A[r, m] * B[m, col]
            B[r, col] = acc / A[r, r]
        for r in range(5, -1, -1):
            acc = B[r, col]
            for m in range(r + 1, 6):
                acc -= A[m, r] * B[m, col]
            B[r, col] = acc / A[r, r]
    q_dot = np.empty(n)
    v_ff = np.empty(n)
    excess_q = 0.0
    excess_v = 0.0
    nan_q = False
    nan_v = False
    for c in range(n):
        y0 = y1 = y2 = 0.0
        for r in range(6):
            y0 += Jw[r, c] * B[r, 0]
            y1 += Jw[r, c] * B[r, 1]
            y2 += Jw[r, c] * B[r, 2]
        q_dot[c] = h[c] * (y0 - y1) + pull[c]
        v_ff[c] = h[c] * y2
        e = abs(q_dot[c]) * inverse_speed[c]
        nan_q |= math.isnan(e)
        excess_q = max(excess_q, e)
        e = abs(v_ff[c]) * inverse_speed[c]
        nan_v |= math.isnan(e)
        excess_v = max(excess_v, e)
    # The velocity setpoint carries only the feed-forward of the commanded motion, not the
    # admittance's normal motion nor the error feedback: the PD's damping kd·v_d would
    # otherwise turn each admittance correction into an immediate force step (a Cartesian
    # damping of thousands of N·s/m times k_f is far above one) and the loop chatters.
    scale_q = excess_q if excess_q > 1.0 and not nan_q else 1.0
    scale_v = excess_v if excess_v > 1.0 and not nan_v else 1.0
    for c in range(n):
        q_next = min(max(x[c] + dt * (q_dot[c] / scale_q), lower[c]), upper[c])
        out[c] = q_next
        out[n + c] = 0.0 if q_next <= lower[c] or q_next >= upper[c] else v_ff[c] / scale_v
        out[2 * n + c] = tau_ff[c]
    out[k], out[k + 1], out[k + 2] = p_tip[0] + ex, p_tip[1] + ey, p_tip[2] + ez
    out[i], out[i + 1], out[i + 2] = mx, my, mz
    out[j], out[j + 1], out[j + 2] = tx, ty, tz
    out[mode_at] = mode
    out[mode_at + 1] = timer
