"""``teleop-vf demo``: the paper's two experiments end to end, with a report.

1. On the field alone (:func:`teleop_vf.experiments.field_experiments.field_experiments`): agents on the guidance flow
   from 200 starts at depth noise σ = 0, 1 and 2 mm, the force field, and the Euclidean
   baseline of both.
2. On the robot (:mod:`teleop_vf.diagrams.robot_experiments`), through a zenoh session on loopback and
   an operator in its own process: Experiment 1 (``configs/bunny_force.yaml`` and
   ``configs/bunny_speed.yaml``, the operator sweeping across the regions) and Experiment 2
   (``configs/bunny_guidance.yaml`` from many starts, α = 1 and α = 0.5).
3. On the robot, the same way: a stroke (``configs/bunny_stroke.yaml``, a direction field the
   tool follows while the operator's hand weaves) and a tool orientation
   (``configs/bunny_orientation.yaml``, the tool axis tilting from 0° to 30° along the back).

Writes ``report.md``, ``metrics.json``, the figures and (with Meshcat) ``meshcat.html`` — one
guidance run recorded — to the output folder, prints per-stage progress lines and a closing
table; :func:`run_demo` returns 0 when every target is met, 1 otherwise.
"""

from __future__ import annotations

import dataclasses as dc
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from teleop_vf.experiments.field_experiments import field_experiments, machine
from teleop_vf.experiments.figures import fixture_runs_figure, paths_figure
from teleop_vf.experiments.metrics import (
    SLIDING_SPEED,
    angle_deg,
    json_ready,
    stroke_errors_deg,
    write_plots,
)
from teleop_vf.experiments.report import demo_report, summary_table, targets
from teleop_vf.link.remote_operator import ScriptJob, push_toward
from teleop_vf.paths import config_path

from .robot_experiments import (
    LoopbackStation,
    SessionRun,
    choose_guidance_starts,
    guidance_outcome,
    reached_target,
    scenario_obstacle_points,
    sweep_script,
)
from .teleop import TeleopScenario

__all__ = ["DemoSizes", "run_demo"]

#: How far above a start the tool begins, along the normal (it approaches from there), m.
LIFT = 0.015


@dc.dataclass(frozen=True)
class DemoSizes:
    """How much the demo runs: guidance starts on the robot (of which behind the obstacle),
    the longest a guidance run may take (simulated s), the sweeps' length and experiment 3's
    runs' (s; None: the scenario's own; experiment 3 sweeps the whole way either way, its
    scripts' last motion ending at 4.8 s)."""

    starts: int = 12
    crossing: int = 4
    guidance_timeout: float = 20.0
    sweep: float | None = None  # None: the scenario's own duration
    fixture_sweep: float | None = None

    @classmethod
    def quick(cls) -> DemoSizes:
        return cls(starts=2, crossing=1, guidance_timeout=16.0, sweep=4.5)


def _sweep(
    station: LoopbackStation, name: str, duration: float | None, log, *, still: float = 0.0
) -> tuple[SessionRun, TeleopScenario]:
    """One scripted sweep over the link. With ``still`` (s) the script's leading still part is
    that much shorter (the operator's job waits for contact anyway) and it ends where its last
    motion does."""
    scenario = TeleopScenario.load(config_path(name))
    if duration is not None:
        scenario.simulation_duration = duration
    if still > 0.0:
        for knot in (*scenario.operator.twists, *scenario.assist):
            knot.t = max(knot.t - still, 0.0)
        scenario.simulation_duration = max(w.t for w in scenario.operator.twists)
    script = sweep_script(scenario)
    # The operator waits for contact, then plays the sweep; the run ends with its script.
    run = station.run(scenario, ScriptJob(script), script.duration + 10.0, realtime_rate=1.0)
    m = run.metrics
    angles = ""
    if math.isfinite(m["stroke_rms_error_deg"]):
        angles += f"stroke RMS {m['stroke_rms_error_deg']:.2f}°, "
    if math.isfinite(m["tool_axis_rms_error_deg"]):
        angles += f"tool axis RMS {m['tool_axis_rms_error_deg']:.2f}°, "
    log(
        f"[robot] {name}: force RMS {m['force_rms_error_n']:.3f} N, speed RMS "
        f"{m['speed_rms_error_mps'] * 1000:.1f} mm/s, {angles}contact "
        f"{m['contact_fraction']:.3f}, real time {m['realtime_factor']:.2f}, "
        f"{run.link.get('accepted', 0)} commands"
    )
    if run.report.error:
        raise RuntimeError(f"the operator failed: {run.report.error}")
    return run, scenario


