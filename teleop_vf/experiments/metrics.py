"""Metrics of a teleoperation run from its logged signals (pure numpy).

The log is sampled at a fixed rate (100 Hz in ``teleop-vf sim``); :func:`teleop_metrics` reads
the arrays of :class:`RunLog` and :func:`write_plots` draws them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "METRIC_KEYS",
    "SLIDING_SPEED",
    "STROKE_CHORD",
    "RunLog",
    "angle_deg",
    "json_ready",
    "path_directions",
    "stroke_errors_deg",
    "teleop_metrics",
    "write_plots",
]

#: The keys every :func:`teleop_metrics` result has.
METRIC_KEYS = (
    "sim_time_s",
    "wall_time_s",
    "realtime_factor",
    "contact_fraction",
    "force_rms_error_n",
    "force_max_abs_error_n",
    "force_max_n",
    "speed_rms_error_mps",
    "obstacle_entries",
    "path_length_m",
    "stroke_rms_error_deg",
    "stroke_velocity_rms_error_deg",
    "stroke_operator_rms_error_deg",
    "tool_axis_rms_error_deg",
    "samples",
)

#: The tangential tool speed (m/s) above which a sample counts as sliding for the direction
#: metrics: below it the motion's direction is mostly the contact's noise.
SLIDING_SPEED = 0.005
#: The stroke's direction is the tool path's over this much travel (m, 0.4 of the tool tip's
#: radius): the direction of its track, not the 2–10 Hz jitter of the tip's velocity, which the
#: arm's joint PD gives way to as the contact force changes along the path (that one is
#: ``stroke_velocity_rms_error_deg``).
STROKE_CHORD = 0.004


@dataclass(frozen=True)
class RunLog:
    """Logged signals, one row per sample (K samples).

    ``time`` (K,), ``normal_force`` and ``force_setpoint`` (K,) N, ``tool_velocity`` and
    ``surface_normal`` (K, 3), ``speed_setpoint`` (K,) m/s, ``region`` (K,) region ids,
    ``in_contact`` and ``hold`` (K,) 0/1, ``commanding`` (K,) 0/1 (the operator commands motion
    along the surface), ``tool_position`` (K, 3), ``obstacle_steps`` (K,) the cumulative count
    of control steps inside an obstacle. Optional, (K, 3) each, zero rows where there is none:
    ``direction`` the stroke direction at the contact point (a direction field's), ``tool_axis``
    the tool's measured axis, ``tool_axis_target`` the orientation field's axis there and
    ``operator_velocity`` the operator's commanded linear velocity.
    """

    time: np.ndarray
    normal_force: np.ndarray
    force_setpoint: np.ndarray
    tool_velocity: np.ndarray
    surface_normal: np.ndarray
    speed_setpoint: np.ndarray
    region: np.ndarray
    in_contact: np.ndarray
    hold: np.ndarray
    commanding: np.ndarray
    tool_position: np.ndarray
    obstacle_steps: np.ndarray
    direction: np.ndarray | None = None
    tool_axis: np.ndarray | None = None
    tool_axis_target: np.ndarray | None = None
    operator_velocity: np.ndarray | None = None

    @property
    def tangential_speed(self) -> np.ndarray:
        v, n = self.tool_velocity, self.surface_normal
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        return np.linalg.norm(v - np.einsum("kc,kc->k", v, n)[:, None] * n, axis=1)


def json_ready(value):
    """``value`` (nested dicts, lists, numbers) with numpy scalars as Python numbers and
    non-finite floats as None, which strict JSON has no literal for."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _units(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of v made unit, and which rows had a length to make unit."""
    v = np.asarray(v, float).reshape(-1, 3)
    norm = np.linalg.norm(v, axis=1)
    ok = np.isfinite(norm) & (norm > 1e-12)
    return np.divide(v, norm[:, None], out=np.zeros_like(v), where=ok[:, None]), ok


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angle (degrees, [0, 180]) between the rows of ``a`` and ``b`` (K, 3); NaN where
    either row is zero or not finite."""
    ua, oka = _units(a)
    ub, okb = _units(b)
    cos = np.clip(np.einsum("kc,kc->k", ua, ub), -1.0, 1.0)
    # atan2 of |a × b| and a·b: exact near 0°, where acos loses half the digits.
    sin = np.linalg.norm(np.cross(ua, ub), axis=1)
    return np.where(oka & okb, np.degrees(np.arctan2(sin, cos)), np.nan)


def path_directions(
    position: np.ndarray, sliding: np.ndarray, chord: float = STROKE_CHORD
) -> np.ndarray:
    """The direction of the path (K, 3 positions) at each sample: the chord from ``chord``/2 of
    travel before it to ``chord``/2 after, within the stretch of consecutive ``sliding``
    samples it belongs to (zero where that stretch does not reach so far)."""
    p = np.asarray(position, float).reshape(-1, 3)
    out = np.zeros_like(p)
    sliding = np.asarray(sliding, bool)
    edges = np.flatnonzero(np.diff(np.r_[0, sliding.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2]):  # each stretch (a handful per run)
        q = p[a:b]
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))]
        lo, hi = s - 0.5 * chord, s + 0.5 * chord
        ok = (lo >= 0.0) & (hi <= s[-1])
        if not ok.any() or s[-1] <= 0.0:
            continue
        start = np.column_stack([np.interp(lo[ok], s, q[:, c]) for c in range(3)])
        end = np.column_stack([np.interp(hi[ok], s, q[:, c]) for c in range(3)])
        out[a:b][ok] = end - start
    return out


def stroke_errors_deg(
    velocity: np.ndarray, normal: np.ndarray, direction: np.ndarray
) -> np.ndarray:
    """The angle (degrees, [0, 90]) between the tool's tangential motion (``velocity`` less its
    part along ``normal``) and the stroke line ±``direction``, per row (K, 3 each): the line has
    no sense, so the operator may stroke either way. NaN where either has no tangent part."""
    n, _ = _units(normal)
    v = np.asarray(velocity, float).reshape(-1, 3)
    t = v - np.einsum("kc,kc->k", v, n)[:, None] * n
    angle = angle_deg(t, direction)
    return np.minimum(angle, 180.0 - angle)


def teleop_metrics(log: RunLog, wall_time: float, settle_time: float = 0.5) -> dict:
    """The run's metrics (keys :data:`METRIC_KEYS`).

    - ``realtime_factor``: simulated over wall-clock time;
    - ``contact_fraction``: of the samples where the operator commands surface motion, the
      share in contact;
    - force errors (normal force − setpoint): over samples in contact at least ``settle_time``
      after the first contact (the approach's impact is not tracking); ``force_max_n`` over all;
    - ``speed_rms_error_mps``: tangential speed − speed setpoint while commanding, in contact
      and not held;
    - ``obstacle_entries``: control steps with the contact point inside an obstacle;
    - ``path_length_m``: the tool's path while in contact;
    - ``stroke_rms_error_deg``: while sliding (moving as for the speed error, at least
      :data:`SLIDING_SPEED` along the surface) where there is a stroke direction, the RMS of
      :func:`stroke_errors_deg` of the tool's path (:func:`path_directions`, over
      :data:`STROKE_CHORD` of travel) against the direction field's line;
      ``stroke_velocity_rms_error_deg`` the same of the measured tip velocity (with the
      contact's jitter), ``stroke_operator_rms_error_deg`` of the operator's command (what the
      stroke corrects);
    - ``tool_axis_rms_error_deg``: while sliding where there is a target axis, the RMS angle
      between the tool's axis and the orientation field's.
    NaN where a metric has no samples.
    """
    t = np.asarray(log.time, float)
    contact = np.asarray(log.in_contact) > 0.5
    commanding = np.asarray(log.commanding) > 0.5
    sim_time = float(t[-1]) if len(t) else 0.0
    settled = np.zeros_like(contact)
    if contact.any():
        settled = contact & (t >= t[np.argmax(contact)] + settle_time)
    error = (np.asarray(log.normal_force) - np.asarray(log.force_setpoint))[settled]
    moving = commanding & contact & ~(np.asarray(log.hold) > 0.5)
    speed_error = (log.tangential_speed - np.asarray(log.speed_setpoint))[moving]
    sliding = moving & (log.tangential_speed >= SLIDING_SPEED)
    stroke, velocity, operator = np.zeros(0), np.zeros(0), np.zeros(0)
    if log.direction is not None:
        chords = path_directions(log.tool_position, sliding)
        errors = stroke_errors_deg(chords, log.surface_normal, log.direction)
        stroke = errors[sliding & np.isfinite(errors)]
        errors = stroke_errors_deg(log.tool_velocity, log.surface_normal, log.direction)
        velocity = errors[sliding & np.isfinite(errors)]
        if log.operator_velocity is not None:
            errors = stroke_errors_deg(log.operator_velocity, log.surface_normal, log.direction)
            operator = errors[sliding & np.isfinite(errors)]
    axis_error = np.zeros(0)
    if log.tool_axis is not None and log.tool_axis_target is not None:
        errors = angle_deg(log.tool_axis, log.tool_axis_target)
        axis_error = errors[sliding & np.isfinite(errors)]
    p = np.asarray(log.tool_position, float)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
    both = contact[1:] & contact[:-1] if len(p) > 1 else np.zeros(0, bool)
    return {
        "sim_time_s": sim_time,
        "wall_time_s": float(wall_time),
        "realtime_factor": sim_time / wall_time if wall_time > 0 else float("nan"),
        "contact_fraction": float(contact[commanding].mean()) if commanding.any() else float("nan"),
        "force_rms_error_n": _rms(error),
        "force_max_abs_error_n": float(np.abs(error).max()) if len(error) else float("nan"),
        "force_max_n": float(np.max(log.normal_force)) if len(t) else float("nan"),
        "speed_rms_error_mps": _rms(speed_error),
        "obstacle_entries": int(log.obstacle_steps[-1]) if len(t) else 0,
        "path_length_m": float(step[both].sum()),
        "stroke_rms_error_deg": _rms(stroke),
        "stroke_velocity_rms_error_deg": _rms(velocity),
        "stroke_operator_rms_error_deg": _rms(operator),
        "tool_axis_rms_error_deg": _rms(axis_error),
        "samples": len(t),
    }


def write_plots(log: RunLog, folder: Path) -> list[Path]:
    """``force.png`` (normal force and setpoint) and ``speed.png`` (tangential speed and
    setpoint) in ``folder``, drawn with matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    paths = []
    for name, series, ylabel in (
        ("force.png", [(log.normal_force, "normal force"), (log.force_setpoint, "setpoint")], "N"),
        (
            "speed.png",
            [(log.tangential_speed, "tangential speed"), (log.speed_setpoint, "setpoint")],
            "m/s",
        ),
    ):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for values, label in series:
            ax.plot(log.time, values, label=label)
        ax.fill_between(
            log.time,
            0,
            1,
            where=np.asarray(log.in_contact) > 0.5,
            alpha=0.08,
            transform=ax.get_xaxis_transform(),
            label="in contact",
        )
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.legend(loc="best")
        fig.tight_layout()
        path = folder / name
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
