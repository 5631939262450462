"""The hybrid force/motion law (pure, against a toy Cartesian robot and a spring wall), its
invariants (hypothesis), the scripted-operator helpers, and the LeafSystems' ports.

The toy robot has joints q = [x, y, z, rx, ry, rz, s]: the tip is at (x + s, y, z) and the small
rotation r turns the tool axis, so its Jacobian is exact and constant; joint 7 is redundant with
joint 1, which leaves a one-dimensional null space for the posture.
"""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleop_vf.control.admittance import (
    APPROACH,
    BRAKE_LAG_RATIO,
    CONTACT,
    HOLD_SETTLE,
    LIMITS,
    PRESS_MEMORY,
    RETREAT,
    RETREAT_SETPOINT,
    AdmittanceGains,
    HybridForceMotionLaw,
)
from teleop_vf.control.schedule import SetpointSchedule
from teleop_vf.field.mesh import SurfaceNormalLookup, smoothed_vertex_normals

DT = 1e-3
LOWER = np.array([-1.0, -1.0, -1.0, -0.5, -0.5, -0.5, -0.2])
UPPER = -LOWER
SPEED = np.array([0.5, 0.5, 0.5, 2.0, 2.0, 2.0, 0.5])
J_TOY = np.zeros((6, 7))
J_TOY[:3, 3:6] = np.eye(3)  # ω from the rotation joints
J_TOY[3:, :3] = np.eye(3)  # v from the translation joints
J_TOY[3, 6] = 1.0  # s slides along x too
UP = np.array([0.0, 0.0, 1.0])
STATION_TEST = Path(__file__).resolve().parents[1] / "configs" / "station_test.yaml"


def toy_kinematics(q):
    """Tip position and tool axis of the toy robot (axis −z turned by the rotation vector)."""
    p = np.array([q[0] + q[6], q[1], q[2]])
    r = q[3:6]
    angle = np.linalg.norm(r)
    z = np.array([0.0, 0.0, -1.0])
    if angle > 0:
        k = r / angle
        z = z * np.cos(angle) + np.cross(k, z) * np.sin(angle) + k * (k @ z) * (1 - np.cos(angle))
    return p, z


def make_law(**overrides) -> HybridForceMotionLaw:
    gains = AdmittanceGains(**overrides)
    return HybridForceMotionLaw(gains, LOWER, UPPER, SPEED, DT, posture=np.zeros(7))


def wall_force(p, height=0.0, stiffness=3000.0):
    """A frictionless floor at z = height, pushing up in proportion to the penetration."""
    return np.array([0.0, 0.0, stiffness * max(0.0, height - p[2])])


def run(
    law, x, steps, *, command=(0, 0, 0), force=10.0, normal=UP, height=0.0, log=None, axis=None
):
    """Close the loop on the toy robot, assuming the arm tracks q_d exactly; the force
    reaches the controller one step late, as the plant's sampled contact results do."""
    s = law.layout
    f = wall_force(toy_kinematics(x[s.q_d])[0], height)
    for _ in range(steps):
        p, z = toy_kinematics(x[s.q_d])
        x = law.step(
            x, np.asarray(command, float), force, normal, f, p, z, J_TOY, np.zeros(7),
            axis_command=axis,
        )  # fmt: skip
        f = wall_force(p, height)
        if log is not None:
            log.append((x.copy(), f[2]))
    return x


def start(law, z0=0.01):
    q = np.array([0.0, 0.0, z0, 0.0, 0.0, 0.0, 0.0])
    p, z = toy_kinematics(q)
    return law.initial_state(q, p, z, np.zeros(7))


# ---------------------------------------------------------------------------------------------
# The law


def test_approach_at_the_fixed_speed_then_regulate_the_force_to_the_setpoint():
    law = make_law(approach_speed=0.02)
    s = law.layout
    log = []
    x = run(law, start(law, z0=0.01), 1500, force=8.0, log=log)
    modes = np.array([entry[0][s.mode] for entry in log])
    forces = np.array([entry[1] for entry in log])
    touchdown = int(np.argmax(modes == CONTACT))
    # 1 cm at 2 cm/s: about 0.5 s, plus the few steps to build 1 N.
    assert 0.45 < touchdown * DT < 0.56
    assert np.all(modes[:touchdown] == APPROACH)
    # During the approach the setpoint descends at the fixed speed.
    z_setpoint = np.array([entry[0][s.p_d][2] for entry in log[:touchdown]])
    np.testing.assert_allclose(np.diff(z_setpoint[5:]), -0.02 * DT, rtol=1e-6)
    assert np.all(modes[touchdown:] == CONTACT)
    assert abs(forces[-1] - 8.0) < 0.01
    assert forces.max() < 8.0 * 1.1  # no overshoot worth the name
    assert x[s.mode] == CONTACT


def test_tangential_command_slides_without_changing_the_force():
    law = make_law()
    s = law.layout
    x = run(law, start(law), 1000, force=5.0)
    p0 = x[s.p_d].copy()
    # A command with a normal component: only its tangential part is followed.
    x = run(law, x, 1000, command=(0.03, -0.01, 0.5), force=5.0)
    moved = x[s.p_d] - p0
    # 1 s at v = (0.03, −0.01) m/s, less what the acceleration limit a = 0.5 m/s² costs at the
    # start, |v|²/(2a) − |v|·dt/2 along v in discrete steps.
    v = np.array([0.03, -0.01])
    expected = v - v * np.linalg.norm(v) / (2 * 0.5) + v * DT / 2
    np.testing.assert_allclose(moved[:2], expected, atol=1e-6)
    assert abs(moved[2]) < 1e-5
    p, _ = toy_kinematics(x[s.q_d])
    assert abs(wall_force(p)[2] - 5.0) < 0.01
    np.testing.assert_allclose(x[s.v_t], [0.03, -0.01, 0.0], atol=1e-12)


def test_the_velocity_setpoint_is_the_commanded_motion_only():
    """kd·v_d of the admittance's normal motion would chatter (see control.py)."""
    law = make_law()
    s = law.layout
    x = run(law, start(law), 1000, force=5.0)
    x = run(law, x, 200, command=(0.02, 0.0, 0.0), force=12.0)  # force still rising
    J_v = J_TOY[3:]
    np.testing.assert_allclose(J_v @ x[s.v_d], [0.02, 0.0, 0.0], atol=1e-4)


def test_the_tool_axis_turns_towards_the_inward_normal():
    law = make_law(normal_filter_time=0.0)
    s = law.layout
    tilted = np.array([np.sin(0.3), 0.0, np.cos(0.3)])
    log = []
    run(law, start(law, z0=0.05), 600, normal=tilted, log=log)
    angles = [np.arccos(-toy_kinematics(x[s.q_d])[1] @ tilted) for x, _ in log]
    assert angles[0] > 0.29 and angles[-1] < 0.01
    assert np.all(np.diff(angles) <= 1e-12)  # monotone


