"""The safety monitor's rule (pure: :mod:`teleop_vf.control.safety`) and its check in one
compiled call on a real field (:mod:`teleop_vf.control.monitor_step`); the station's own test
with a protective stop is in tests/test_teleop.py."""

import numpy as np
import pytest
from helpers import hemisphere
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop_vf.control.fixture import SCAN_EDGE, FixtureField
from teleop_vf.control.monitor_step import MonitorStep
from teleop_vf.control.safety import CAUSES, Latch, SafetyCheck, SafetyConfig
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.pipeline import compute_field
from teleop_vf.field.regions import SphereSelector
from teleop_vf.field.spec import FieldSpec, RegionSpec

N = 7
LOWER = np.full(N, -2.0)
UPPER = np.full(N, 2.0)
VLIM = np.full(N, 1.5)
CONFIG = SafetyConfig()
CHECK = SafetyCheck(CONFIG, LOWER, UPPER, VLIM)
REST = dict(
    tip_velocity=np.zeros(3),
    contact_force=np.array([0.0, 0.0, 10.0]),
    q=np.zeros(N),
    v=np.zeros(N),
)


def step(latch, *, enable=True, in_forbidden=False, off_scan=False, new_field=False, **arm):
    a = {**REST, **arm}
    return CHECK.latch(
        latch,
        a["tip_velocity"],
        a["contact_force"],
        a["q"],
        a["v"],
        in_forbidden=in_forbidden,
        off_scan=off_scan,
        enable=enable,
        new_field=new_field,
    )


def test_each_limit_has_its_cause_in_check_order():
    def cause(**kw):
        a = {**REST, **{k: v for k, v in kw.items() if k in REST}}
        flags = {k: v for k, v in kw.items() if k not in REST}
        i = CHECK.violation(a["tip_velocity"], a["contact_force"], a["q"], a["v"], **flags)
        return None if i < 0 else CAUSES[i]

    assert cause() is None
    assert cause(tip_velocity=np.array([0.0, 0.12, 0.0])) == "over_speed"
    assert cause(tip_velocity=np.array([np.nan, 0.0, 0.0])) == "over_speed"
    assert cause(contact_force=np.array([0.0, 20.0, 30.0])) == "over_force"
    assert cause(q=np.r_[1.995, np.zeros(N - 1)]) == "joint_limit"
    assert cause(v=np.r_[0.0, 1.6, np.zeros(N - 2)]) == "joint_limit"
    assert cause(in_forbidden=True) == "forbidden"
    assert cause(off_scan=True) == "off_scan"
    # Speed is checked first: a fast tool in a crease stops for its speed.
    assert cause(tip_velocity=np.array([0.2, 0, 0]), in_forbidden=True) == "over_speed"


def test_a_stop_latches_until_the_enable_cycles_off_and_on():
    latch = step(Latch(), contact_force=np.array([0.0, 0.0, 40.0]))
    assert latch.stopped and CAUSES[latch.cause] == "over_force"
    assert latch.stops() == {"over_force": 1}
    # The force back within the limit, the enable held on: still stopped.
    for _ in range(5):
        latch = step(latch)
        assert latch.stopped
    # Released (or the link silent), but the force over the limit again when pressed: stopped.
    latch = step(latch, enable=False)
    assert latch.stopped and latch.seen_off
    latch = step(latch, contact_force=np.array([0.0, 0.0, 40.0]))
    assert latch.stopped
    # Within the limits and on: re-armed, the counter kept.
    latch = step(latch)
    assert not latch.stopped and latch.cause == -1 and latch.stops() == {"over_force": 1}
    # A new violation is a second stop.
    latch = step(latch, tip_velocity=np.array([0.0, 0.0, 0.3]))
    assert latch.stopped and latch.stops() == {"over_force": 1, "over_speed": 1}


