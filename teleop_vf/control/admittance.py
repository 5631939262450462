"""The hybrid force/motion control law of the station, in pure numpy (no pydrake).

Admittance around a joint-position controller: the tool-tip
setpoint p_d slides along the surface with the commanded tangential velocity and moves along the
surface normal n by the normal-force error,

    ṗ_d = s v_t − w n,   w = clip(k_f (f_d − f_n), −v_n,max, v_in,max)  (in contact)
    ṗ_d = − v_approach n                                  (approaching, for max_approach_travel)
    ṗ_d = max(0, v·n) n                                   (retreating: a negative force setpoint)

with f_n = f·n the measured force pushing the tool out of the surface. A negative force setpoint
(no contact can pull, so it has no other meaning; :data:`RETREAT_SETPOINT`) asks to lift off: the
setpoint follows only the outward normal part of the velocity command (bounded by
``max_normal_speed``; the tangential setpoint velocity ramps down to zero), never approaches and
never presses, until a setpoint of zero or more sends it back to approaching. The tool axis is turned
towards the commanded axis a (an orientation fixture's, :mod:`teleop_vf.control.tool_axis`: given
against the input normal, it is carried to the filtered one by the smallest rotation between
them), by default −n. A damped pseudo-inverse of the tip's spatial-velocity Jacobian turns the task velocity
into joint velocities, a posture term acts in its null space (its leak into the tip's motion,
the damped inverse being no exact projector, at most ``max_posture_leak``), turning the tool
toward its axis moves the tip at most ``max_turn_leak`` (where the arm cannot turn the tool
about its tip) and takes at most ``max_turn_share`` of any joint's velocity bound, and the
integrated joint setpoint q_d goes to the plant's own joint PD, with gravity feed-forward added
on the actuation input by the caller.

The law is built so that it cannot cause a violation of the station's limits whatever the
command, from the *measured* arm (q, v, its tip p and Jacobian J(q), u = J_v(q) v the measured tip
velocity, P = I − n nᵀ):

1. Bounded normal velocity. The setpoint presses in no faster than ``max_inward_speed`` (and lets
   go at up to ``max_normal_speed``); while f_n is below ``contact_threshold`` it moves inward no
   faster than ``approach_speed`` (when the surface drops away the tool follows at that speed and
   re-acquires contact at it); an approach stops (w = 0) once the setpoint has moved
   ``max_approach_travel`` inward since the last contact: there is nothing to touch there.
2. The measured tangential speed under ``max_tip_speed``. The command's tangential part is
   scaled by s = min(s_contact, s_tilt, s_speed, s_force) ∈ [0, 1]:
   s_contact = 0 without contact and (f_n − f_release)/(f_contact − f_release) in light contact
   (no tangential motion unless in contact), and (f_n − f_contact)/(ρ f_p − f_contact) while
   f_n < ρ f_p, with ρ = ``press_follow_ratio``, f_p = min(f_d, f_peak), f_d the setpoint and
   f_peak the force it pressed with of late (the measured force's peak, fading with
   :data:`PRESS_MEMORY`): a tool outrunning a surface that drops away slows before it loses
   contact, instead of sliding on downhill to an impact where the surface rises again, while a
   force that lags a rising setpoint does not slow it;
   s_tilt = clip((θ_stop − θ)/(θ_stop − θ_slow), 0, 1)
   with θ the tool axis' angle off the commanded axis, −n by default (over a convex edge or a
   steep slope the tool waits for its orientation, so it follows the surface or stops at the
   edge); s_speed = clip((V − |P u|) /
   (V/4), 0, 1) and s_force = clip((F − |f|)/(F/4), 0, 1) slow it before the caps V =
   ``max_tip_speed`` and F = ``max_contact_force``, with |f| the whole contact force (a tip
   jammed against a wall beside it pushes sideways, not along n); in contact, also
   |s v_t| ≤ h (F − |f|) with h = ``headroom_speed``: a step in the surface that the cloud does
   not show raises the force at the contact's stiffness times the speed into it before the
   loop can react, so the tool meets it slowly. Then |v_t|² + w² ≤ V² (the
   normal motion has priority); slow-downs may change v_t at ``max_tangential_deceleration``,
   speed-ups at ``max_tangential_acceleration``. A tip measured above V, or a contact force
   above F, brakes: v_d = 0 and the setpoint's lag shrinks to :data:`BRAKE_LAG_RATIO` of its
   bound, so the joint PD damps the arm and stops pushing.
3. Nothing stored that could be released. The lead |p_d − p(q_d)| ≤ ``max_setpoint_offset``
   and its feedback |k_p e| ≤ ``max_feedback_speed``; the joint setpoint's lag δq = q_d − q,
   as δp = J_v(q) δq, is bounded tangentially (|P δp| ≤ ``max_tangential_lag``), along the
   normal (|δp·n| ≤ ``max_normal_lag``, the lag that presses; while approaching, or in
   contact below ``release_threshold``, no more than ``max_approach_lag``, so that a surface
   that drops away does not release a press as a spring-back; a retreat keeps the full bound),
   as a rotation (|J_ω(q) δq| ≤ ``max_rotation_lag``) and per joint (‖δq‖_∞ ≤
   ``max_joint_lag``). A tip held back by friction, or a turn held back by the contact, is
   released when it slips, and the joint PD releases it joint by joint (a rotation not about
   the tip swings the tip), so the tangential and rotation excess is taken from those parts
   alone, by the least joint change that keeps the rest (the press stays); what is still over
   a bound after that is met by scaling δq.
4. Direction-preserving joint limits. A joint moving towards a limit may go no faster than
   r_i = min(``joint_velocity_fraction`` v_lim,i, sqrt(2 a_brake room_i)) (it could stop within
   its room at ``joint_braking``). The joint motion is q̇ = q̇_keep + α q̇_move with *keep* the
   force loop's normal motion and the lead's feedback and *move* the tangential motion, the
   orientation and the posture; α ∈ [0, 1] is the largest share that keeps every joint within
   its bounds, where over the last ``reach_wall`` of a joint's room *move* may drive it towards
   that limit at no more than v_lim · room / ``reach_wall``: near the edge of the arm's reach
   the tool stops there while the force is still regulated.
5. A hold holds a position. With the ``hold`` input set the law latches, on its first step, the
   measured tip p_h and the filtered normal n_h, and p_h again while the tip still slides
   faster than ``hold_speed`` within :data:`HOLD_SETTLE` (the hold keeps where the tool
   stopped); the setpoint keeps no lead along the surface; during the hold the normal input is ignored,
   the tracked tool axis a turns toward the measured axis (the tool keeps the axis it has),
   v_t = sat_{hold_speed}(k_h P (p_h − p)) and the force loop runs along n_h with
   ``hold_force_ratio`` times its gain. After :data:`HOLD_SETTLE`, a tip measured sliding
   faster than ``hold_speed`` in contact brakes the slide as a fast tip does: the tangential
   lag shrinks to :data:`BRAKE_LAG_RATIO` of its bound and the joint velocity feed-forward is
   dropped, so the joint PD damps it (the normal lag, which presses, is kept).
6. No jump in the orientation task. The axis the law turns the tool toward, a, follows the
   target b (the axis command carried to the filtered normal, −n by default) along the great
   circle at no more than ``max_axis_rate``: the orientation's share of the joint velocity
   setpoint changes smoothly when b jumps (a hold's start and end, a new cloud's normal).

What slowed the last step most is kept in the state as an index of :data:`LIMITS`.
:class:`HybridForceMotionLaw` holds the gains and limits and advances a flat state vector
(:class:`StateLayout`) by one control period (a parameter, not assumed) given the kinematics at
q_d and at the measured q, in one compiled (numba) kernel, as it runs inside the simulation loop.
"""

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous
from teleop_vf.control.tool_axis import _transport