def test_the_tool_axis_turns_towards_a_commanded_axis_and_slides_tilted():
    """An orientation fixture's axis, tilted 0.4 rad (beyond tilt_stop, 0.45, it would stop
    the tool if the tilt were measured against −n): the axis turns to it and the tool slides
    at the commanded speed with it. A command given against another normal is carried to the
    law's (the same lean), and a zero command is −n."""
    law = make_law(normal_filter_time=0.0)
    s = law.layout
    lean = np.array([np.sin(0.4), 0.0, -np.cos(0.4)])
    log = []
    x = run(law, start(law), 1500, force=5.0, axis=lean, log=log)
    z = toy_kinematics(x[s.q_d])[1]
    assert np.arccos(np.clip(z @ lean, -1, 1)) < 0.01
    x = run(law, x, 600, command=(0.0, 0.02, 0.0), force=5.0, axis=lean)
    np.testing.assert_allclose(J_TOY[3:] @ x[s.v_d], [0.0, 0.02, 0.0], atol=1e-4)
    assert LIMITS[int(x[s.limit])] == "none"
    # The same lean given against a normal turned about y: the law's filtered normal is still
    # about UP (a slow filter), so the command is carried back to it, as if given against UP.
    slow = make_law(normal_filter_time=1.0, max_axis_rate=1e3)  # (one step: an unlimited turn)
    turn = 0.2
    other = np.array([np.sin(turn), 0.0, np.cos(turn)])
    c, r = np.cos(turn), np.sin(turn)
    carried = np.array([c * lean[0] + r * lean[2], lean[1], -r * lean[0] + c * lean[2]])
    assert np.arccos(np.clip(carried @ -other, -1, 1)) == pytest.approx(0.4)
    p, z = toy_kinematics(x[s.q_d])
    f = wall_force(p)

    def step(normal, axis):
        return slow.step(
            x, np.zeros(3), 5.0, normal, f, p, z, J_TOY, np.zeros(7), axis_command=axis
        )

    reference = step(UP, lean)
    assert np.abs(step(other, carried) - reference)[s.q_d].max() < 1e-5  # m off UP by 2e-4
    assert np.abs(step(other, lean) - reference)[s.q_d].max() > 1e-4
    none = law.step(x, np.zeros(3), 5.0, UP, f, p, z, J_TOY, np.zeros(7))
    zero = law.step(x, np.zeros(3), 5.0, UP, f, p, z, J_TOY, np.zeros(7), axis_command=np.zeros(3))
    minus_n = law.step(x, np.zeros(3), 5.0, UP, f, p, z, J_TOY, np.zeros(7), axis_command=-UP)
    np.testing.assert_array_equal(none, zero)
    np.testing.assert_allclose(none, minus_n, atol=1e-15)


def test_a_hold_or_a_jumping_axis_target_does_not_step_the_orientation():
    """Turning toward a tilted axis command: the hold's first step keeps the joint velocity
    setpoint's turn within 5 % (it did drop the turn at once, and the arm lurched) and turns the
    tracked axis toward the measured one by max_axis_rate·dt, and so does a target that jumps
    by 0.4 rad; a hold ends with the tracked axis on the measured one."""
    law = make_law(normal_filter_time=0.0)
    s = law.layout
    lean = np.array([np.sin(0.4), 0.0, -np.cos(0.4)])
    x = run(law, start(law), 100, force=5.0, axis=lean)
    p, z = toy_kinematics(x[s.q_d])
    f, zeros = wall_force(p), np.zeros(3)

    def step(axis, hold=False):
        return law.step(
            x, zeros, 5.0, UP, f, p, z, J_TOY, np.zeros(7), axis_command=axis, hold=hold
        )

    turning, held = step(lean), step(lean, hold=True)
    spin = np.abs(turning[s.v_d][3:6]).max()
    assert spin > 0.1  # still turning
    assert np.abs(held[s.v_d][3:6] - turning[s.v_d][3:6]).max() < 0.05 * spin

    def angle(a, b):
        return np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))

    a0 = x[s.tracked_axis]
    assert angle(a0, held[s.tracked_axis]) == pytest.approx(law.gains.max_axis_rate * DT)
    assert angle(held[s.tracked_axis], z) < angle(a0, z)
    other = np.array([-np.sin(0.4), 0.0, -np.cos(0.4)])
    assert angle(a0, step(other)[s.tracked_axis]) == pytest.approx(law.gains.max_axis_rate * DT)
    for _ in range(2000):  # a long hold: the tracked axis ends on the measured one
        p, z = toy_kinematics(x[s.q_d])
        x = law.step(
            x, zeros, 5.0, UP, wall_force(p), p, z, J_TOY, np.zeros(7), axis_command=lean,
            hold=True,
        )  # fmt: skip
    assert angle(x[s.tracked_axis], toy_kinematics(x[s.q_d])[1]) < 1e-3


def test_contact_is_released_only_after_a_spell_without_force():
    law = make_law(release_time=0.0505)
    s = law.layout
    x = run(law, start(law), 1000, force=5.0)
    assert x[s.mode] == CONTACT
    # The floor drops away by 5 cm: no force.
    for k in range(60):
        p, z = toy_kinematics(x[s.q_d])
        x = law.step(x, np.zeros(3), 5.0, UP, np.zeros(3), p, z, J_TOY, np.zeros(7))
        assert x[s.mode] == (CONTACT if k < 50 else APPROACH)


def test_a_negative_setpoint_lifts_off_along_the_command_then_approaches_again():
    law = make_law(approach_speed=0.02)
    s = law.layout
    x = run(law, start(law), 1000, force=5.0)
    assert x[s.mode] == CONTACT
    z0 = x[s.p_d][2]
    # Outward at 2 cm/s for 0.5 s, with a tangential part that is dropped: 1 cm straight up.
    log = []
    x = run(law, x, 500, command=(0.03, 0.0, 0.02), force=RETREAT_SETPOINT, log=log)
    assert all(entry[0][s.mode] == RETREAT for entry in log)
    np.testing.assert_allclose(x[s.p_d] - [0.0, 0.0, z0], [0.0, 0.0, 0.01], atol=1e-9)
    assert log[-1][1] == 0.0  # off the floor: no force
    # No command, or one into the surface: it stays where it is, without force.
    for command in ((0.0, 0.0, 0.0), (0.0, 0.0, -0.05)):
        p = x[s.p_d].copy()
        x = run(law, x, 300, command=command, force=RETREAT_SETPOINT)
        np.testing.assert_allclose(x[s.p_d], p, atol=1e-12)
        assert x[s.mode] == RETREAT
    # A setpoint again: approach at the fixed speed and regulate the force.
    log = []
    x = run(law, x, 1500, force=5.0, log=log)
    modes = np.array([entry[0][s.mode] for entry in log])
    assert modes[0] == APPROACH and x[s.mode] == CONTACT
    touchdown = int(np.argmax(modes == CONTACT))
    assert 0.4 < touchdown * DT < 0.7  # ≈ 1 cm (and the compression) at 2 cm/s
    assert abs(log[-1][1] - 5.0) < 0.05


def test_the_setpoint_leads_the_tip_by_at_most_the_offset_bound():
    law = make_law(max_setpoint_offset=0.004)
    s = law.layout
    x = start(law)
    frozen_tip, z = toy_kinematics(x[s.q_d])  # the arm is stuck: p(q_d) never changes
    for _ in range(500):
        x = law.step(
            x, np.array([0.1, 0, 0]), 5.0, UP, np.zeros(3), frozen_tip, z, J_TOY, 0 * SPEED
        )
        assert np.linalg.norm(x[s.p_d] - frozen_tip) <= 0.004 + 1e-12