def test_a_region_stop_rearms_into_recovery_until_the_tool_is_out():
    latch = step(Latch(), in_forbidden=True)
    assert latch.stopped and CAUSES[latch.cause] == "forbidden"
    latch = step(step(latch, enable=False, in_forbidden=True), in_forbidden=True)
    # Re-armed while still inside: the escape may bring it out, no second stop.
    assert not latch.stopped and latch.recovering
    for _ in range(3):
        latch = step(latch, in_forbidden=True)
        assert not latch.stopped
    latch = step(latch)  # out
    assert not latch.recovering
    latch = step(latch, off_scan=True)  # in again: a stop
    assert latch.stopped and CAUSES[latch.cause] == "off_scan"
    assert latch.stops() == {"forbidden": 1, "off_scan": 1}


def test_a_region_a_new_field_lays_under_the_tool_is_no_stop():
    latch = step(Latch(), in_forbidden=True, new_field=True)
    assert not latch.stopped and latch.recovering
    # ... but a motion limit still stops it.
    latch = step(latch, in_forbidden=True, tip_velocity=np.array([0.2, 0.0, 0.0]))
    assert latch.stopped and CAUSES[latch.cause] == "over_speed"


@given(
    events=st.lists(
        st.tuples(
            st.booleans(),  # enable
            st.sampled_from([None, *range(len(CAUSES))]),  # what the sample breaks
        ),
        min_size=1,
        max_size=40,
    )
)
def test_a_stop_ends_only_after_an_enable_cycle_and_every_stop_is_counted(events):
    """Whatever the sequence, a stop never ends without the enable seen off since it began
    and then on, and the counters count the stops."""
    latch = Latch()
    stops = 0
    off_since_stop = False
    for enable, broken in events:
        arm = {}
        flags = {}
        if broken == 0:
            arm["tip_velocity"] = np.array([0.5, 0.0, 0.0])
        elif broken == 1:
            arm["contact_force"] = np.array([0.0, 0.0, 50.0])
        elif broken == 2:
            arm["q"] = np.r_[UPPER[0], np.zeros(N - 1)]
        elif broken == 3:
            flags["in_forbidden"] = True
        elif broken == 4:
            flags["off_scan"] = True
        before = latch
        latch = step(latch, enable=enable, **flags, **arm)
        if before.stopped:
            off_since_stop |= not enable
            if not latch.stopped:
                assert off_since_stop and enable
        if latch.stopped and not before.stopped:
            stops += 1
            off_since_stop = False
        assert sum(latch.counts) == stops
    np.testing.assert_array_equal(Latch.from_vector(latch.to_vector()).counts, latch.counts)


def test_bad_limits_and_a_retreat_are_refused():
    with pytest.raises(ValueError, match="max_speed"):
        SafetyConfig(max_speed=0.0)
    with pytest.raises(ValueError, match="period"):
        SafetyConfig(period=float("nan"))
    with pytest.raises(ValueError, match="retreat from a protective stop is not available"):
        SafetyConfig(on_stop="retreat")


# -- the monitor's check in one compiled call ---------------------------------------------------


@pytest.fixture(scope="module")
def dome_field() -> FixtureField:
    """A hemisphere (r = 10 cm; its rim is the scan's edge) with a forbidden hole on its side."""
    c = hemisphere(4000, radius=0.1)
    force = compute_field(
        PointCloud(c.points),
        FieldSpec(regions=(RegionSpec("soft", SphereSelector((0.0, 0.0, 0.1), 0.03), value=5.0),)),
    )
    points = force.surface.points
    hole = np.linalg.norm(points - np.array([0.07, 0.0, 0.07]), axis=1) < 0.02
    return FixtureField.from_results(
        force=force, forbidden={"hole": hole, SCAN_EDGE: force.surface.edge.mask}
    )


class _CountingStep(MonitorStep):
    """A MonitorStep that counts the checks its Python path made."""

    python_checks = 0

    def where(self, field, p):
        self.python_checks += 1
        return super().where(field, p)


#: The default check, and one whose off-scan distance lies within the field's grid.
CHECKS = (CHECK, SafetyCheck(SafetyConfig(off_scan_distance=0.004), LOWER, UPPER, VLIM))


