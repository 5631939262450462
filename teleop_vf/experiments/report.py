"""The demo's report: the targets it checks, ``report.md`` and the terminal summary (pure).

``metrics`` is the nested mapping written to ``metrics.json``; a dotted key such as
``exp2.field.success_rate.sigma_1mm`` names a path in it (:func:`metric`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Target", "demo_report", "metric", "summary_table", "targets"]

SIGMAS = ("sigma_0mm", "sigma_1mm", "sigma_2mm")
#: Experiment 3's bounds: the tool's direction of motion (stroke) and its axis (orientation)
#: against the fields', while sliding, and the force RMS error of both runs.
ANGLE_TARGET_DEG = 5.0
FORCE_TARGET_N = 0.3
#: Experiment 3's force bound in ``--quick`` runs, the suite's smoke test, which shares the
#: machine's cores with other tests: the stroke run's force error rises with CPU contention
#: (docs/experiments.md, "The quick demo"), so the quick demo checks it against this bound.
QUICK_FORCE_TARGET_N = 0.5


def metric(metrics: Mapping[str, Any], key: str) -> Any:
    """The value at dotted ``key`` (KeyError naming the key if absent)."""
    node: Any = metrics
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(key)
        node = node[part]
    return node


@dataclass(frozen=True)
class Target:
    """One check of the demo: ``key``'s value against ``rule`` (a readable bound)."""

    key: str
    value: float
    rule: str
    met: bool


def _num(x: Any) -> float:
    return float(x) if isinstance(x, (int, float)) and x is not None else math.nan


def targets(metrics: Mapping[str, Any]) -> list[Target]:
    """The demo's targets: force RMS error ≤ 10 % of |F2 − F1|, contact fractions ≥ 0.99, every
    success rate 1 and no obstacle entry for our method, on the robot and on the field; in
    experiment 3 (when it ran) the stroke and tool-axis RMS errors ≤ 5° while sliding and the
    force RMS error ≤ 0.3 N (≤ :data:`QUICK_FORCE_TARGET_N` in a quick run)."""
    out = []
    rms, span = (
        _num(metric(metrics, "exp1.force_rms_error_n")),
        _num(metric(metrics, "exp1.force_range_n")),
    )
    out.append(Target("exp1.force_rms_error_n", rms, f"≤ {0.1 * span:.2f} N", rms <= 0.1 * span))
    for key in (
        "exp1.contact_fraction",
        "exp1.speed_contact_fraction",
        "exp2.robot.contact_fraction",
    ):
        v = _num(metric(metrics, key))
        out.append(Target(key, v, "≥ 0.99", v >= 0.99))
    keys = ["exp2.robot.success_rate"] + [f"exp2.field.success_rate.{s}" for s in SIGMAS]
    for key in keys:
        v = _num(metric(metrics, key))
        out.append(Target(key, v, "= 1", v == 1.0))
    keys = ["exp2.robot.obstacle_entries"] + [f"exp2.field.obstacle_entries.{s}" for s in SIGMAS]
    for key in keys:
        v = _num(metric(metrics, key))
        out.append(Target(key, v, "= 0", v == 0))
    if "exp3" in metrics:
        for key in ("exp3.stroke.stroke_rms_error_deg", "exp3.orientation.tool_axis_rms_error_deg"):
            v = _num(metric(metrics, key))
            bound = ANGLE_TARGET_DEG
            out.append(Target(key, v, f"≤ {bound:g}°", v <= bound))
        bound = QUICK_FORCE_TARGET_N if metrics.get("quick") else FORCE_TARGET_N
        for run in ("stroke", "orientation"):
            v = _num(metric(metrics, f"exp3.{run}.force_rms_error_n"))
            out.append(Target(f"exp3.{run}.force_rms_error_n", v, f"≤ {bound:g} N", v <= bound))
            v = _num(metric(metrics, f"exp3.{run}.contact_fraction"))
            out.append(Target(f"exp3.{run}.contact_fraction", v, "≥ 0.99", v >= 0.99))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)