def test_damped_least_squares_meets_the_task_on_a_well_conditioned_arm():
    law = make_law(damping=1e-4, posture_gain=0.0, orientation_weight=1.0)
    s = law.layout
    x = start(law, z0=0.3)
    x[s.mode] = CONTACT
    p, z = toy_kinematics(x[s.q_d])
    force = np.array([0.0, 0.0, 5.0])  # at the setpoint: no normal motion
    x1 = law.step(x, np.array([0.01, 0.02, 0.0]), 5.0, -z, force, p, z, J_TOY, np.zeros(7))
    q_dot = (x1[s.q_d] - x[s.q_d]) / DT
    # The first step's velocity is what the acceleration limit allows, along the command; the
    # tip is asked for it plus the position feedback on the step's own lead.
    v_t = 0.5 * DT * np.array([1.0, 2.0, 0.0]) / 5**0.5
    task = np.r_[np.zeros(3), v_t * (1 + law.gains.position_gain * DT)]
    np.testing.assert_allclose(J_TOY @ q_dot, task, atol=1e-8)


def test_the_posture_acts_only_in_the_null_space():
    law = HybridForceMotionLaw(
        AdmittanceGains(posture_gain=5.0), LOWER, UPPER, SPEED, DT, posture=np.r_[np.zeros(6), 0.1]
    )
    s = law.layout
    x = start(law, z0=0.3)
    x[s.mode] = CONTACT
    p, z = toy_kinematics(x[s.q_d])
    for _ in range(600):
        x = law.step(x, np.zeros(3), 5.0, UP, np.array([0, 0, 5.0]), p, z, J_TOY, np.zeros(7))
        p, z = toy_kinematics(x[s.q_d])
    # The redundant joint moved towards its posture while the tip stayed put.
    assert x[s.q_d][6] > 0.05
    np.testing.assert_allclose(p, [0.0, 0.0, 0.3], atol=1e-4)


def near_singular_jacobian(seed: int, gap: float) -> np.ndarray:
    """A random 6 × 7 Jacobian with two translation rows ``gap`` apart (all but singular for a
    small gap)."""
    rng = np.random.default_rng(seed)
    J = rng.normal(0.0, 0.5, (6, 7))
    J[4] = J[3] + gap * rng.normal(0.0, 0.5, 7)
    return J


def standing_step(law, J, tool_axis=(0.0, 0.0, -1.0), lagging=False):
    """One step of ``law`` standing in contact at its force setpoint at q = 0, the tip at
    (0, 0, 0.3) on the floor's normal, with the tool axis ``tool_axis``; ``lagging``: the axis
    tracked has reached −n and the tool lags it. Returns (x, next x)."""
    s = law.layout
    p, z = np.array([0.0, 0.0, 0.3]), np.asarray(tool_axis, float)
    x = law.initial_state(np.zeros(7), p, z, np.zeros(7))
    x[s.mode] = CONTACT
    if lagging:
        x[s.normal] = UP
        x[s.tracked_axis] = -UP
    nxt = law.step(x, np.zeros(3), 5.0, UP, np.array([0.0, 0.0, 5.0]), p, z, J, np.zeros(7))
    return x, nxt


@given(
    seed=st.integers(0, 2**32 - 1),
    gap=st.floats(1e-6, 1.0),
    away=st.lists(st.floats(-0.8, 0.8), min_size=7, max_size=7),
)
def test_the_posture_moves_the_tip_no_faster_than_its_leak_bound(seed, gap, away):
    """Standing in contact at the setpoint, with the posture far off and a Jacobian that may be
    all but singular (two of its rows nearly parallel): one step's tip motion, the posture's
    leak through the damped inverse, stays within max_posture_leak."""
    J = near_singular_jacobian(seed, gap)
    gains = AdmittanceGains(posture_gain=5.0)
    law = HybridForceMotionLaw(gains, LOWER, UPPER, SPEED, DT, posture=np.asarray(away))
    x, nxt = standing_step(law, J)
    tip = J[3:] @ (nxt[law.layout.q_d] - x[law.layout.q_d]) / DT
    assert np.linalg.norm(tip) <= gains.max_posture_leak * (1.0 + 1e-6) + 1e-9


@given(
    seed=st.integers(0, 2**32 - 1),
    gap=st.floats(1e-6, 1.0),
    tilt=st.floats(0.05, 1.2),
)
def test_turning_the_tool_moves_the_tip_no_faster_than_its_leak_bound(seed, gap, tilt):
    """Standing in contact at the setpoint, the tool axis lagging the one tracked by ``tilt``
    (rad), with a Jacobian whose rotation rows share the joints of its translation rows and may
    be all but singular: one step's tip motion, the turn's leak through the damped inverse,
    stays within max_turn_leak."""
    J = near_singular_jacobian(seed, gap)
    gains = AdmittanceGains(posture_gain=0.0)
    law = HybridForceMotionLaw(gains, LOWER, UPPER, SPEED, DT, posture=np.zeros(7))
    x, nxt = standing_step(law, J, [np.sin(tilt), 0.0, -np.cos(tilt)], lagging=True)
    tip = J[3:] @ (nxt[law.layout.q_d] - x[law.layout.q_d]) / DT
    assert np.linalg.norm(tip) <= gains.max_turn_leak * (1.0 + 1e-6) + 1e-9


@given(
    seed=st.integers(0, 2**32 - 1),
    gap=st.floats(1e-6, 1.0),
    tilt=st.floats(0.05, 1.2),
)
def test_turning_the_tool_takes_at_most_its_share_of_each_joint(seed, gap, tilt):
    """Standing in contact at the setpoint, the tool axis lagging the one tracked by ``tilt``
    (rad), over Jacobians that may be all but singular: one step's joint velocities, the
    turn's alone, stay within max_turn_share of each joint's velocity bound."""
    J = near_singular_jacobian(seed, gap)
    gains = AdmittanceGains(posture_gain=0.0, max_turn_leak=1e9)  # (the share alone)
    law = HybridForceMotionLaw(gains, LOWER, UPPER, SPEED, DT, posture=np.zeros(7))
    x, nxt = standing_step(law, J, [np.sin(tilt), 0.0, -np.cos(tilt)], lagging=True)
    q_dot = (nxt[law.layout.q_d] - x[law.layout.q_d]) / DT
    bound = gains.max_turn_share * gains.joint_velocity_fraction * SPEED
    assert np.all(np.abs(q_dot) <= bound * (1.0 + 1e-6) + 1e-12)


def test_a_hold_keeps_no_tangential_lead():
    """A setpoint that leads the tip along the surface when a hold begins is not released as
    motion: the hold's first step keeps only the lead along the normal."""
    law = make_law(normal_filter_time=0.0)
    s = law.layout
    x = start(law, z0=0.3)
    x[s.mode] = CONTACT
    p, z = toy_kinematics(x[s.q_d])
    x[s.p_d] = p + np.array([0.002, -0.001, 0.0005])
    nxt = law.step(
        x, np.zeros(3), 5.0, UP, np.array([0.0, 0.0, 5.0]), p, z, J_TOY, np.zeros(7), hold=True
    )
    lead = nxt[s.p_d] - p
    assert np.linalg.norm(lead[:2]) <= 1e-12
    assert lead[2] == pytest.approx(0.0005, abs=1e-4)
    free = law.step(x, np.zeros(3), 5.0, UP, np.array([0.0, 0.0, 5.0]), p, z, J_TOY, np.zeros(7))
    assert np.linalg.norm((free[s.p_d] - p)[:2]) > 1e-3  # (not held: the lead is kept)