__all__ = [
    "APPROACH",
    "BRAKE_LAG_RATIO",
    "CONTACT",
    "HOLD_SETTLE",
    "LIMITS",
    "PRESS_MEMORY",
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

#: What slowed a step most (the state's ``limit`` entry indexes it): nothing, light or no
#: contact, the tool's tilt, the measured tip speed, a joint near its limit, an approach that
#: found nothing, the force cap.
LIMITS = ("none", "contact", "tilt", "speed", "joint", "approach", "force")
_NONE, _CONTACT, _TILT, _SPEED, _JOINT, _APPROACH, _FORCE = range(len(LIMITS))

#: A tip measured above ``max_tip_speed``, or a contact force above ``max_contact_force``,
#: brakes: the setpoint's lag behind the measured arm may then be this fraction of
#: ``max_tangential_lag`` in every direction.
BRAKE_LAG_RATIO = 0.1
#: How long (s) the force a tool pressed with is remembered (its peak fades by dt / this per
#: step): long enough to tell a press lost to a surface dropping away, within a tenth of a
#: second, from a force that follows its setpoint down over a region's border.
PRESS_MEMORY = 0.5
#: A hold settles within this time (s); after it a tip measured sliding faster than
#: ``hold_speed`` brakes (bound 5 of the module docstring).
HOLD_SETTLE = 0.3


@dataclass
class AdmittanceGains:
    """Gains and limits of :class:`HybridForceMotionLaw` (units: m, s, N, rad).

    Read from YAML with pydrake's ``yaml_load_typed`` as part of a scenario. ``posture`` is the
    joint configuration the null-space term pulls towards (empty: the initial configuration).
    The bounds 1–5 of the module docstring have the defaults below; each is a limit the tool
    must keep, not a tuning for speed.
    """

    #: Admittance k_f: normal setpoint speed per newton of force error, m/(N·s) (0.03–0.1 tracked
    #: well on the bunny; the loop tolerated a 50× range).
    force_gain: float = 0.05
    #: Fixed approach speed along −n until the force exceeds ``contact_threshold``, m/s; also
    #: the fastest the setpoint moves inward while the force is below that threshold.
    approach_speed: float = 0.03
    #: Measured normal force that ends the approach, N.
    contact_threshold: float = 1.0
    #: Below this force for ``release_time`` the controller goes back to approaching, N and s.
    release_threshold: float = 0.2
    release_time: float = 0.2
    #: Bound on the admittance's normal setpoint speed, m/s, and on its inward part (pressing
    #: in: the force rises at about this times the contact's stiffness, and overshoots by
    #: that rate times the loop's delay), m/s.
    max_normal_speed: float = 0.1
    max_inward_speed: float = 0.03
    #: An approach without contact stops after the setpoint has moved this far inward since
    #: the last contact, m.
    max_approach_travel: float = 0.03
    #: Bound on the tangential speed taken from the command, m/s.
    max_tangential_speed: float = 0.15
    #: Bound on the change of the tangential setpoint velocity, m/s² (a stepped command would
    #: jolt the arm and the force with it); a slow-down may change it at the deceleration.
    max_tangential_acceleration: float = 0.5
    max_tangential_deceleration: float = 2.0
    #: The measured tip speed the law keeps under, m/s (the fixture's ``max_speed``).
    max_tip_speed: float = 0.1
    #: The measured normal force the law slows down before, N (the fixture's ``max_force``).
    max_contact_force: float = 30.0
    #: In contact the tangential setpoint speed stays under this speed per newton of headroom
    #: to ``max_contact_force``, m/(N·s): a step in the surface that the cloud does not show
    #: (a ridge finer than the camera resolves) raises the force at the contact's stiffness
    #: times the speed into it for the loop's reaction time, so the speed is kept to what
    #: that rise leaves under the cap (0: no such bound).
    headroom_speed: float = 0.004
    #: Tool axis off the inward normal: the tangential speed falls linearly from full at
    #: ``tilt_slow`` to zero at ``tilt_stop``, rad.
    tilt_slow: float = 0.2
    tilt_stop: float = 0.45
    #: Task-space feedback of the setpoint error of the integrated joint setpoint, 1/s, and the
    #: largest speed that feedback may ask for, m/s.
    position_gain: float = 50.0
    max_feedback_speed: float = 0.01
    #: Turns the tool axis towards −n, rad/s per rad.
    orientation_gain: float = 10.0
    #: The tool axis the law tracks turns toward its target (in a hold: the measured axis) at
    #: most this fast, rad/s: a target that jumps (a hold's start or end, a new cloud's
    #: normal) would step the joints' velocity setpoint, and the arm lurches.
    max_axis_rate: float = 1.5
    #: Weight of the orientation task against the tip's position (1: equal; smaller lets the
    #: tool tilt off the normal where the arm cannot follow both, e.g. at a joint limit).
    orientation_weight: float = 0.3
    #: Damping λ of the pseudo-inverse Jᵀ (J Jᵀ + λ² I)⁻¹ (m/s and rad/s scale).
    damping: float = 0.01
    #: Null-space pull towards ``posture``, 1/s.
    posture_gain: float = 1.0
    #: The tip speed the posture's pull may cause, m/s: the damped pseudo-inverse is no exact
    #: null-space projector, least of all near a singularity, where the pull's leak moved a
    #: standing tool and rang its force.
    max_posture_leak: float = 0.0005
    #: The tip speed turning the tool toward its axis may cause, m/s: where the arm cannot turn
    #: the tool about its tip (a joint at its limit, near a singularity) the turn is slowed,
    #: and the tool tilts instead of its tip moving.
    max_turn_leak: float = 0.002
    #: The share of a joint's velocity bound that turning the tool may take (0–1]: near the
    #: edge of the arm's reach a few degrees of axis error asked the elbow and the wrist for
    #: more than their speed limits, and the joints' share cut the tool's motion on and off.
    max_turn_share: float = 0.7
    posture: list[float] = field(default_factory=list)
    #: Time constant of the first-order filter on the surface-normal input (0: none), s.
    normal_filter_time: float = 0.02
    #: p_d stays within this distance of the tip at q_d (anti-windup), m.
    max_setpoint_offset: float = 0.003
    #: The joint setpoint's lag behind the measured arm, as tip offsets tangent to and along
    #: the normal (m; the normal one leaves room for the pressing deflection F/K), as a
    #: rotation of the tool (rad) and per joint (rad). The tangential lag and the rotation are
    #: what friction and the contact hold back until the tip slips, and then the tip jumps by
    #: them: they are kept small (bound 3 of the module docstring). The contact's torque on
    #: the tool by itself deflects the wrist past the rotation bound: the tool's axis then gives
    #: way to it instead of storing it.
    max_tangential_lag: float = 0.0008
    max_normal_lag: float = 0.006
    #: The lag along the normal while approaching, or in contact below
    #: ``release_threshold``, m: the approach moves the arm by this lag (its speed is not fed
    #: forward), and nothing pressed is stored to spring back when the surface drops away.
    max_approach_lag: float = 0.0015
    max_rotation_lag: float = 0.002
    max_joint_lag: float = 0.01
    #: Below this fraction of the force it pressed with of late (and of its setpoint) the
    #: tangential speed falls with the force: a tool that outruns a surface dropping away
    #: slows before it loses contact, instead of sliding on downhill to an impact where the
    #: surface rises again.
    press_follow_ratio: float = 0.5
    #: A hold regulates the tip back to where it began at this gain, 1/s, at most at
    #: ``hold_speed``, m/s, with the force gain times ``hold_force_ratio``.
    hold_gain: float = 2.0
    hold_speed: float = 0.004
    hold_force_ratio: float = 0.5
    #: q_d stays this far inside the joint position limits, rad.
    joint_position_margin: float = 0.05
    #: q̇_d stays within this fraction of the joint velocity limits.
    joint_velocity_fraction: float = 0.9
    #: Within this distance of a position limit (beyond the margin) a joint takes a smaller
    #: share of the motion, in proportion to its distance, rad.
    joint_limit_distance: float = 0.3
    #: A joint moving towards its limit goes no faster than it could stop at this
    #: deceleration, rad/s².
    joint_braking: float = 4.0
    #: Over the last ``reach_wall`` of a joint's room (rad) the tangential motion and the
    #: orientation may drive it towards that limit ever slower: the tool stops at the edge
    #: of reach.
    reach_wall: float = 0.15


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
        self.travel = 3 * n + 11  # inward setpoint travel since the last contact
        self.limit = 3 * n + 12  # what slowed the last step most (index in LIMITS)
        self.held = 3 * n + 13  # time in the current hold, s (0: no hold)
        self.p_hold = slice(3 * n + 14, 3 * n + 17)  # the measured tip when the hold began
        # The tool axis tracked: toward its target at max_axis_rate (a hold's: the measured).
        self.tracked_axis = slice(3 * n + 17, 3 * n + 20)
        # The force the tool pressed with of late: the measured normal force's peak, fading
        # with PRESS_MEMORY (0 out of contact).
        self.pressed = 3 * n + 20
        self.size = 3 * n + 21


#: Gains that must be positive.
_POSITIVE = (
    "force_gain",
    "approach_speed",
    "max_normal_speed",
    "max_inward_speed",
    "max_approach_travel",
    "position_gain",
    "max_tangential_acceleration",
    "max_tangential_deceleration",
    "max_axis_rate",
    "max_tip_speed",
    "max_contact_force",
    "max_feedback_speed",
    "max_setpoint_offset",
    "max_tangential_lag",
    "max_normal_lag",
    "max_approach_lag",
    "max_rotation_lag",
    "max_joint_lag",
    "hold_speed",
    "max_turn_share",
    "joint_limit_distance",
    "joint_braking",
)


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
        for name in _POSITIVE:
            if not getattr(gains, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(gains, name)}")
        if not 0 <= gains.tilt_slow < gains.tilt_stop:
            raise ValueError("tilt_slow must be in [0, tilt_stop)")
        for name in (
            "headroom_speed",
            "hold_gain",
            "hold_force_ratio",
            "reach_wall",
            "max_posture_leak",
            "max_turn_leak",
        ):
            if not getattr(gains, name) >= 0:
                raise ValueError(f"{name} must not be negative, got {getattr(gains, name)}")
        if not 0 <= gains.press_follow_ratio < 1:
            raise ValueError(
                f"press_follow_ratio must be in [0, 1), got {gains.press_follow_ratio}"
            )
        self.gains = gains
        self.layout = StateLayout(n)
        self.dt = float(time_step)
        self.lower = lower + gains.joint_position_margin
        self.upper = upper - gains.joint_position_margin
        self.inverse_speed_limit = 1.0 / (gains.joint_velocity_fraction * velocity_limit)
        self.posture = np.clip(posture, self.lower, self.upper)
        self._rest = np.zeros(n)
        self._rest.setflags(write=False)
        self._no_axis = np.zeros(3)
        self._no_axis.setflags(write=False)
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
                g.max_tangential_deceleration * self.dt,
                g.max_tip_speed,
                g.max_contact_force,
                g.tilt_slow,
                g.tilt_stop,
                g.max_approach_travel,
                g.max_feedback_speed,
                g.max_tangential_lag,
                g.max_normal_lag,
                g.max_rotation_lag,
                g.max_joint_lag,
                g.hold_gain,
                g.hold_speed,
                g.hold_force_ratio,
                g.joint_braking,
                g.reach_wall,
                g.max_inward_speed,
                g.max_axis_rate * self.dt,
                g.press_follow_ratio,
                g.max_posture_leak,
                g.max_turn_leak,
                g.max_turn_share,
                g.headroom_speed,
                g.max_approach_lag,
            ]
        )
        self._params.setflags(write=False)

    def initial_state(
        self, q: np.ndarray, p_tip: np.ndarray, tool_axis: np.ndarray, tau_ff: np.ndarray
    ) -> np.ndarray:
        """Hold the measured configuration q, approaching along the current tool axis, with
        nothing stored (no lead, no tangential velocity, no approach travelled)."""
        s = self.layout
        x = np.zeros(s.size)
        x[s.q_d] = np.clip(q, self.lower, self.upper)
        x[s.tau_ff] = tau_ff
        x[s.p_d] = p_tip
        x[s.p_hold] = p_tip
        axis = np.asarray(tool_axis, float)
        axis = axis / np.linalg.norm(axis)
        x[s.normal] = -axis
        x[s.tracked_axis] = axis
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
        *,
        q: np.ndarray | None = None,
        v: np.ndarray | None = None,
        p_measured: np.ndarray | None = None,
        J_measured: np.ndarray | None = None,
        hold: bool = False,
        axis_command: np.ndarray | None = None,
    ) -> np.ndarray:
        """The next state from the state ``x``, the inputs and the kinematics at x's q_d.

        ``p_tip`` and ``tool_axis`` (unit, pointing from the flange out of the tip) and the
        6 × n spatial-velocity Jacobian ``J`` (rows: angular, then translational, world) are
        evaluated at q_d; ``tau_ff`` (the gravity compensation at q_d) is stored for output.
        The measured arm — ``q``, ``v``, its tip ``p_measured`` and Jacobian ``J_measured`` —
        bounds the setpoint's lag and the tip's speed (module docstring); each defaults to the
        setpoint's, at rest. ``hold`` holds the tip where the hold began. ``axis_command``
        (unit, against ``surface_normal``; None or zero: −n) is the tool axis to track.
        A zero or non-finite normal keeps the previous one; a non-finite velocity command or
        force setpoint commands zero. A negative ``force_setpoint`` retreats (module docstring).
        The result is written into ``out`` (not ``x``) when given, else into a new array.
        """
        x_next = np.empty(self.layout.size) if out is None else out
        x = readonly_contiguous(x, np.float64)
        n = self.layout.n
        _law_step(
            x,
            readonly_contiguous(velocity_command, np.float64),
            float(force_setpoint),
            readonly_contiguous(surface_normal, np.float64),
            self._no_axis
            if axis_command is None
            else readonly_contiguous(axis_command, np.float64),
            readonly_contiguous(contact_force, np.float64),
            readonly_contiguous(p_tip, np.float64),
            readonly_contiguous(tool_axis, np.float64),
            readonly_contiguous(J, np.float64),
            readonly_contiguous(tau_ff, np.float64),
            x[:n] if q is None else readonly_contiguous(q, np.float64),
            self._rest if v is None else readonly_contiguous(v, np.float64),
            readonly_contiguous(p_tip if p_measured is None else p_measured, np.float64),
            readonly_contiguous(J if J_measured is None else J_measured, np.float64),
            bool(hold),
            self.lower,
            self.upper,
            self.inverse_speed_limit,
            self.posture,
            self._params,
            x_next,
        )
        return x_next