def summary_table(metrics: Mapping[str, Any]) -> str:
    """The targets as a fixed-width table for the terminal."""
    rows = [(t.key, _fmt(t.value), t.rule, "ok" if t.met else "MISSED") for t in targets(metrics)]
    rows.append(("realtime_factor", _fmt(metrics.get("realtime_factor")), "", ""))
    rows.append(("seconds", _fmt(metrics.get("seconds")), "", ""))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join(
        f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:<{w[2]}}  {r[3]}".rstrip() for r in rows
    )


def _sigma(key: str) -> str:
    return key.replace("sigma_", "σ = ").replace("mm", " mm")


def demo_report(metrics: Mapping[str, Any], figures: Mapping[str, str]) -> str:
    """``report.md``: what ran, the targets, the tables and the figures (relative paths)."""
    m = metrics
    e1, f1 = m["exp1"], m["exp1"]["field"]
    r2, f2 = m["exp2"]["robot"], m["exp2"]["field"]
    b1, b2 = m["baseline"]["exp1"], m["baseline"]["exp2"]["field"]
    check = "\n".join(
        f"| `{t.key}` | {_fmt(t.value)} | {t.rule} | {'met' if t.met else '**missed**'} |"
        for t in targets(m)
    )
    field_rows = "\n".join(
        f"| {_sigma(k)} | {_fmt(f2['success_rate'][k])} | {f2['obstacle_entries'][k]} | "
        f"{_fmt(b2['success_rate'][k])} | {b2['obstacle_entries'][k]} "
        f"({b2['agents_entering'][k]} agents) |"
        for k in f2["success_rate"]
    )
    runs = "\n".join(
        f"| {i + 1} | {r['alpha']:.1f} | {'yes' if r['crossing'] else 'no'} | "
        f"{'yes' if r['reached'] else '**no**'} | {r['obstacle_entries']} | "
        f"{_fmt(r['contact_fraction'])} | {_fmt(r['time_to_target_s'])} | "
        f"{_fmt(r['force_rms_error_n'])} |"
        for i, r in enumerate(r2["runs"])
    )
    machine = m["machine"]
    exp3 = _experiment3(m["exp3"], figures) if "exp3" in m else ""
    return f"""# Diffusion-based virtual fixtures on the bunny — the paper's experiments

`teleop-vf demo{" --quick" if m.get("quick") else ""}`: a simulated iiwa presses a tool onto the
Stanford bunny in Drake; a simulated RGB-D camera gives the partial, noisy cloud the fields are
computed on; a scripted operator in its own process commands the station over zenoh on loopback
({m["link"]["endpoint"]}). {m["seconds"]:.0f} s in all on {machine["cpus"]} CPUs
({machine["processor"]}), Python {machine["python"]}; simulated {m["sim_time_s"]:.1f} s at a
real-time factor of {m["realtime_factor"]:.2f}.

## Targets

| metric | value | target | |
|---|---|---|---|
{check}

## Experiment 1 — force and speed regulation on the robot

The operator sweeps the tool across Ω1 ({e1["forces_n"][0]:g} N), Ω0 and Ω2
({e1["forces_n"][1]:g} N) on the bunny's back; the fixture sets the normal force from the force
field diffused over the camera's cloud (Laplace). Force RMS error
{e1["force_rms_error_n"]:.3f} N over a range of {e1["force_range_n"]:.0f} N (largest error
{e1["force_max_abs_error_n"]:.2f} N), contact {e1["contact_fraction"]:.3f}. In the speed
variant the tangential speed is diffused from two regions: speed RMS error
{e1["speed_rms_error_mps"] * 1000:.1f} mm/s, contact {e1["speed_contact_fraction"]:.3f}.

![force against setpoint]({figures["force"]})

![speed against setpoint]({figures["speed"]})

## Experiment 2 — guidance on the robot

Obstacle Ω1, target Ω2. {len(r2["runs"]) // 2} starts spread over the part of the visible
surface the arm reaches along the normal, {r2["crossing_starts"]} of them behind the obstacle
(their straight way to the target crosses it); each with α = 1 (the operator only holds the
deadman) and with α = 0.5 while the operator pushes toward the obstacle's centre at
{r2["push_speed_mps"] * 1000:.0f} mm/s. Success {r2["success_rate"]:.3f}, obstacle entries
{r2["obstacle_entries"]}, contact {r2["contact_fraction"]:.3f}, median time to the target
{r2["median_time_to_target_s"]:.2f} s.

| run | α | behind the obstacle | reached | obstacle steps | contact | time to target (s) | force RMS (N) |
|---|---|---|---|---|---|---|---|
{runs}

![tool paths]({figures["robot_paths"]})

## Experiment 2 on the field alone, and the Euclidean baseline

{f2["agents"]} agents follow the flow (the paper's black paths) on the camera view at three
depth-noise levels; the baseline moves the same agents straight at the nearest target point in
R³ (projected back onto the surface each step), as a workspace virtual fixture does.

| depth noise | success (ours) | obstacle steps (ours) | success (R³) | obstacle steps (R³) |
|---|---|---|---|---|
{field_rows}

The straight-line guidance also points off the surface: mean |f·n| = {b2["off_surface_share"]:.2f}
(ours {f2["off_surface_share"]:.1e}, tangent by construction). Force interpolated with
straight-line distances (Shepard) instead of the surface metric (Laplace) differs by up to
{b1["force_max_difference_n"]:.1f} N (RMS {b1["force_rms_difference_n"]:.2f} N) on Ω0, and
changes faster along the surface: 99th percentile of |∇_S F|
{b1["force_slope_p99_n_per_m"]:.0f} N/m against {f1["force_slope_p99_n_per_m"]:.0f} N/m.

![Figure 1]({figures["figure1"]})

![baseline]({figures["baseline"]})
{exp3}
{"The Meshcat recording: [" + figures["meshcat"] + "](" + figures["meshcat"] + ")." if figures.get("meshcat") else ""}
"""