def _guidance(
    station: LoopbackStation, scenario: TeleopScenario, sizes: DemoSizes, meshcat, log
) -> tuple[dict, list[SessionRun], list[dict]]:
    spec = scenario.fixture_specs()["guidance"]
    goals = [r.name for r in spec.regions if r.role == "target"]
    until = reached_target(goals)
    push = 0.5 * scenario.fixture.default_speed
    runs, rows = [], []

    def run_from(tool_start: np.ndarray, crossing: bool, alpha: float, toward) -> None:
        s = dc.replace(scenario, tool_start=[float(v) for v in tool_start])
        job = push_toward(
            toward, 0.0 if alpha == 1.0 else push, alpha, duration=sizes.guidance_timeout + 10.0
        )
        record = meshcat is not None and not runs
        run = station.run(
            s, job, sizes.guidance_timeout, until=until, meshcat=meshcat, record=record
        )
        if run.report.error:
            raise RuntimeError(f"the operator failed: {run.report.error}")
        if run.field is None:
            raise RuntimeError("a guidance run computed no field")
        o = guidance_outcome(run, goals)
        runs.append(run)
        rows.append(
            {
                "start": [float(v) for v in tool_start],
                "alpha": alpha,
                "crossing": bool(crossing),
                "reached": o.reached,
                "obstacle_entries": o.obstacle_entries,
                "contact_fraction": o.contact_fraction,
                "time_to_target_s": o.time_to_target_s,
                "force_rms_error_n": run.metrics["force_rms_error_n"],
                "force_max_n": run.metrics["force_max_n"],
                "sim_time_s": run.metrics["sim_time_s"],
                "wall_time_s": run.wall,
                "path": o.path,
            }
        )
        log(
            f"[robot] guidance {len(rows)}/{2 * sizes.starts}: α = {alpha:.1f}, "
            f"{'behind the obstacle' if crossing else 'elsewhere'}, "
            f"{'reached' if o.reached else 'NOT reached'} in {o.time_to_target_s:.2f} s, "
            f"obstacle steps {o.obstacle_entries}, contact {o.contact_fraction:.3f}"
        )

    # The scenario's own start (behind the obstacle) first: its field gives the other starts
    # and the obstacle the operator pushes toward.
    first = np.asarray(scenario.tool_start, float)
    run_from(first, True, 1.0, (0.0, 0.0, 0.0))
    field = runs[0].field
    obstacle = tuple(scenario_obstacle_points(field).mean(axis=0))
    run_from(first, True, 0.5, obstacle)
    more, flags = choose_guidance_starts(
        scenario, field, goals, sizes.starts - 1, sizes.crossing - 1, LIFT
    )
    starts = [(first, True), *((p, bool(f)) for p, f in zip(more, flags))]
    for tool_start, crossing in starts[1:]:
        for alpha in (1.0, 0.5):
            run_from(tool_start, crossing, alpha, obstacle)
    times = [r["time_to_target_s"] for r in rows if r["reached"]]
    contact = [r["contact_fraction"] for r in rows]
    summary = {
        "success_rate": float(np.mean([r["reached"] for r in rows])),
        "obstacle_entries": int(sum(r["obstacle_entries"] for r in rows)),
        "contact_fraction": float(np.nanmin(contact)) if contact else math.nan,
        "median_time_to_target_s": float(np.median(times)) if times else math.nan,
        "starts": len(starts),
        "crossing_starts": int(sum(c for _, c in starts)),
        "push_speed_mps": push,
        "force_rms_error_n": float(np.nanmax([r["force_rms_error_n"] for r in rows])),
        "force_max_n": float(max(r["force_max_n"] for r in rows)),
    }
    for alpha in (1.0, 0.5):
        sel = [r for r in rows if r["alpha"] == alpha]
        summary[f"alpha_{alpha:.1f}"] = {
            "success_rate": float(np.mean([r["reached"] for r in sel])),
            "median_time_to_target_s": float(
                np.median([r["time_to_target_s"] for r in sel if r["reached"]] or [math.nan])
            ),
        }
    return summary, runs, rows