@settings(max_examples=200, deadline=None)
@given(
    point=st.integers(0, 10**6),
    in_hole=st.booleans(),
    check=st.sampled_from(CHECKS),
    lift=st.one_of(st.just(0.0), st.floats(-0.008, 0.05)),
    shift=st.tuples(*[st.floats(-0.004, 0.004)] * 3),
    latch=st.tuples(
        st.booleans(), st.integers(-1, len(CAUSES) - 1), st.booleans(), st.booleans(),
        st.lists(st.integers(0, 3), min_size=len(CAUSES), max_size=len(CAUSES)),
    ),
    speed=st.floats(0.0, 0.15),
    force=st.floats(0.0, 40.0),
    enable=st.booleans(),
    new_field=st.booleans(),
    regions=st.sampled_from([None, ("hole",), ()]),
)  # fmt: skip
def test_the_compiled_check_gives_the_python_checks_latch(
    dome_field, point, in_hole, check, lift, shift, latch, speed, force, enable, new_field,
    regions,
):  # fmt: skip
    """Anywhere on, in and off the dome, in any latch state, the one-call check gives the latch
    that the rule's Python path gives, and takes that path only beyond the field's grid."""
    field = dome_field
    hole = np.flatnonzero(field.obstacle) if in_hole else np.arange(len(field.points))
    i = hole[point % len(hole)]
    p = field.points[i] + lift * field.query.normals[i] + np.asarray(shift)
    stopped, cause, seen_off, recovering, counts = latch
    before = Latch(stopped, cause if stopped else -1, seen_off, recovering, tuple(counts))
    x = before.to_vector()
    x.setflags(write=False)
    u, f = np.array([speed, 0.0, 0.0]), np.array([0.0, 0.0, force])
    q, v = np.zeros(N), np.zeros(N)
    step = _CountingStep(check, regions)
    out = np.empty(len(x))
    step.step(x, field, p, u, f, q, v, enable, new_field, out)
    reference = MonitorStep(check, regions)
    forbidden, off_scan = reference.where(field, p)
    expected = check.step(
        x, u, f, q, v, in_forbidden=forbidden, off_scan=off_scan, enable=enable,
        new_field=new_field,
    )  # fmt: skip
    np.testing.assert_array_equal(out, expected)
    if lift == 0.0:  # within 7 mm of a cloud point, well inside the grid: the compiled path
        assert step.python_checks == 0


def test_the_one_call_check_stops_in_the_hole_and_off_the_scan(dome_field):
    """Deep in the hole: a forbidden stop unless the hole does not count; beside the rim and
    5 cm above the dome: off the scan."""
    field = dome_field
    idle = Latch().to_vector()

    def cause(p, regions=None):
        out = np.empty(len(idle))
        MonitorStep(CHECK, regions).step(
            idle, field, np.asarray(p, float), np.zeros(3), np.zeros(3), np.zeros(N),
            np.zeros(N), True, False, out,
        )  # fmt: skip
        latch = Latch.from_vector(out)
        return CAUSES[latch.cause] if latch.stopped else None

    centre = np.array([0.07, 0.0, 0.07])
    assert cause(centre) == "forbidden"
    assert cause(centre, ("other",)) is None
    assert cause([0.0, 0.0, 0.1]) is None
    assert cause([0.0, 0.0, 0.15]) == "off_scan"
    rim = field.points[np.argmin(field.points[:, 2])]
    assert cause(rim) == "off_scan"


def test_a_tool_position_that_is_not_finite_stops_off_the_scan(dome_field):
    """Where the tool is is not known: off the scan, a stop (the check does not raise)."""
    out = np.empty(len(Latch().to_vector()))
    for p in ([np.nan, 0.0, 0.1], [0.0, np.inf, 0.1]):
        MonitorStep(CHECK).step(
            Latch().to_vector(), dome_field, np.array(p), np.zeros(3), np.zeros(3),
            np.zeros(N), np.zeros(N), True, False, out,
        )  # fmt: skip
        latch = Latch.from_vector(out)
        assert latch.stopped and CAUSES[latch.cause] == "off_scan"