@given(speed=st.floats(0.0, 0.1), steps=st.integers(1, 200))
def test_a_hold_keeps_where_the_tip_stopped_within_the_settling_time(speed, steps):
    """While the hold settles, a tip still sliding faster than ``hold_speed`` moves the held
    position with it (the hold keeps where the tool stopped, not where it began); after the
    settling time, or slower, the position stays latched."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    x = start(law, z0=0.3)
    x[s.mode] = CONTACT
    p, z = toy_kinematics(x[s.q_d])
    f = np.array([0.0, 0.0, 5.0])
    v = np.r_[speed, np.zeros(6)]  # the measured tip velocity (speed, 0, 0), along the surface
    x = law.step(x, np.zeros(3), 5.0, UP, f, p, z, J_TOY, np.zeros(7), hold=True)
    began = x[s.p_hold].copy()
    for k in range(steps):
        moved = p + np.array([1e-4 * (k + 1), 0.0, 0.0])
        settling = x[s.held] + DT <= HOLD_SETTLE
        x = law.step(
            x, np.zeros(3), 5.0, UP, f, p, z, J_TOY, np.zeros(7), v=v, p_measured=moved,
            hold=True,
        )  # fmt: skip
        if settling and speed > g.hold_speed:
            np.testing.assert_array_equal(x[s.p_hold], moved)
            began = moved
        else:
            np.testing.assert_array_equal(x[s.p_hold], began)


def test_bad_gains_and_limits_are_refused():
    with pytest.raises(ValueError, match="force_gain"):
        make_law(force_gain=0.0)
    with pytest.raises(ValueError, match="posture"):
        HybridForceMotionLaw(AdmittanceGains(), LOWER, UPPER, SPEED, DT, posture=np.zeros(3))
    with pytest.raises(ValueError, match="margin"):
        HybridForceMotionLaw(AdmittanceGains(), LOWER, LOWER + 0.01, SPEED, DT, np.zeros(7))
    with pytest.raises(ValueError, match="time_step"):
        HybridForceMotionLaw(AdmittanceGains(), LOWER, UPPER, SPEED, 0.0, np.zeros(7))


finite = st.floats(-1e3, 1e3, allow_nan=False)
anything = st.one_of(finite, st.just(np.nan), st.just(np.inf), st.just(-np.inf))
vector = st.lists(anything, min_size=3, max_size=3).map(np.array)


@given(
    q=st.lists(st.floats(-1.5, 1.5), min_size=7, max_size=7).map(np.array),
    command=vector,
    normal=vector,
    force=vector,
    setpoint=anything,
    mode=st.sampled_from([APPROACH, CONTACT, RETREAT]),
    seed=st.integers(0, 2**16),
)
def test_any_input_keeps_the_joint_setpoints_finite_and_within_the_limits(
    q, command, normal, force, setpoint, mode, seed
):
    law = make_law()
    s = law.layout
    rng = np.random.default_rng(seed)
    J = J_TOY + 0.3 * rng.standard_normal((6, 7))
    x = law.initial_state(q, rng.standard_normal(3), rng.standard_normal(3) + 0.1, np.zeros(7))
    x[s.mode] = mode
    p, z = rng.standard_normal(3), rng.standard_normal(3)
    z /= np.linalg.norm(z)
    x1 = law.step(x, command, setpoint, normal, force, p, z, J, np.zeros(7))
    assert np.isfinite(x1).all()
    q_d = x1[s.q_d]
    assert np.all(q_d >= LOWER + 0.05 - 1e-12) and np.all(q_d <= UPPER - 0.05 + 1e-12)
    step = np.abs(q_d - x[s.q_d]) / DT
    assert np.all(step <= 0.9 * SPEED * (1 + 1e-9))
    assert np.all(np.abs(x1[s.v_d]) <= 0.9 * SPEED * (1 + 1e-9))
    # Towards a limit no joint moves faster than it could stop within its room.
    g = law.gains
    room = np.where(q_d > x[s.q_d], law.upper - x[s.q_d], x[s.q_d] - law.lower)
    reach = np.sqrt(2 * g.joint_braking * np.maximum(room, 0.0))
    assert np.all(step <= reach * (1 + 1e-9) + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(x1[s.normal]), 1.0)
    assert np.linalg.norm(x1[s.v_t]) <= 0.15 + 1e-12
    # Speed-ups at the acceleration bound; slow-downs may be faster.
    assert np.linalg.norm(x1[s.v_t]) <= np.linalg.norm(x[s.v_t]) + 0.5 * DT + 1e-12


@given(
    row=st.integers(0, 5),
    column=st.integers(0, 6),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
    lag=st.lists(st.floats(-0.05, 0.05), min_size=7, max_size=7).map(np.array),
    seed=st.integers(0, 2**16),
)
def test_a_non_finite_measured_jacobian_keeps_the_joint_setpoints_finite(
    row, column, bad, lag, seed
):
    """The lag's bounds, measured through J(q), are met whatever that Jacobian holds: a
    non-finite entry raises nothing, and the joint setpoints stay finite within the limits."""
    law = make_law()
    s = law.layout
    x, p, _ = settled(law, np.random.default_rng(seed), UP, CONTACT)
    q = x[s.q_d].copy()
    x[s.q_d] = np.clip(q + lag, law.lower, law.upper)
    p_d, z_d = toy_kinematics(x[s.q_d])
    J_m = J_TOY.copy()
    J_m[row, column] = bad
    x1 = law.step(
        x, np.zeros(3), 10.0, UP, 10.0 * UP, p_d, z_d, J_TOY, np.zeros(7),
        q=q, p_measured=p, J_measured=J_m,
    )  # fmt: skip
    q_d = x1[s.q_d]
    assert np.isfinite(q_d).all()
    assert np.all(q_d >= law.lower - 1e-12) and np.all(q_d <= law.upper + 1e-12)


@given(
    command=vector,
    normal=vector,
    force=vector,
    setpoint=st.one_of(st.floats(-1e3, -1e-300), st.just(-np.inf)),
    mode=st.sampled_from([APPROACH, CONTACT, RETREAT]),
    seed=st.integers(0, 2**16),
)
def test_a_retreat_never_moves_the_setpoint_into_the_surface(
    command, normal, force, setpoint, mode, seed
):
    """Whatever the command, force, normal and the tangential velocity still ramping down,
    the setpoint moves outward along the (new) normal by at most max_normal_speed·dt."""
    law = make_law()
    s = law.layout
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.5, 0.5, 7)
    p, z = toy_kinematics(q)
    x = law.initial_state(q, p, z, np.zeros(7))
    x[s.mode] = mode
    v_t = rng.standard_normal(3)
    x[s.v_t] = 0.15 * rng.uniform() * v_t / np.linalg.norm(v_t)
    x1 = law.step(x, command, setpoint, normal, force, p, z, J_TOY, np.zeros(7))
    if not np.isfinite(setpoint):
        assert x1[s.mode] != RETREAT  # a non-finite setpoint means zero, not a retreat
        return
    assert x1[s.mode] == RETREAT
    lift = (x1[s.p_d] - x[s.p_d]) @ x1[s.normal]
    assert -1e-15 <= lift <= law.gains.max_normal_speed * DT * (1 + 1e-9)


def unit(v):
    return np.asarray(v, float) / np.linalg.norm(v)


unit_vector = (
    st.lists(st.floats(-1, 1), min_size=3, max_size=3)
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(unit)
)
command_vector = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3).map(np.array)


def settled(law, rng, normal, mode, v_t_scale=0.15):
    """A state at a random configuration on the normal ``normal`` (filtered normal = input, no
    lead stored), in ``mode``, with a random tangential velocity up to ``v_t_scale``."""
    s = law.layout
    q = rng.uniform(-0.4, 0.4, 7)
    p, z = toy_kinematics(q)
    x = law.initial_state(q, p, z, np.zeros(7))
    x[s.normal] = normal
    x[s.mode] = mode
    v = rng.standard_normal(3)
    v -= (v @ normal) * normal
    x[s.v_t] = v_t_scale * rng.uniform() * unit(v) if np.linalg.norm(v) > 1e-6 else 0.0
    return x, p, z


@given(
    normal=unit_vector,
    command=command_vector,
    force=st.floats(0.0, 100.0),
    setpoint=st.floats(0.0, 40.0),
    mode=st.sampled_from([APPROACH, CONTACT]),
    travel=st.floats(0.0, 0.05),
    seed=st.integers(0, 2**16),
)
def test_the_normal_velocity_is_bounded_and_an_approach_ends(
    normal, command, force, setpoint, mode, travel, seed
):
    """The setpoint moves inward at most ``max_inward_speed``; no faster than the approach
    while the force is below the contact threshold (the surface dropped away: it follows at
    that speed); not at all once an approach has travelled ``max_approach_travel``."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, z = settled(law, rng, normal, mode)
    x[s.travel] = travel
    f = force * normal
    x1 = law.step(x, command, setpoint, normal, f, p, z, J_TOY, np.zeros(7))
    # The tangential part is tangent to n (same normal before and after): what moves along
    # −n is the normal velocity alone.
    inward = (x1[s.p_d] - x[s.p_d]) @ -normal / DT
    assert inward <= g.max_inward_speed * (1 + 1e-9)
    if force < g.contact_threshold:
        assert inward <= g.approach_speed * (1 + 1e-9)
    if x1[s.mode] == APPROACH:
        assert x1[s.travel] <= max(travel, g.max_approach_travel) + 1e-12
        if travel >= g.max_approach_travel:
            assert abs(inward) < 1e-9