def _experiment3(e3: Mapping[str, Any], figures: Mapping[str, str]) -> str:
    """The report's section on the stroke and orientation runs."""
    st, ot = e3["stroke"], e3["orientation"]
    figure = f"\n![stroke and tool axis]({figures['exp3']})\n" if figures.get("exp3") else ""
    return f"""
## Experiment 3 — a stroke and a tool orientation diffused over the surface

Vector data diffused by the vector heat method over the camera's cloud. **Stroke**
(`configs/bunny_stroke.yaml`): a direction field along the back that slants
{st["slant_deg"]:g}° off it towards the neck; the operator sweeps from the rump to the neck with a
hand that weaves {st["weave_deg"]:.1f}° to either side, at full assistance. The fixture keeps
the command's part along the stroke line and damps the part across it (damping
{st["stroke_damping"]:g}). The tool's track (its path over 4 mm) against the field's line while
sliding: RMS
{_fmt(st["stroke_rms_error_deg"])}° (the operator's own command against it:
{_fmt(st["operator_rms_error_deg"])}°); force RMS error {_fmt(st["force_rms_error_n"])} N, contact
{_fmt(st["contact_fraction"])}. **Orientation** (`configs/bunny_orientation.yaml`): the tool
upright near the rump and tilted {ot["tilt_deg"]:g}° towards the neck, the tilt interpolated
between them; the controller turns the tool axis to the field's at most
{ot["axis_rate_deg"]:g}°/s. The tool's axis against the field's while sliding: RMS
{_fmt(ot["tool_axis_rms_error_deg"])}° (largest tilt reached {_fmt(ot["tilt_max_deg"])}°); force
RMS error {_fmt(ot["force_rms_error_n"])} N, contact {_fmt(ot["contact_fraction"])}.
{figure}"""