@numba.njit(cache=True)
def _solve_task(Jw, h, B, damping2):  # pragma: no cover
    """B ← (J_w H J_wᵀ + λ² I)⁻¹ B for each column of B (6 × m), H = diag(h): a Cholesky
    factorisation A = L Lᵀ (lower triangle, in place), then L Lᵀ Y = B."""
    n = Jw.shape[1]
    A = np.empty((6, 6))
    for r in range(6):
        for s in range(r + 1):
            acc = 0.0
            for c in range(n):
                acc += Jw[r, c] * h[c] * Jw[s, c]
            A[r, s] = acc + (damping2 if r == s else 0.0)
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
    for col in range(B.shape[1]):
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


@numba.njit(cache=True)
def _three_rows(J, v, first):  # pragma: no cover
    """Rows first, first + 1 and first + 2 of J v, as floats."""
    x = y = z = 0.0
    for c in range(J.shape[1]):
        x += J[first, c] * v[c]
        y += J[first + 1, c] * v[c]
        z += J[first + 2, c] * v[c]
    return x, y, z


@numba.njit(cache=True)
def _tip_motion(J, qdot):  # pragma: no cover
    """The tip's velocity J_v q̇ (the translational rows of the spatial Jacobian J), as floats."""
    return _three_rows(J, qdot, 3)