def test_an_approach_into_nothing_stops_after_its_travel():
    law = make_law(approach_speed=0.03, max_approach_travel=0.01)
    s = law.layout
    x = start(law, z0=0.5)
    log = []
    x = run(law, x, 1000, force=5.0, log=log)
    z_d = np.array([e[0][s.p_d][2] for e in log])
    assert 0.5 - z_d[-1] == pytest.approx(0.01, abs=1e-9)
    assert np.all(np.diff(z_d[-300:]) == 0.0)
    assert x[s.mode] == APPROACH and LIMITS[int(x[s.limit])] == "approach"


@given(
    normal=unit_vector,
    command=command_vector,
    force=st.floats(0.0, 60.0),
    setpoint=st.floats(0.0, 40.0),
    mode=st.sampled_from([APPROACH, CONTACT]),
    tip_speed=st.floats(0.0, 0.5),
    seed=st.integers(0, 2**16),
)
def test_the_tip_speed_is_capped_and_a_fast_tip_brakes(
    normal, command, force, setpoint, mode, tip_speed, seed
):
    """|v_t|² + w² ≤ max_tip_speed² for any command; a tip measured above the cap brakes:
    no velocity setpoint, the setpoint's lag within BRAKE_LAG_RATIO of its bound."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, z = settled(law, rng, normal, mode)
    q = x[s.q_d].copy()
    v = np.zeros(7)
    v[:3] = tip_speed * unit(rng.standard_normal(3))  # the toy tip's velocity is v[:3]
    f = force * normal
    x1 = law.step(x, command, setpoint, normal, f, p, z, J_TOY, np.zeros(7), q=q, v=v)
    w = (x1[s.p_d] - x[s.p_d]) @ -normal / DT - (x1[s.v_t] @ -normal)
    assert x1[s.v_t] @ x1[s.v_t] + w * w <= g.max_tip_speed**2 * (1 + 1e-9)
    if tip_speed > g.max_tip_speed:
        assert np.all(x1[s.v_d] == 0.0)
        offset = J_TOY[3:] @ (x1[s.q_d] - q)
        assert np.linalg.norm(offset) <= 2**0.5 * BRAKE_LAG_RATIO * g.max_tangential_lag + 1e-12


@given(
    normal=unit_vector,
    command=command_vector,
    side=unit_vector,
    force=st.floats(0.0, 80.0),
    setpoint=st.floats(0.0, 40.0),
    seed=st.integers(0, 2**16),
)
def test_a_contact_force_over_the_cap_brakes_whatever_its_direction(
    normal, command, side, force, setpoint, seed
):
    """A tip jammed against a wall beside it: the contact force's part along n may be small.
    Above ``max_contact_force`` in magnitude the law brakes as for a fast tip: no velocity
    setpoint, the lag within BRAKE_LAG_RATIO of its bound, no faster tangential setpoint."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, z = settled(law, rng, normal, CONTACT)
    q = x[s.q_d].copy()
    f = force * side
    x1 = law.step(x, command, setpoint, normal, f, p, z, J_TOY, np.zeros(7), q=q, v=np.zeros(7))
    if force > g.max_contact_force:
        assert np.all(x1[s.v_d] == 0.0)
        offset = J_TOY[3:] @ (x1[s.q_d] - q)
        assert np.linalg.norm(offset) <= 2**0.5 * BRAKE_LAG_RATIO * g.max_tangential_lag + 1e-12
        assert np.linalg.norm(x1[s.v_t]) <= np.linalg.norm(x[s.v_t]) + 1e-12


@given(
    normal=unit_vector,
    heading=unit_vector,
    command=command_vector,
    pressed=st.floats(2.0, 35.0),
    sideways=st.floats(0.0, 25.0),
    seed=st.integers(0, 2**16),
)
def test_the_tangential_speed_keeps_to_the_force_headroom(
    normal, heading, command, pressed, sideways, seed
):
    """In contact the tangential setpoint speed is at most ``headroom_speed`` times the
    headroom from the whole contact force to ``max_contact_force``: a step in the surface
    that the cloud does not show is met slowly enough for the force loop to take it up. (The
    tool on its axis, the force at its setpoint: nothing else slows it.)"""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, _ = settled(law, rng, normal, CONTACT, v_t_scale=0.0)
    across = heading - (heading @ normal) * normal
    across = unit(across) if np.linalg.norm(across) > 1e-3 else np.zeros(3)
    f = pressed * normal + sideways * across
    room = g.headroom_speed * max(g.max_contact_force - np.linalg.norm(f), 0.0)
    for _ in range(100):  # (long enough for the setpoint to reach the command's speed)
        x = law.step(x, command, pressed, normal, f, p, -normal, J_TOY, np.zeros(7))
        assert np.linalg.norm(x[s.v_t]) <= room + 1e-12


