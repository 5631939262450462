"""The run metrics of the stroke and orientation fixtures, on logs made with numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleop_vf.experiments.metrics import (
    SLIDING_SPEED,
    STROKE_CHORD,
    RunLog,
    angle_deg,
    path_directions,
    stroke_errors_deg,
    teleop_metrics,
)


def _log(k: int, velocity, direction=None, axis=None, target=None, **changes) -> RunLog:
    up = np.tile([0.0, 0.0, 1.0], (k, 1))
    fields = dict(
        time=np.arange(k) * 0.01,
        normal_force=np.full(k, 5.0),
        force_setpoint=np.full(k, 5.0),
        tool_velocity=np.asarray(velocity, float),
        surface_normal=up,
        speed_setpoint=np.full(k, 0.02),
        region=np.zeros(k),
        in_contact=np.ones(k),
        hold=np.zeros(k),
        commanding=np.ones(k),
        tool_position=np.zeros((k, 3)),
        obstacle_steps=np.zeros(k),
        direction=direction,
        tool_axis=axis,
        tool_axis_target=target,
    )
    fields.update(changes)
    return RunLog(**fields)


def test_the_stroke_error_is_the_angle_to_the_line_either_way():
    d = np.array([[1.0, 0.0, 0.0]] * 5)
    v = np.array(
        [[0.02, 0.0, 0.3], [-0.02, 0.0, 0.0], [0.01, 0.01, 0.0], [-0.01, 0.01, 0.0], [0, 0, 1.0]]
    )
    errors = stroke_errors_deg(v, np.tile([0.0, 0.0, 1.0], (5, 1)), d)
    np.testing.assert_allclose(errors[:4], [0.0, 0.0, 45.0, 45.0], atol=1e-12)
    assert math.isnan(errors[4])  # no tangential motion
    np.testing.assert_allclose(angle_deg(np.eye(3), -np.eye(3)), 180.0)
    assert math.isnan(angle_deg(np.zeros((1, 3)), np.ones((1, 3)))[0])
    assert angle_deg(np.array([[1.0, 1e-9, 0.0]]), np.array([[1.0, 0.0, 0.0]]))[0] > 0


def test_the_metrics_count_only_sliding_samples_with_a_field():
    k = 40
    v = np.tile([0.02, 0.0, 0.0], (k, 1))
    v[:10] = [0.02 * math.cos(0.1), 0.02 * math.sin(0.1), 0.0]  # 5.73° off the line
    v[30:] = [0.0, SLIDING_SPEED / 2, 0.0]  # too slow to count, 90° off
    d = np.tile([-1.0, 0.0, 0.0], (k, 1))
    d[20:25] = 0.0  # no field there
    axis = np.tile([0.0, 0.0, -1.0], (k, 1))
    target = axis.copy()
    target[:20] = [math.sin(0.05), 0.0, -math.cos(0.05)]
    operator = v.copy()
    operator[:25] = [0.0, 0.02, 0.0]  # across the line: 90°
    m = teleop_metrics(_log(k, v, d, axis, target, operator_velocity=operator), wall_time=1.0)
    assert m["stroke_velocity_rms_error_deg"] == pytest.approx(
        math.degrees(0.1) * math.sqrt(10 / 25)
    )
    # The path (positions not moving here): no chord, nothing measured.
    assert math.isnan(m["stroke_rms_error_deg"])
    assert m["stroke_operator_rms_error_deg"] == pytest.approx(90.0 * math.sqrt(20 / 25))
    assert m["tool_axis_rms_error_deg"] == pytest.approx(math.degrees(0.05) * math.sqrt(20 / 30))
    # Without those signals (or while held) there is nothing to measure.
    plain = teleop_metrics(_log(k, v), wall_time=1.0)
    assert math.isnan(plain["stroke_rms_error_deg"])
    assert math.isnan(plain["tool_axis_rms_error_deg"])
    held = teleop_metrics(_log(k, v, d, axis, target, hold=np.ones(k)), wall_time=1.0)
    assert math.isnan(held["stroke_rms_error_deg"])


def test_the_stroke_follows_the_path_not_its_jitter():
    """A path along x with a sideways wobble of 0.1 mm every 4 mm: the tip velocity swings 9°
    off the line, the path's chords over 4 mm hardly at all; a path 10° off is 10° off."""
    k = 400
    t = np.arange(k) * 0.01
    x = 0.02 * t  # 20 mm/s
    for slope, wobble, expected in ((0.0, 1e-4, 0.0), (math.tan(math.radians(10.0)), 0.0, 10.0)):
        y = slope * x + wobble * np.sin(2 * math.pi * x / 0.004)
        p = np.column_stack([x, y, np.zeros(k)])
        v = np.gradient(p, t, axis=0)
        d = np.tile([1.0, 0.0, 0.0], (k, 1))
        m = teleop_metrics(_log(k, v, d, tool_position=p), wall_time=1.0)
        assert m["stroke_rms_error_deg"] == pytest.approx(expected, abs=0.5)
        if wobble:
            assert m["stroke_velocity_rms_error_deg"] > 5.0
    sliding = np.ones(k, bool)
    sliding[200] = False  # two stretches: no chord spans the gap
    chords = path_directions(p, sliding, chord=STROKE_CHORD)
    assert not chords[195:206].any() and chords[100].any()