def _experiment3(
    stroke: SessionRun,
    stroke_scenario: TeleopScenario,
    orient: SessionRun,
    orient_scenario: TeleopScenario,
) -> dict:
    """Experiment 3's metrics: each run's own, with what its scenario asked for."""
    keys = ("force_rms_error_n", "force_max_n", "contact_fraction", "sim_time_s")
    direction = stroke_scenario.fixture_specs()["direction"]
    given = [np.asarray(r.direction, float) for r in direction.regions]
    cos = abs(given[0] @ given[1]) / (np.linalg.norm(given[0]) * np.linalg.norm(given[1]))
    twists = [np.asarray(w.v, float) for w in stroke_scenario.operator.twists]
    weave = max(math.degrees(math.atan2(abs(v[0]), abs(v[1]))) for v in twists if v.any())
    tilts = orient_scenario.fixture_specs()["orientation"].tilts
    axis = orient.log.tool_axis
    tilt = angle_deg(axis, -orient.log.surface_normal)
    moving = (orient.log.in_contact > 0.5) & (orient.log.tangential_speed >= SLIDING_SPEED)
    return {
        "stroke": {
            **{k: stroke.metrics[k] for k in keys},
            "stroke_rms_error_deg": stroke.metrics["stroke_rms_error_deg"],
            "operator_rms_error_deg": stroke.metrics["stroke_operator_rms_error_deg"],
            "slant_deg": round(math.degrees(math.acos(min(cos, 1.0))), 1),
            "weave_deg": weave,
            "stroke_damping": stroke_scenario.fixture.stroke_damping,
        },
        "orientation": {
            **{k: orient.metrics[k] for k in keys},
            "tool_axis_rms_error_deg": orient.metrics["tool_axis_rms_error_deg"],
            "tilt_deg": float(max(tilts)),
            "axis_rate_deg": orient_scenario.fixture.axis_rate_deg,
            "tilt_max_deg": float(np.nanmax(tilt[moving])) if moving.any() else math.nan,
        },
    }


def _experiment3_figure(out: Path, stroke: SessionRun, orient: SessionRun) -> str:
    """experiment3.png (:func:`fixture_runs_figure`, seen along the path's mean normal); its
    name."""
    s, o = stroke.log, orient.log
    field = stroke.field
    if field is None or field.direction_query is None:
        raise RuntimeError("the stroke run computed no direction field")
    query = field.direction_query
    contact = s.in_contact > 0.5
    moving = contact & (s.tangential_speed >= SLIDING_SPEED) & (s.commanding > 0.5)
    errors = stroke_errors_deg(s.tool_velocity, s.surface_normal, s.direction)
    errors[~moving] = np.nan
    tilt = angle_deg(o.tool_axis, -o.surface_normal)
    field_tilt = angle_deg(o.tool_axis_target, -o.surface_normal)
    tilt[o.in_contact < 0.5] = np.nan
    fixture_runs_figure(
        out / "experiment3.png",
        query.points,
        query.normals,
        query.flow,
        s.tool_position[contact],
        s.time,
        errors,
        o.time,
        tilt,
        field_tilt,
    )
    return "experiment3.png"