@given(
    normal=unit_vector,
    command=command_vector,
    force=st.floats(0.0, 60.0),
    lag=st.lists(st.floats(-0.05, 0.05), min_size=7, max_size=7).map(np.array),
    lead=st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3).map(np.array),
    mode=st.sampled_from([APPROACH, CONTACT, RETREAT]),
    seed=st.integers(0, 2**16),
)
def test_nothing_is_stored_beyond_the_lag_and_lead_bounds(
    normal, command, force, lag, lead, mode, seed
):
    """Whatever the setpoint's lag behind the measured arm and its lead over the tip, the next
    joint setpoint is within the lag bounds of the measured arm (tangential and normal tip
    offsets, rotation, per joint; along the normal no more than the tangential bound while
    approaching or barely touching) and the tip setpoint within the lead bound of p(q_d)."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, _ = settled(law, rng, normal, mode)
    q = x[s.q_d].copy()
    x[s.q_d] = np.clip(q + lag, law.lower, law.upper)
    p_d, z_d = toy_kinematics(x[s.q_d])
    x[s.p_d] = p_d + lead
    f = force * normal
    x1 = law.step(x, command, 10.0, normal, f, p_d, z_d, J_TOY, np.zeros(7), q=q, p_measured=p)
    dq = x1[s.q_d] - q
    offset = J_TOY[3:] @ dq
    along = offset @ normal
    tol = 1e-12
    assert abs(along) <= g.max_normal_lag + tol
    touching = x1[s.mode] == CONTACT and force < g.release_threshold
    if x1[s.mode] == APPROACH or touching:  # no press stored to spring back
        assert abs(along) <= g.max_approach_lag + tol
    assert np.linalg.norm(offset - along * normal) <= g.max_tangential_lag + tol
    assert np.linalg.norm(J_TOY[:3] @ dq) <= g.max_rotation_lag + tol
    assert np.abs(dq).max() <= g.max_joint_lag + tol
    assert np.linalg.norm(x1[s.p_d] - p_d) <= g.max_setpoint_offset + tol


@given(
    normal=unit_vector,
    press=st.floats(-0.004, 0.004),
    slide=st.lists(st.floats(-0.005, 0.005), min_size=3, max_size=3).map(np.array),
    turn=st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3).map(np.array),
    seed=st.integers(0, 2**16),
)
def test_a_lag_over_its_tangential_or_rotation_bound_keeps_the_press(
    normal, press, slide, turn, seed
):
    """A joint setpoint that lags the measured arm further than ``max_tangential_lag`` along
    the surface, or ``max_rotation_lag`` as a turn, is brought back within those bounds from
    those parts alone: the tip's lag along the normal (the press it holds) is kept as it is
    without them. (No posture pull: the toy's rotation and translation joints are apart.)"""
    law = make_law(normal_filter_time=0.0, posture_gain=0.0)
    s, g = law.layout, law.gains
    x, _, _ = settled(law, np.random.default_rng(seed), normal, CONTACT, v_t_scale=0.0)
    x[s.q_d] *= 0.5  # (away from the joint limits, which the lag may not cross)
    q = x[s.q_d].copy()
    p, _ = toy_kinematics(q)
    along = []
    for tangential, rotation in ((slide - (slide @ normal) * normal, turn), (0.0, 0.0)):
        x_lag = x.copy()
        x_lag[s.q_d][:3] += press * normal + tangential
        x_lag[s.q_d][3:6] += rotation
        p_d, z_d = toy_kinematics(x_lag[s.q_d])
        x_lag[s.p_d] = p_d  # (no lead)
        x1 = law.step(
            x_lag, np.zeros(3), 10.0, normal, 10.0 * normal, p_d, z_d, J_TOY, np.zeros(7),
            q=q, p_measured=p,
        )  # fmt: skip
        dq = x1[s.q_d] - q
        offset = J_TOY[3:] @ dq
        along.append(offset @ normal)
        assert np.linalg.norm(offset - along[-1] * normal) <= g.max_tangential_lag * (1 + 1e-6)
        assert np.linalg.norm(J_TOY[:3] @ dq) <= g.max_rotation_lag * (1 + 1e-6)
    assert abs(along[0] - along[1]) <= 1e-3 * abs(along[1]) + 1e-7  # (0.1 µm)


@given(
    normal=unit_vector,
    other=unit_vector,
    command=command_vector,
    drift=st.lists(st.floats(-0.02, 0.02), min_size=3, max_size=3).map(np.array),
    seed=st.integers(0, 2**16),
)
def test_a_hold_returns_to_where_it_began_and_ignores_the_normal(
    normal, other, command, drift, seed
):
    """In a hold the tangential velocity points back to where the hold began, at most
    ``hold_speed``, whatever the command; the normal stays the one latched, whatever comes in."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, z = settled(law, rng, normal, CONTACT, v_t_scale=0.0)
    f = 10.0 * normal
    x = law.step(x, command, 10.0, normal, f, p, z, J_TOY, np.zeros(7), hold=True)
    np.testing.assert_allclose(x[s.p_hold], p)
    moved = p + drift
    for _ in range(3):
        x = law.step(
            x, command, 10.0, other, f, p, z, J_TOY, np.zeros(7), p_measured=moved, hold=True
        )
        np.testing.assert_array_equal(x[s.normal], normal)
        v_t = x[s.v_t]
        assert np.linalg.norm(v_t) <= g.hold_speed * (1 + 1e-9)
        back = (p - moved) - ((p - moved) @ normal) * normal
        assert v_t @ back >= -1e-15
        assert np.linalg.norm(np.cross(v_t, back)) <= 1e-9 * max(np.linalg.norm(back), 1e-9)


@given(
    normal=unit_vector,
    command=command_vector,
    force=st.floats(0.0, 0.99),
    seed=st.integers(0, 2**16),
)
def test_no_tangential_motion_without_contact(normal, command, force, seed):
    """Approaching (below the contact threshold) the tangential velocity only slows down, at
    the deceleration bound, whatever the command."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    rng = np.random.default_rng(seed)
    x, p, z = settled(law, rng, normal, APPROACH)
    x1 = law.step(x, command, 10.0, normal, force * normal, p, z, J_TOY, np.zeros(7))
    before, after = np.linalg.norm(x[s.v_t]), np.linalg.norm(x1[s.v_t])
    assert after <= max(before - g.max_tangential_deceleration * DT, 0.0) + 1e-12


def _slide(law, x, command, setpoint, force, steps):
    s = law.layout
    for _ in range(steps):
        p, z = toy_kinematics(x[s.q_d])
        x = law.step(x, command, setpoint, UP, force * UP, p, z, J_TOY, np.zeros(7))
    return x


@given(setpoint=st.floats(4.0, 20.0), ratio=st.floats(0.0, 1.0), heading=st.floats(0.0, 6.3))
def test_a_lost_press_slows_the_slide_a_lagging_one_does_not(setpoint, ratio, heading):
    """Sliding at full stick while pressing with its setpoint, the force falls to a share of it
    (the surface drops away): below press_follow_ratio (0.5) of the force pressed with of late
    (its peak fading with PRESS_MEMORY) the tangential speed scales by (f − f_contact) /
    (0.5 f_peak − f_contact). A force that lags a setpoint that jumps up does not slow it.
    (The force headroom's bound, tested on its own, is set aside.)"""
    law = make_law(normal_filter_time=0.0, headroom_speed=0.0)
    s, g = law.layout, law.gains
    command = 0.05 * np.array([np.cos(heading), np.sin(heading), 0.0])
    x = start(law, z0=0.0)
    x[s.mode] = CONTACT
    x = _slide(law, x, command, setpoint, setpoint, 300)
    assert x[s.pressed] == pytest.approx(setpoint)
    force = max(ratio * setpoint, 1.01 * g.contact_threshold)
    x = _slide(law, x, command, setpoint, force, 40)
    peak = max(force, setpoint * (1.0 - DT / PRESS_MEMORY) ** 40)
    assert x[s.pressed] == pytest.approx(peak)
    lost = g.press_follow_ratio * peak
    share = min(1.0, (force - g.contact_threshold) / (lost - g.contact_threshold))
    assert x[s.mode] == CONTACT
    assert np.linalg.norm(x[s.v_t]) == pytest.approx(0.05 * share, rel=2e-3, abs=1e-9)
    # A setpoint that jumps from the force pressed with to four times it: full speed.
    x = _slide(law, start(law, z0=0.0), command, 1.5, 1.5, 1)
    x[s.mode] = CONTACT
    x = _slide(law, x, command, 1.5, 1.5, 300)
    x = _slide(law, x, command, 6.0, 1.5, 40)
    assert np.linalg.norm(x[s.v_t]) == pytest.approx(0.05, rel=1e-9)


@given(
    normal=unit_vector,
    speed=st.floats(0.0, 0.05),
    heading=st.floats(0.0, 6.3),
    seed=st.integers(0, 2**16),
)
def test_a_settled_hold_whose_tip_slides_brakes_the_slide_not_the_press(
    normal, speed, heading, seed
):
    """In a hold older than HOLD_SETTLE, a tip measured sliding faster than hold_speed gets no
    joint velocity feed-forward and a tangential lag within BRAKE_LAG_RATIO of its bound; the
    normal lag keeps its bound. Sliding slower, or in the hold's first HOLD_SETTLE, the lag
    keeps its bound."""
    law = make_law(normal_filter_time=0.0)
    s, g = law.layout, law.gains
    x, p, z = settled(law, np.random.default_rng(seed), normal, CONTACT, v_t_scale=0.0)
    f = 10.0 * normal
    side = unit(np.cross(normal, [np.cos(heading), np.sin(heading), 0.7]))
    v = np.zeros(7)
    v[:3] = speed * side  # the toy's tip velocity is its translation joints'
    lags = []
    for steps in (1, int(HOLD_SETTLE / DT) + 2):
        y = x
        for _ in range(steps):
            y = law.step(y, np.zeros(3), 10.0, normal, f, p, z, J_TOY, np.zeros(7), hold=True)
        q = y[s.q_d] - 0.004 * np.r_[side, 0, 0, 0, 0]  # an arm 4 mm behind the setpoint
        y = law.step(y, np.zeros(3), 10.0, normal, f, p, z, J_TOY, np.zeros(7), q=q, v=v, hold=True)
        dq = J_TOY[3:] @ (y[s.q_d] - q)
        lags.append((np.linalg.norm(dq - (dq @ normal) * normal), y))
    (early, _), (late, y) = lags
    assert early == pytest.approx(g.max_tangential_lag, rel=1e-6)
    if speed > g.hold_speed * (1 + 1e-9):
        assert not y[s.v_d].any()
        assert late <= BRAKE_LAG_RATIO * g.max_tangential_lag * (1 + 1e-9)
    else:
        assert late == pytest.approx(g.max_tangential_lag, rel=1e-6)


def test_near_a_joint_limit_the_tool_stops_and_the_force_is_still_regulated():
    """Driving into the edge of the arm's reach: the tangential motion fades out before the
    limit (direction kept, no joint clipped), while the force loop keeps regulating."""
    law = make_law()
    s = law.layout
    x = run(law, start(law), 1000, force=5.0)
    log = []
    x = run(law, x, 15000, command=(0.1, 0.0, 0.0), force=5.0, log=log)
    q = np.array([e[0][s.q_d] for e in log])
    forces = np.array([e[1] for e in log])
    # Joints 1 and 7 carry x: they slow down over the last reach_wall of their room and come
    # to rest there, never pushed past; so does the tip, nothing stored behind it.
    assert np.all(q <= law.upper + 1e-12)
    tip_speed = np.abs(np.diff(q[:, 0] + q[:, 6])) / DT
    assert tip_speed[:5000].max() == pytest.approx(0.1, rel=0.01)
    assert tip_speed[-1000:].max() < 1e-3
    assert LIMITS[int(x[s.limit])] == "joint"
    assert np.linalg.norm(x[s.v_t]) < 1e-3
    np.testing.assert_allclose(forces[-500:], 5.0, atol=0.05)


# ---------------------------------------------------------------------------------------------
# Scripted operator helpers


def _chain():
    """A 7-joint chain alternating z and y axes, 0.2 m apart, with a 0.1 m tool."""
    from teleop_vf.control.kinematics import SerialChain

    fixed = np.tile(np.eye(4), (7, 1, 1))
    fixed[:, 2, 3] = 0.2
    axes = np.zeros((7, 3))
    axes[::2, 2] = 1.0
    axes[1::2, 1] = 1.0
    tip = np.eye(4)
    tip[2, 3] = 0.1
    return SerialChain(fixed=fixed, axes=axes, q_index=np.arange(7), tip=tip)


@given(
    q=st.lists(st.floats(-0.9, 0.9), min_size=7, max_size=7),
    v=st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7),
    tau=st.lists(st.floats(-5.0, 5.0), min_size=7, max_size=7),
    setpoint=st.sampled_from([0.0, 5.0, 20.0, RETREAT_SETPOINT]),
    steps=st.integers(1, 4),
    hold=st.booleans(),
    tilted=st.booleans(),
)
def test_the_compiled_control_step_is_the_chain_the_force_and_the_law(
    q, v, tau, setpoint, steps, hold, tilted
):
    """ControlStep's one call gives what the law's step gives from the chain's kinematics at
    q_d, the measured arm (q, v, its tip and Jacobian) and the force from the joint torques at
    the measured q, with the hold flag; and the measured outputs."""
    from teleop_vf.control.control_step import MEASURED, ControlStep
    from teleop_vf.control.kinematics import tool_force_from_joint_torques

    chain = _chain()
    q_m = np.array([0.1, 0.5, 0.2, -1.2, 0.3, 1.0, 0.4]) + np.asarray(q)
    law = HybridForceMotionLaw(
        AdmittanceGains(), np.full(7, -2.9), np.full(7, 2.9), np.full(7, 1.5), 0.004, posture=q_m
    )
    state, torques = np.concatenate([q_m, v]), np.asarray(tau, float)
    command, normal = np.array([0.01, -0.02, 0.0]), np.array([0.1, 0.0, 1.0])
    axis = np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0]) if tilted else None
    J_m = np.empty((6, 7))
    p_m, z_m, _ = chain.kinematics(q_m, J_m)
    force = tool_force_from_joint_torques(J_m, torques)
    p, z, _ = chain.kinematics(q_m)
    x = law.initial_state(q_m, p, z, np.zeros(7))
    step = ControlStep(law, chain)
    measured = np.empty(MEASURED.size)
    step.measure(x, state, torques, measured)
    np.testing.assert_allclose(measured[MEASURED.force], force, rtol=1e-12, atol=1e-12)
    for _ in range(steps):
        J = np.empty((6, 7))
        p, z, _ = chain.kinematics(x[:7], J)
        expected = law.step(
            x, command, setpoint, normal, force, p, z, J, np.zeros(7),
            q=q_m, v=np.asarray(v, float), p_measured=p_m, J_measured=J_m, hold=hold,
            axis_command=axis,
        )  # fmt: skip
        got = np.empty_like(x)
        step.step(x, state, torques, command, setpoint, normal, hold, got, measured, axis)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)
        x = got
    np.testing.assert_allclose(measured[MEASURED.force], force, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(measured[MEASURED.position], p_m, atol=1e-15)
    np.testing.assert_allclose(measured[MEASURED.velocity], J_m[3:] @ v, atol=1e-12)
    assert measured[MEASURED.normal_force] == pytest.approx(law.normal_force(x, force), abs=1e-12)
    assert measured[MEASURED.in_contact] == float(x[law.layout.mode] == CONTACT)
    np.testing.assert_allclose(measured[MEASURED.axis], z_m, atol=1e-15)


def test_schedule_is_piecewise_constant_in_velocity_and_linear_in_force():
    schedule = SetpointSchedule([1.0, 2.0], [[0.01, 0, 0], [0, 0, 0]], [0.0, 1.0, 3.0], [5, 5, 20])
    np.testing.assert_array_equal(schedule.velocity(0.5), 0)
    np.testing.assert_array_equal(schedule.velocity(1.0), [0.01, 0, 0])
    np.testing.assert_array_equal(schedule.velocity(1.99), [0.01, 0, 0])
    np.testing.assert_array_equal(schedule.velocity(7.0), 0)
    for t in (-1.0, 0.0, 0.5, 1.0, 2.2, 3.0, 9.0):
        assert schedule.force(t) == pytest.approx(np.interp(t, [0, 1, 3], [5, 5, 20]))
    with pytest.raises(ValueError, match="increasing"):
        SetpointSchedule([1.0, 1.0], [[0, 0, 0]] * 2, [0.0], [5.0])
    with pytest.raises(ValueError, match="pair up"):
        SetpointSchedule([1.0], [[0, 0, 0]], [0.0, 1.0], [5.0])
    with pytest.raises(ValueError, match="finite"):
        SetpointSchedule([1.0], [[np.nan, 0, 0]], [0.0], [5.0])


def icosphere_like(n=2000, radius=0.1):
    """A closed triangulated sphere with outward (counter-clockwise) faces."""
    from scipy.spatial import ConvexHull

    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    points = radius * np.column_stack(
        [np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]
    )
    faces = ConvexHull(points).simplices.copy()
    a, b, c = (points[faces[:, k]] for k in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a) < 0
    faces[inward] = faces[inward][:, ::-1]
    return points, faces


def test_smoothed_normals_and_their_lookup_are_outward_and_continuous_on_a_sphere():
    points, faces = icosphere_like()
    normals = smoothed_vertex_normals(points, faces, radius=0.02)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", normals, radial).min() > 0.999
    lookup = SurfaceNormalLookup(points, normals)
    # Along a path just outside the surface, the normal stays radial and never jumps.
    angle = np.linspace(0, 1.0, 2001)
    path = 0.101 * np.column_stack([np.sin(angle), np.zeros_like(angle), np.cos(angle)])
    looked_up = np.array([lookup(p) for p in path])
    expected = path / np.linalg.norm(path, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", looked_up, expected).min() > 0.999
    steps = np.degrees(
        np.arccos(np.clip(np.einsum("ij,ij->i", looked_up[1:], looked_up[:-1]), -1, 1))
    )
    assert steps.max() < 0.1  # 0.05 mm apart: a nearest-vertex normal would jump by degrees


# ---------------------------------------------------------------------------------------------
# The LeafSystems


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    import os

    os.environ.setdefault("TELEOP_VF_CACHE", str(tmp_path_factory.mktemp("cache")))
    from teleop_vf.diagrams.scenario import load_scenario
    from teleop_vf.diagrams.station import build_scheduled_station

    scenario = load_scenario(STATION_TEST, data="camera_enabled: false")
    return build_scheduled_station(scenario)


@pytest.mark.drake
def test_controller_and_sensor_ports_are_named_for_what_flows(station):
    _, handles = station
    controller, sensor = handles.controller, handles.contact_sensor
    inputs = {
        controller.get_input_port(i).get_name(): controller.get_input_port(i).size()
        for i in range(controller.num_input_ports())
    }
    assert inputs == {
        "iiwa_state": 14,
        "hold": 1,
        "tool_axis_command": 3,
        "protective_stop": 3,
        "tool_velocity_command": 3,
        "force_setpoint": 1,
        "surface_normal": 3,
        "contact_joint_torques": 7,
    }
    outputs = [
        controller.get_output_port(i).get_name() for i in range(controller.num_output_ports())
    ]
    assert outputs == [
        "iiwa_desired_state",
        "iiwa_feedforward_torque",
        "tool_pose",
        "tool_position",
        "tool_velocity",
        "tool_axis",
        "normal_force",
        "in_contact",
        "contact_force",
    ]
    assert sensor.get_input_port(0).get_name() == "contact_results"
    assert sensor.get_output_port(0).get_name() == "contact_force"
    assert controller.GetUniquePeriodicDiscreteUpdateAttribute().period_sec() == 1e-3


@pytest.mark.drake
def test_the_force_from_the_joint_torques_is_the_contact_force_on_the_tool(station):
    """While the tool presses on the bunny, the force the controller recovers from the arm's
    joint torques is the one the contact results sum, to a few mN."""
    from pydrake.systems.analysis import Simulator

    diagram, handles = station
    simulator = Simulator(diagram)
    simulator.Initialize()
    context = simulator.get_mutable_context()
    pressed = 0
    for t in np.arange(0.6, 2.01, 0.2):
        simulator.AdvanceTo(float(t))
        c = handles.controller.GetMyContextFromRoot(context)
        s = handles.contact_sensor.GetMyContextFromRoot(context)
        recovered = handles.controller.GetOutputPort("contact_force").Eval(c)
        summed = handles.contact_sensor.get_output_port(0).Eval(s)
        if np.linalg.norm(summed) > 1.0:
            pressed += 1
            assert np.linalg.norm(recovered - summed) <= 0.005 + 1e-3 * np.linalg.norm(summed)
    assert pressed >= 5, "the tool should press on the bunny in this window"


@pytest.mark.drake
def test_the_compiled_arm_kinematics_match_the_plants(station):
    from pydrake.multibody.tree import JacobianWrtVariable

    from teleop_vf.systems.controller import serial_chain

    _, handles = station
    plant, iiwa = handles.plant, handles.iiwa
    tip = plant.GetFrameByName("tool_tip")
    chain = serial_chain(plant, tip, iiwa)
    assert chain is not None and handles.controller._chain is not None
    context = plant.CreateDefaultContext()
    world = plant.world_frame()
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, 7)
        plant.SetPositions(context, iiwa, q)
        J = np.empty((6, 7))
        p, z, _ = chain.kinematics(q, J)
        X = tip.CalcPoseInWorld(context)
        np.testing.assert_allclose(p, X.translation(), atol=1e-12)
        np.testing.assert_allclose(z, X.rotation().matrix()[:, 2], atol=1e-12)
        J_plant = plant.CalcJacobianSpatialVelocity(
            context, JacobianWrtVariable.kV, tip, np.zeros(3), world, world
        )
        np.testing.assert_allclose(J, J_plant, atol=1e-12)
