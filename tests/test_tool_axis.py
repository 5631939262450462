"""The orientation fixture's commanded tool axis: rate-limited relative to the surface, unit,
within its cone about −n, and exactly the controller's old −n where the field asks no tilt."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop_vf.control.tool_axis import lean_axis, step_tool_axis, transported


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


_vectors = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@st.composite
def _steps(draw):
    """A previous normal and axis within the cone about its −n, the next normal, a target tilt
    and lean, a step and a cone."""
    m0 = _unit(draw(_vectors))
    turn = draw(st.floats(0.0, 2.5))  # how far the normal turns between the calls, rad
    n1 = _unit(m0 + math.tan(min(turn, 1.5)) * _unit(np.cross(m0, draw(_vectors)) + 1e-9))
    max_tilt = draw(st.floats(0.01, math.radians(89.0)))
    lean0 = _unit(np.cross(m0, draw(_vectors)) + 1e-9)
    previous = lean_axis(m0, draw(st.floats(0.0, 1.0)) * max_tilt, lean0)
    tilt = draw(st.one_of(st.floats(-1.0, 2.0), st.sampled_from([math.nan, math.inf])))
    lean = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3)))
    max_step = draw(st.one_of(st.floats(0.0, 0.3), st.sampled_from([0.0, 1e-9, 4.0])))
    return previous, m0, n1, tilt, lean, max_step, max_tilt


@settings(max_examples=400, deadline=None)
@given(_steps())
def test_a_step_is_unit_rate_limited_and_stays_in_the_cone(case):
    previous, m0, n1, tilt, lean, max_step, max_tilt = case
    out = step_tool_axis(previous, m0, n1, tilt, lean, max_step, max_tilt)
    assert np.all(np.isfinite(out)) and abs(np.linalg.norm(out) - 1.0) < 1e-12
    carried = transported(previous, m0, n1)
    # The lean is kept by the carriage: the same angle to −n as before.
    assert _angle(carried, -n1) == pytest.approx(_angle(previous, -m0), abs=1e-7)
    assert _angle(out, carried) <= max_step + 1e-9
    assert _angle(out, -n1) <= max_tilt + 1e-9
    target = lean_axis(n1, tilt if math.isfinite(tilt) else 0.0, lean, max_tilt)
    # Toward the target: never farther from it than the carried axis was.
    assert _angle(out, target) <= _angle(carried, target) + 1e-9
    if _angle(carried, target) <= max_step:
        np.testing.assert_allclose(out, target, atol=1e-12)


def test_an_upright_tool_follows_the_normal_exactly_and_a_tilt_arrives_at_the_rate():
    rng = np.random.default_rng(4)
    n = np.array([0.0, 0.0, 1.0])
    axis = -n
    for _ in range(50):  # over a curved surface: no lag at all without a tilt
        m = _unit(n + 0.2 * rng.normal(size=3))
        axis = step_tool_axis(axis, n, m, 0.0, [1.0, 0.0, 0.0], 1e-3, 0.7)
        np.testing.assert_allclose(axis, -m, atol=1e-12)
        n = m
    # A 30° tilt at 1° per step: 30 steps, each exactly 1°, then there.
    step, tilt, lean = math.radians(1.0), math.radians(30.0), np.cross(n, [1.0, 0.0, 0.0])
    angles = []
    for _ in range(31):
        nxt = step_tool_axis(axis, n, n, tilt, lean, step, math.radians(45.0))
        angles.append(_angle(nxt, axis))
        axis = nxt
    np.testing.assert_allclose(angles[:30], step, atol=1e-9)
    assert angles[30] < 1e-9
    assert _angle(axis, -n) == pytest.approx(tilt, abs=1e-9)
    assert _angle(axis, lean) == pytest.approx(math.pi / 2 - tilt, abs=1e-9)
    # The cone clips a tilt beyond it.
    far = step_tool_axis(axis, n, n, math.radians(80.0), lean, 4.0, math.radians(45.0))
    assert _angle(far, -n) == pytest.approx(math.radians(45.0), abs=1e-9)


@pytest.mark.parametrize(
    "previous, previous_normal",
    [([math.nan, 0.0, 0.0], [0.0, 0.0, 1.0]), ([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
     ([0.0, 0.0, -1.0], [math.inf, 0.0, 0.0])],
)  # fmt: skip
def test_an_unusable_previous_axis_restarts_upright(previous, previous_normal):
    n = _unit([0.1, 0.2, 1.0])
    out = step_tool_axis(previous, previous_normal, n, 0.5, [1.0, 0.0, 0.0], 0.01, 0.7)
    assert _angle(out, -n) == pytest.approx(0.01, abs=1e-12)


def test_an_unusable_normal_keeps_the_previous_axis():
    previous = _unit([0.1, 0.0, -1.0])
    for normal in ([0.0, 0.0, 0.0], [math.nan, 0.0, 1.0]):
        out = step_tool_axis(previous, [0, 0, 1.0], normal, 0.3, [1.0, 0, 0], 0.01, 0.7)
        np.testing.assert_array_equal(out, previous)


def test_the_lean_of_an_axis():
    n = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(lean_axis(n, 0.0, [1.0, 0, 0]), -n)
    a = lean_axis(n, math.radians(30.0), [2.0, 0.0, 5.0])  # the normal part is dropped
    np.testing.assert_allclose(a, [0.5, 0.0, -math.sqrt(3) / 2], atol=1e-15)
    np.testing.assert_allclose(lean_axis(n, 0.5, [0.0, 0.0, 1.0]), -n)  # no tangent part
    np.testing.assert_allclose(lean_axis(n, math.nan, [1.0, 0.0, 0.0]), -n)
    np.testing.assert_allclose(transported([1.0, 0, 0], n, -n), [1.0, 0, 0])