def run_demo(
    out: Path,
    *,
    quick: bool = False,
    meshcat=None,
    log: Callable[[str], None] = print,
) -> int:
    """Run everything (see the module docstring); 0 when every target is met."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    sizes = DemoSizes.quick() if quick else DemoSizes()
    log("[field] experiment 2 on the field alone, the force field and the Euclidean baseline")
    metrics, figures = field_experiments(out, quick=quick, log=log)
    metrics["quick"] = quick
    log(f"[field] done in {time.perf_counter() - t0:.1f} s")
    with LoopbackStation() as station:
        log(f"[robot] station on {station.endpoint}, operator process connected")
        force, force_scenario = _sweep(station, "bunny_force.yaml", sizes.sweep, log)
        speed, _ = _sweep(station, "bunny_speed.yaml", sizes.sweep, log)
        guidance_scenario = TeleopScenario.load(config_path("bunny_guidance.yaml"))
        guide, guide_runs, rows = _guidance(station, guidance_scenario, sizes, meshcat, log)
        # Experiment 3: the operator's still second after contact is left out.
        stroke, stroke_scenario = _sweep(
            station, "bunny_stroke.yaml", sizes.fixture_sweep, log, still=1.0
        )
        orient, orient_scenario = _sweep(
            station, "bunny_orientation.yaml", sizes.fixture_sweep, log, still=1.0
        )
        endpoint = station.endpoint
    force_spec = force_scenario.fixture_specs()["force"]
    fm, sm = force.metrics, speed.metrics
    metrics["exp1"].update(
        {
            "force_rms_error_n": fm["force_rms_error_n"],
            "force_max_abs_error_n": fm["force_max_abs_error_n"],
            "force_range_n": float(np.ptp(force_spec.values)),
            "forces_n": [float(v) for v in force_spec.values],
            "contact_fraction": fm["contact_fraction"],
            "force_max_n": fm["force_max_n"],
            "speed_rms_error_mps": sm["speed_rms_error_mps"],
            "speed_contact_fraction": sm["contact_fraction"],
        }
    )
    metrics["exp2"]["robot"] = {
        **guide,
        "runs": [{k: v for k, v in r.items() if k != "path"} for r in rows],
    }
    metrics["exp3"] = _experiment3(stroke, stroke_scenario, orient, orient_scenario)
    all_runs = [force, speed, *guide_runs, stroke, orient]
    sim = sum(r.metrics["sim_time_s"] for r in all_runs)
    wall = sum(r.wall for r in all_runs)
    metrics["sim_time_s"] = sim
    metrics["realtime_factor"] = sim / wall if wall > 0 else math.nan
    metrics["link"] = {
        "endpoint": endpoint,
        "accepted": int(sum(r.link.get("accepted", 0) for r in all_runs)),
        "rejected": int(sum(r.link.get("rejected", 0) for r in all_runs)),
    }

    (out / "exp1_force").mkdir(exist_ok=True)
    (out / "exp1_speed").mkdir(exist_ok=True)
    write_plots(force.log, out / "exp1_force")
    write_plots(speed.log, out / "exp1_speed")
    figures["force"] = "exp1_force/force.png"
    figures["speed"] = "exp1_speed/speed.png"
    field = guide_runs[0].field
    names = list(field.region_names[1:])
    panels = [(f"α = {a:.1f}", [r["path"] for r in rows if r["alpha"] == a]) for a in (1.0, 0.5)]
    camera = guidance_scenario.camera
    viewpoint = np.asarray(camera.X_PB.GetDeterministicValue().translation())
    paths_figure(
        out / "robot_paths.png",
        field.points,
        field.query.region,
        panels,
        viewpoint=viewpoint,
        names=names,
    )
    figures["robot_paths"] = "robot_paths.png"
    figures["exp3"] = _experiment3_figure(out, stroke, orient)
    if guide_runs[0].html:
        (out / "meshcat.html").write_text(guide_runs[0].html)
        figures["meshcat"] = "meshcat.html"
    metrics["seconds"] = time.perf_counter() - t0
    metrics["machine"] = machine()
    metrics["targets_met"] = all(t.met for t in targets(metrics))
    (out / "metrics.json").write_text(json.dumps(json_ready(metrics), indent=2) + "\n")
    (out / "report.md").write_text(demo_report(metrics, figures))
    log("")
    log(summary_table(metrics))
    log(f"\nreport: {out / 'report.md'} ({metrics['seconds']:.0f} s)")
    return 0 if metrics["targets_met"] else 1