@numba.njit(cache=True)
def _lag_offsets(J, dq):  # pragma: no cover
    """The rotation and the tip offset J(q) δq of a joint lag δq, as six floats."""
    rx, ry, rz = _three_rows(J, dq, 0)
    ox, oy, oz = _three_rows(J, dq, 3)
    return rx, ry, rz, ox, oy, oz


@numba.njit(cache=True)
def _law_step(
    x,
    command,
    f_d,
    surface_normal,
    axis_command,
    contact_force,
    p_tip,
    z,
    J,
    tau_ff,
    q_m,
    v_m,
    p_m,
    J_m,
    hold,
    lower,
    upper,
    inverse_speed,
    posture,
    prm,
    out,
):  # pragma: no cover
    """:meth:`HybridForceMotionLaw.step` into ``out`` (compiled, as it runs every control
    step). ``prm`` is the law's packed gains; ``q_m``, ``v_m``, ``p_m``, ``J_m`` the measured
    arm. The numbered comments are the bounds of the module docstring."""
    n = len(lower)
    k, i, j = 3 * n, 3 * n + 3, 3 * n + 6  # p_d, normal, v_t
    mode_at, timer_at, travel_at, limit_at = 3 * n + 9, 3 * n + 10, 3 * n + 11, 3 * n + 12
    held_at, ph, zh = 3 * n + 13, 3 * n + 14, 3 * n + 17  # (zh: the tracked axis)
    pressed_at = 3 * n + 20
    dt, blend = prm[0], prm[1]
    contact_threshold, release_threshold, release_time = prm[2], prm[3], prm[4]
    max_speed, max_change, max_normal = prm[5], prm[6], prm[7]
    force_gain, approach, max_offset = prm[8], prm[9], prm[10]
    kr, kp, weight, posture_gain = prm[11], prm[12], prm[13], prm[14]
    inverse_distance, damping2, max_slow = prm[15], prm[16], prm[17]
    tip_cap, force_cap, tilt_slow, tilt_stop = prm[18], prm[19], prm[20], prm[21]
    max_travel, max_feedback = prm[22], prm[23]
    lag_t, lag_n, lag_r, lag_q = prm[24], prm[25], prm[26], prm[27]
    hold_gain, hold_speed, hold_ratio = prm[28], prm[29], prm[30]
    braking, wall, max_inward = prm[31], prm[32], prm[33]
    max_turn, follow, max_leak, max_turn_leak = prm[34], prm[35], prm[36], prm[37]
    max_turn_share, headroom_speed, lag_a = prm[38], prm[39], prm[40]

    # Surface normal: unit, filtered, and kept if the input is unusable or during a hold.
    mx, my, mz = x[i], x[i + 1], x[i + 2]
    nx, ny, nz = surface_normal[0], surface_normal[1], surface_normal[2]
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    usable = 1e-9 < norm < math.inf
    if usable and not hold:
        a = blend / norm
        mx, my, mz = (
            (1.0 - blend) * mx + a * nx,
            (1.0 - blend) * my + a * ny,
            (1.0 - blend) * mz + a * nz,
        )
        norm_m = math.sqrt(mx * mx + my * my + mz * mz)
        mx, my, mz = mx / norm_m, my / norm_m, mz / norm_m

    # The tool axis to track: the command carried from the input normal to the filtered one,
    # else −m.
    bx, by, bz = -mx, -my, -mz
    cx, cy, cz = axis_command[0], axis_command[1], axis_command[2]
    length = math.sqrt(cx * cx + cy * cy + cz * cz)
    if usable and 0.5 < length < 1.5:
        carried = np.empty(3)
        _transport(
            np.array([cx / length, cy / length, cz / length]),
            np.array([nx / norm, ny / norm, nz / norm]),
            np.array([mx, my, mz]),
            carried,
        )
        length = math.sqrt(carried[0] ** 2 + carried[1] ** 2 + carried[2] ** 2)
        if 0.5 < length < 1.5:
            bx, by, bz = carried[0] / length, carried[1] / length, carried[2] / length

    # The tracked tool axis a: at most max_turn per step (along the great circle) toward b,
    # in a hold toward the measured axis z (the turn in progress dies out; the tool keeps the
    # axis it has).
    ax, ay, az = x[zh], x[zh + 1], x[zh + 2]
    length = math.sqrt(ax * ax + ay * ay + az * az)
    if not (0.5 < length < 1.5):
        ax, ay, az, length = bx, by, bz, 1.0
    ax, ay, az = ax / length, ay / length, az / length
    tx_, ty_, tz_ = (z[0], z[1], z[2]) if hold else (bx, by, bz)
    cos_ab = min(max(ax * tx_ + ay * ty_ + az * tz_, -1.0), 1.0)
    angle = math.acos(cos_ab)
    sin_ab = math.sin(angle)
    if angle <= max_turn or sin_ab < 1e-9:
        ax, ay, az = tx_, ty_, tz_
    else:
        ka, kb = math.sin(angle - max_turn) / sin_ab, math.sin(max_turn) / sin_ab
        ax, ay, az = ka * ax + kb * tx_, ka * ay + kb * ty_, ka * az + kb * tz_

    # Contact mode: approach → contact above the threshold; back after a spell without force;
    # retreat while the setpoint is negative, then approach again.
    f_n = contact_force[0] * mx + contact_force[1] * my + contact_force[2] * mz
    f_all = math.sqrt(
        contact_force[0] ** 2 + contact_force[1] ** 2 + contact_force[2] ** 2
    )  # the whole contact force: a tip jammed against a wall pushes sideways
    if not math.isfinite(f_n):
        f_n = f_all = 0.0
    if not math.isfinite(f_d):
        f_d = 0.0
    retreat = f_d < 0.0
    mode, timer, travel = x[mode_at], x[timer_at], x[travel_at]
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
    if mode == CONTACT:
        travel = 0.0
    # The force pressed with of late: its peak, fading (0 out of contact).
    pressed = 0.0
    if mode == CONTACT:
        pressed = max(f_n, x[pressed_at] * (1.0 - dt / PRESS_MEMORY), 0.0)

    # The measured tip velocity u = J_v(q) v and its part tangent to the normal.
    ux, uy, uz = _tip_motion(J_m, v_m)
    tip_speed = math.sqrt(ux * ux + uy * uy + uz * uz)
    un = ux * mx + uy * my + uz * mz
    tangential_speed = math.sqrt(max(tip_speed * tip_speed - un * un, 0.0))

    # 5. A hold latches the measured tip on its first step, and again while the tip still
    # slides faster than hold_speed within the settling time: it keeps where the tool stopped.
    hx, hy, hz = x[ph], x[ph + 1], x[ph + 2]
    held = x[held_at] + dt if hold else 0.0  # (time in the hold, this step included)
    if hold and (not x[held_at] > 0.0 or (held <= HOLD_SETTLE and tangential_speed > hold_speed)):
        hx, hy, hz = p_m[0], p_m[1], p_m[2]

    # 2. Tangential setpoint velocity: the command's tangential part, bounded, times s; in a
    # hold, back to where the hold began.
    limit = _NONE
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
    if hold:
        ex, ey, ez = hx - p_m[0], hy - p_m[1], hz - p_m[2]
        d = ex * mx + ey * my + ez * mz
        tx, ty, tz = hold_gain * (ex - d * mx), hold_gain * (ey - d * my), hold_gain * (ez - d * mz)
        speed = math.sqrt(tx * tx + ty * ty + tz * tz)
        if speed > hold_speed:
            c = hold_speed / speed
            tx, ty, tz = c * tx, c * ty, c * tz
    else:
        scale = 1.0
        if mode != CONTACT:
            scale, limit = 0.0, _CONTACT
        elif f_n < contact_threshold:
            s = max(f_n - release_threshold, 0.0) / (contact_threshold - release_threshold)
            if s < scale:
                scale, limit = s, _CONTACT
        lost = follow * min(f_d, pressed)  # (0 out of contact)
        if lost > contact_threshold and f_n < lost:
            s = max(f_n - contact_threshold, 0.0) / (lost - contact_threshold)
            if s < scale:
                scale, limit = s, _CONTACT
        cos_tilt = z[0] * bx + z[1] * by + z[2] * bz
        tilt = math.acos(min(max(cos_tilt, -1.0), 1.0))
        s = min(max((tilt_stop - tilt) / (tilt_stop - tilt_slow), 0.0), 1.0)
        if s < scale:
            scale, limit = s, _TILT
        s = min(max((force_cap - f_all) / (0.25 * force_cap), 0.0), 1.0)
        if s < scale:
            scale, limit = s, _FORCE
        s = min(max((tip_cap - tangential_speed) / (0.25 * tip_cap), 0.0), 1.0)
        if s < scale:
            scale, limit = s, _SPEED
        # The force's headroom bounds the speed: an unseen step ahead is met slowly.
        wanted = min(speed, max_speed)  # |(tx, ty, tz)|, clipped above
        room = headroom_speed * max(force_cap - f_all, 0.0)
        if headroom_speed > 0.0 and scale * wanted > room:
            scale, limit = room / wanted, _FORCE
        tx, ty, tz = scale * tx, scale * ty, scale * tz
    ox, oy, oz = x[j], x[j + 1], x[j + 2]
    dx, dy, dz = tx - ox, ty - oy, tz - oz
    change = math.sqrt(dx * dx + dy * dy + dz * dz)
    slowing = tx * tx + ty * ty + tz * tz < ox * ox + oy * oy + oz * oz
    bound = max_slow if slowing else max_change
    if change > bound:
        c = bound / change
        tx, ty, tz = ox + c * dx, oy + c * dy, oz + c * dz

    # 1. Normal setpoint velocity w: admittance in contact (no faster inward than the approach
    # while the force is below the contact threshold), the approach speed for at most
    # max_travel, the command's outward part while retreating (net of what the ramping
    # tangential velocity, tangent to an earlier normal, carries along this one: the setpoint
    # never moves inward).
    if retreat:
        inward = tx * mx + ty * my + tz * mz - min(max(dot, 0.0), max_normal)
    elif mode == CONTACT:
        gain = force_gain * hold_ratio if hold else force_gain
        inward = min(max(gain * (f_d - f_n), -max_normal), max_normal)
        inward = min(inward, max_inward)
        if f_n < contact_threshold:
            inward = min(inward, approach)
    elif travel < max_travel:
        inward = min(approach, (max_travel - travel) / dt)
    else:
        inward, limit = 0.0, _APPROACH
    travel += inward * dt
    # 2. |v_t|² + w² ≤ V²: the normal motion has priority.
    if not retreat:
        room = tip_cap * tip_cap - inward * inward
        tt = tx * tx + ty * ty + tz * tz
        if tt > room:
            c = math.sqrt(max(room, 0.0) / tt)
            tx, ty, tz = c * tx, c * ty, c * tz
    px, py, pz = tx - inward * mx, ty - inward * my, tz - inward * mz

    # 3. The lead over the tip at q_d, and what its feedback may ask for.
    ex = x[k] + dt * px - p_tip[0]
    ey = x[k + 1] + dt * py - p_tip[1]
    ez = x[k + 2] + dt * pz - p_tip[2]
    if hold:  # a hold keeps no tangential lead: it would be released as a lurch
        d = ex * mx + ey * my + ez * mz
        ex, ey, ez = d * mx, d * my, d * mz
    lead = math.sqrt(ex * ex + ey * ey + ez * ez)
    if lead > max_offset:
        c = max_offset / lead
        ex, ey, ez = c * ex, c * ey, c * ez
        lead = max_offset
    gain_e = kp if kp * lead <= max_feedback else max_feedback / lead

    # Task velocities [ω; v], orientation rows weighted: the tool axis turns towards the target
    # a (toward b, −n by default, or in a hold toward z; rate-limited), ω = k (z × g), g = −a.
    gx, gy, gz = -ax, -ay, -az
    wx = weight * kr * (z[2] * gy - z[1] * gz)
    wy = weight * kr * (z[0] * gz - z[2] * gx)
    wz = weight * kr * (z[1] * gx - z[0] * gy)

    # Damped weighted least squares: J⁺ = H J_wᵀ (J_w H J_wᵀ + λ² I)⁻¹ with H = diag(h), the
    # orientation rows weighted (the tip's position has priority where both cannot be met);
    # joints near a position limit are used less: h_i is the joint's distance to the nearer
    # limit over joint_limit_distance, in [0.02, 1] (weighted least norm). Four right-hand
    # sides: 0 the tangential motion, 1 the posture's task-space part (q̇ = J⁺ B₀ +
    # (I − J⁺ J_w) pull), 2 the orientation's turn, 3 the kept motion (the force loop's normal
    # motion and the lead's feedback). The tangential motion, the turn and the posture may be
    # slowed; the first two are the feed-forward of the commanded motion.
    Jw = np.empty((6, n))
    pull = np.empty(n)
    h = np.empty(n)
    for c in range(n):
        qc = x[c]
        pull[c] = posture_gain * (posture[c] - qc)
        h[c] = min(max(min(qc - lower[c], upper[c] - qc) * inverse_distance, 0.02), 1.0)
        for r in range(6):
            Jw[r, c] = J[r, c] * (weight if r < 3 else 1.0)
    move = np.empty(n)
    null = np.empty(n)
    keep = np.empty(n)
    v_ff = np.empty(n)
    B = np.empty((6, 4))
    turned = np.empty(n)
    # The orientation's share: reduced where a joint would outrun its braking reach, so that
    # the turn moves the tip no faster than max_turn_leak, and so that it takes no more than
    # max_turn_share of any joint's velocity bound.
    turn = 1.0
    for attempt in range(2):
        B[0, 0] = B[1, 0] = B[2, 0] = 0.0
        B[3, 0], B[4, 0], B[5, 0] = tx, ty, tz
        B[0, 2], B[1, 2], B[2, 2] = wx, wy, wz
        B[3, 2] = B[4, 2] = B[5, 2] = 0.0
        B[0, 3] = B[1, 3] = B[2, 3] = 0.0
        B[3, 3] = gain_e * ex - inward * mx
        B[4, 3] = gain_e * ey - inward * my
        B[5, 3] = gain_e * ez - inward * mz
        for r in range(6):
            acc = 0.0
            for c in range(n):
                acc += Jw[r, c] * pull[c]
            B[r, 1] = acc
        _solve_task(Jw, h, B, damping2)
        # 4. A joint asked to outrun its braking reach takes a smaller share (solved once more).
        again = False
        for c in range(n):
            y0 = y1 = y2 = y3 = 0.0
            for r in range(6):
                y0 += Jw[r, c] * B[r, 0]
                y1 += Jw[r, c] * B[r, 1]
                y2 += Jw[r, c] * B[r, 2]
                y3 += Jw[r, c] * B[r, 3]
            null[c] = pull[c] - h[c] * y1
            v_ff[c] = h[c] * y0
            turned[c] = h[c] * y2
            keep[c] = h[c] * y3
        # The turn leaks into the tip's motion where the arm cannot turn the tool about its tip
        # (a joint at its limit, a singularity): at most max_turn_leak of it, the tool tilting
        # instead of the tip wandering off (a hold whose tool had lagged its axis lurched).
        lx, ly, lz = _tip_motion(J, turned)
        leak = math.sqrt(lx * lx + ly * ly + lz * lz)
        if turn * leak > max_turn_leak:
            turn = max_turn_leak / leak
        # Near the edge of the arm's reach a few degrees of axis error asked the elbow and the
        # wrist for more than their bounds, and the joints' share cut the motion on and off.
        load = 0.0
        for c in range(n):
            load = max(load, abs(turned[c]) * inverse_speed[c])
        if turn * load > max_turn_share:
            turn = max_turn_share / load
        for c in range(n):
            v_ff[c] += turn * turned[c]
            move[c] = v_ff[c] + null[c]
        # The posture's null-space motion leaks into the tip's (the damped inverse is no exact
        # projector, least of all near a singularity): at most max_posture_leak of it.
        lx, ly, lz = _tip_motion(J, null)
        leak = math.sqrt(lx * lx + ly * ly + lz * lz)
        if leak > max_leak:
            cut_pull = 1.0 - max_leak / leak
            for c in range(n):
                move[c] -= cut_pull * null[c]
        for c in range(n):
            total = move[c] + keep[c]
            room = upper[c] - x[c] if total > 0.0 else x[c] - lower[c]
            reach = math.sqrt(2.0 * braking * max(room, 0.0))
            if attempt == 0 and abs(total) > reach:
                ratio = reach / abs(total)
                h[c] = max(h[c] * ratio * ratio, 1e-6)
                turn = min(turn, ratio)
                again = True
        if not again:
            break

    # 4. q̇ = keep + α move: every joint within −r⁻ ≤ q̇ ≤ r⁺ (velocity limit and braking
    # reach), the kept motion scaled down only if it alone breaks a bound; within the last
    # ``wall`` of a joint's room the speed the slowable motion may drive it towards that limit
    # falls linearly to zero (v_lim · room / wall).
    up = np.empty(n)
    down = np.empty(n)
    keep_scale = 1.0
    unusable = False
    for c in range(n):
        v_lim = 1.0 / inverse_speed[c]
        up[c] = min(v_lim, math.sqrt(2.0 * braking * max(upper[c] - x[c], 0.0)))
        down[c] = min(v_lim, math.sqrt(2.0 * braking * max(x[c] - lower[c], 0.0)))
        unusable |= not math.isfinite(keep[c] + move[c])
        if keep[c] > up[c]:
            keep_scale = min(keep_scale, up[c] / keep[c])
        elif keep[c] < -down[c]:
            keep_scale = min(keep_scale, down[c] / -keep[c])
    alpha = 1.0
    for c in range(n):
        a0, b0 = keep_scale * keep[c], move[c]
        v_lim = 1.0 / inverse_speed[c]
        if b0 > 1e-15:
            bound = up[c]
            if wall > 0.0:
                bound = min(bound, v_lim * max(upper[c] - x[c], 0.0) / wall)
            alpha = min(alpha, max((bound - a0) / b0, 0.0))
        elif b0 < -1e-15:
            bound = down[c]
            if wall > 0.0:
                bound = min(bound, v_lim * max(x[c] - lower[c], 0.0) / wall)
            alpha = min(alpha, max((-bound - a0) / b0, 0.0))
    if alpha < 0.999:
        limit = _JOINT
    # The velocity setpoint carries only the feed-forward of the commanded motion, not the
    # admittance's normal motion nor the error feedback: the PD's damping kd·v_d would
    # otherwise turn each admittance correction into an immediate force step.
    excess = 0.0
    for c in range(n):
        v_ff[c] *= alpha
        e = abs(v_ff[c]) * inverse_speed[c]
        if not math.isfinite(e):
            unusable = True
        excess = max(excess, e)
    v_scale = 1.0 / excess if excess > 1.0 else 1.0

    # 3. The joint setpoint's lag δq = q_d,next − q behind the measured arm, bounded as a
    # tangential and a normal tip offset J_v(q) δq, a rotation J_ω(q) δq and per joint.
    braking_now = tip_speed > tip_cap or f_all > force_cap
    # 5. A settled hold whose tip slides faster than hold_speed brakes the slide (not the press).
    sliding = (
        hold and held > HOLD_SETTLE and mode == CONTACT and tangential_speed > hold_speed
    ) and not braking_now
    lt, ln = lag_t, lag_n
    if mode == APPROACH or (mode == CONTACT and f_n < release_threshold):
        ln = min(ln, lag_a)  # nothing pressed: no press stored to spring back when it is gone
    if braking_now:
        lt = ln = BRAKE_LAG_RATIO * lag_t
        limit = _SPEED if tip_speed > tip_cap else _FORCE
    elif sliding:
        lt = BRAKE_LAG_RATIO * lag_t
    dq = np.empty(n)
    worst = 0.0
    for c in range(n):
        q_next = x[c] if unusable else x[c] + dt * (keep_scale * keep[c] + alpha * move[c])
        dq[c] = min(max(q_next, lower[c]), upper[c]) - q_m[c]
        worst = max(worst, abs(dq[c]))
    rx, ry, rz, ox, oy, oz = _lag_offsets(J_m, dq)
    E = np.empty((6, 1))  # (the excess to take back, solved in place)
    for _ in range(2):  # (twice: the damping leaves a little of the excess the first time)
        # The tangential and the rotation excess, taken from those parts alone by the least
        # joint change that keeps the rest: the press stays.
        on = ox * mx + oy * my + oz * mz
        sx, sy, sz = ox - on * mx, oy - on * my, oz - on * mz
        ot = math.sqrt(sx * sx + sy * sy + sz * sz)
        rot = math.sqrt(rx * rx + ry * ry + rz * rz)
        if not math.isfinite(ot + rot) or (ot <= lt * (1.0 + 1e-9) and rot <= lag_r * (1.0 + 1e-9)):
            break  # (nothing to take back, or nothing usable to take it back with)
        cut_r = 1.0 - lag_r / rot if rot > lag_r else 0.0
        cut_t = 1.0 - lt / ot if ot > lt else 0.0
        E[0, 0], E[1, 0], E[2, 0] = -cut_r * rx, -cut_r * ry, -cut_r * rz
        E[3, 0], E[4, 0], E[5, 0] = -cut_t * sx, -cut_t * sy, -cut_t * sz
        _solve_task(J_m, h, E, damping2)  # (weighted as the task: a joint at a limit is spared)
        worst = 0.0
        for c in range(n):
            d = 0.0
            for r in range(6):
                d += J_m[r, c] * E[r, 0]
            d *= h[c]
            dq[c] = min(max(q_m[c] + dq[c] + d, lower[c]), upper[c]) - q_m[c]
            worst = max(worst, abs(dq[c]))
        rx, ry, rz, ox, oy, oz = _lag_offsets(J_m, dq)
    on = ox * mx + oy * my + oz * mz
    ot = math.sqrt(max(ox * ox + oy * oy + oz * oz - on * on, 0.0))
    rot = math.sqrt(rx * rx + ry * ry + rz * rz)
    c_lag = 1.0
    if ot > lt:
        c_lag = lt / ot
    if abs(on) > ln:
        c_lag = min(c_lag, ln / abs(on))
    if rot > lag_r:
        c_lag = min(c_lag, lag_r / rot)
    if worst > lag_q:
        c_lag = min(c_lag, lag_q / worst)

    for c in range(n):
        q_next = min(max(q_m[c] + c_lag * dq[c], lower[c]), upper[c])
        out[c] = q_next
        at_limit = q_next <= lower[c] or q_next >= upper[c]
        out[n + c] = 0.0 if at_limit or braking_now or sliding or unusable else v_ff[c] * v_scale
        out[2 * n + c] = tau_ff[c]
    # The setpoint advances, and the tangential velocity is kept, by the share the joints
    # carry out (nothing stored against a limit; it ramps up again from there).
    cut = (1.0 - alpha) * dt
    ex, ey, ez = ex - cut * tx, ey - cut * ty, ez - cut * tz
    lead = math.sqrt(ex * ex + ey * ey + ez * ez)
    if lead > max_offset:
        c = max_offset / lead
        ex, ey, ez = c * ex, c * ey, c * ez
    out[k], out[k + 1], out[k + 2] = p_tip[0] + ex, p_tip[1] + ey, p_tip[2] + ez
    out[i], out[i + 1], out[i + 2] = mx, my, mz
    out[j], out[j + 1], out[j + 2] = alpha * tx, alpha * ty, alpha * tz
    out[mode_at] = mode
    out[timer_at] = timer
    out[travel_at] = travel
    out[limit_at] = limit
    out[ph], out[ph + 1], out[ph + 2] = hx, hy, hz
    out[zh], out[zh + 1], out[zh + 2] = ax, ay, az
    out[pressed_at] = pressed
    out[held_at] = held
