"""``teleop-vf demo``: the paper's two experiments on the field alone, on a partial, noisy view
of the Stanford bunny — force interpolation (Laplace), and guidance around an obstacle with agents
integrated along the flow from many starts at depth noise σ = 0, 1 and 2 mm. Writes the fields
(NPZ and PLY), Figure 1's three panels, ``metrics.json`` and ``report.md``.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np

from teleop_vf.experiments.agents import AgentRun, farthest_point_sample, integrate_flow
from teleop_vf.experiments.baseline import (
    euclidean_behaviour,
    euclidean_flow,
    off_surface_share,
    surface_slope,
)
from teleop_vf.experiments.data import load_bunny_mesh, synthetic_partial_view
from teleop_vf.experiments.figures import baseline_figure, figure_one
from teleop_vf.field.pipeline import FieldResult, compute_field, write_result
from teleop_vf.field.query import FieldQuery
from teleop_vf.field.spec import FieldSpec, load_spec
from teleop_vf.paths import config_path

#: Where the simulated camera looks at the bunny from (metres, scan coordinates).
CAMERA = np.array([-0.05, 0.32, 0.42])
SAMPLES = 60_000  # surface samples before visibility: about 25k points in view


def _starts(result: FieldResult, count: int, seed: int) -> np.ndarray:
    """Free points spread over the visible surface: a seeded random one, then farthest-point
    sampling from it."""
    free = np.flatnonzero(result.segmentation.region == 0)
    pts = result.surface.points
    first = int(np.random.default_rng(seed).choice(free))
    rest = free[farthest_point_sample(pts[free], count - 1, initial=pts[[first]])]
    return pts[np.concatenate([[first], rest])]


def _role_ids(result: FieldResult, role: str) -> np.ndarray:
    return np.array([i + 1 for i, r in enumerate(result.spec.roles) if r == role])


def _agents(result: FieldResult, query: FieldQuery, count: int, seed: int) -> AgentRun:
    """``count`` agents from :func:`_starts` along ``query``'s flow, half a spacing a step."""
    h = result.surface.spacing
    extent = float(np.ptp(result.surface.points, axis=0).max())
    return integrate_flow(
        query,
        _starts(result, count, seed),
        targets=_role_ids(result, "target"),
        obstacles=_role_ids(result, "obstacle"),
        step=0.5 * h,
        max_steps=int(6 * extent / (0.5 * h)),
    )


def _guidance_run(result: FieldResult, count: int, seed: int) -> dict:
    run = _agents(result, FieldQuery.from_result(result), count, seed)
    return {
        "run": run,
        "success_rate": run.success_rate,
        "obstacle_entries": int(run.obstacle_entries.sum()),
        "agents": len(run.reached),
        "median_path_steps": float(np.median(run.steps)),
    }


def field_experiments(out: Path, *, quick: bool = False, log=print) -> tuple[dict, dict]:
    """Experiment 2 on the field alone (agents from many starts at σ = 0, 1 and 2 mm), the
    force field of Experiment 1 on the same view, the Euclidean baseline of both, Figure 1 and
    the baseline figure, and the fields' files. Returns (metrics, figure file names)."""
    out.mkdir(parents=True, exist_ok=True)
    vertices, faces = load_bunny_mesh()
    force_spec: FieldSpec = load_spec(config_path("field_force.yaml"))
    guide_spec: FieldSpec = load_spec(config_path("field_guidance.yaml"))
    n_agents = 200
    metrics: dict = {
        "exp1": {"field": {}},
        "exp2": {"field": {"success_rate": {}, "obstacle_entries": {}, "agents": n_agents}},
        "baseline": {"exp1": {}, "exp2": {"field": {"success_rate": {}, "obstacle_entries": {}}}},
    }
    results = {}
    base2 = metrics["baseline"]["exp2"]["field"]
    for sigma_mm in (0, 1, 2):
        cloud = synthetic_partial_view(
            vertices, faces, CAMERA, SAMPLES // (2 if quick else 1), noise_std=sigma_mm * 1e-3
        )
        t0 = time.perf_counter()
        guide = compute_field(cloud, guide_spec, name=f"bunny σ={sigma_mm} mm")
        t_field = time.perf_counter() - t0
        g = _guidance_run(guide, n_agents, seed=sigma_mm)
        e = _euclidean_run(guide, n_agents, seed=sigma_mm)
        key = f"sigma_{sigma_mm}mm"
        metrics["exp2"]["field"]["success_rate"][key] = g["success_rate"]
        metrics["exp2"]["field"]["obstacle_entries"][key] = g["obstacle_entries"]
        base2["success_rate"][key] = e["success_rate"]
        base2["obstacle_entries"][key] = e["obstacle_entries"]
        base2.setdefault("agents_entering", {})[key] = e["agents_entering"]
        log(
            f"[field] σ = {sigma_mm} mm: {len(guide.cloud)} points, field {t_field:.2f} s; "
            f"{g['agents']} agents success {g['success_rate']:.3f}, obstacle entries "
            f"{g['obstacle_entries']} (Euclidean: {e['success_rate']:.3f}, "
            f"{e['obstacle_entries']} in {e['agents_entering']} agents)"
        )
        if sigma_mm == 1:
            results["guidance"] = (guide, g["run"], e["run"])
            base2["off_surface_share"] = e["off_surface_share"]
            metrics["exp2"]["field"]["off_surface_share"] = off_surface_share(
                guide.guidance.flow, guide.surface.normals
            )
            t0 = time.perf_counter()
            force = compute_field(cloud, force_spec, name="bunny σ=1 mm")
            metrics["exp1"]["field"]["seconds"] = time.perf_counter() - t0
            results["force"] = force
    force = results["force"]
    guide, run, erun = results["guidance"]
    v = force.behaviour.value
    free = force.segmentation.region == 0
    v_e = euclidean_behaviour(
        force.surface.points, force.segmentation.region, np.asarray(force.spec.values, float)
    )
    slope = surface_slope(force.surface.gradient, v, free)
    slope_e = surface_slope(force.surface.gradient, v_e, free)
    metrics["exp1"]["field"].update(
        {
            "points": len(force.cloud),
            "spacing_m": force.surface.spacing,
            "force_range_n": float(np.ptp(force.spec.values)),
            "force_min_n": float(v.min()),
            "force_max_n": float(v.max()),
            "force_slope_p99_n_per_m": float(np.percentile(slope, 99)),
        }
    )
    metrics["baseline"]["exp1"] = {
        "force_max_difference_n": float(np.abs(v_e - v)[free].max()),
        "force_rms_difference_n": float(np.sqrt(np.mean((v_e - v)[free] ** 2))),
        "force_slope_p99_n_per_m": float(np.percentile(slope_e, 99)),
    }
    write_result(force, out / "force.npz")
    write_result(force, out / "force.ply")
    write_result(guide, out / "guidance.npz")
    write_result(guide, out / "guidance.ply")
    few = run.paths[:, :: max(1, run.paths.shape[1] // 12)]
    # One figure: regions of the force experiment, its field, and the guidance flow (with the
    # guidance experiment's own regions) on the same view.
    fig = figure_one(
        out / "figure1.png",
        force.surface.points,
        force.segmentation.region,
        force.boundary,
        list(force.segmentation.names),
        v,
        "contact force (N)",
        _on(force, guide, guide.guidance.flow),
        few,
        viewpoint=CAMERA,
        flow_region=_on(force, guide, guide.segmentation.region),
    )
    pick = slice(None, None, max(1, run.paths.shape[1] // 16))
    base = baseline_figure(
        out / "baseline.png",
        force.surface.points,
        np.abs(v_e - v),
        guide.surface.points,
        guide.segmentation.region,
        list(np.swapaxes(run.paths[:, pick], 0, 1)),
        list(np.swapaxes(erun.paths[:, pick], 0, 1)),
        viewpoint=CAMERA,
    )
    return metrics, {"figure1": fig.name, "baseline": base.name}


def _euclidean_run(result: FieldResult, count: int, seed: int) -> dict:
    """Agents from the same starts on the straight-line guidance of the Euclidean baseline."""
    s = result.surface
    region = result.segmentation.region
    flow = euclidean_flow(s.points, region, _role_ids(result, "target"))
    q = FieldQuery(
        s.points, s.normals, region, np.zeros(len(region)), np.zeros_like(flow), s.spacing, flow
    )
    run = _agents(result, q, count, seed)
    return {
        "run": run,
        "success_rate": run.success_rate,
        "obstacle_entries": int(run.obstacle_entries.sum()),
        "agents_entering": int((run.obstacle_entries > 0).sum()),
        "off_surface_share": off_surface_share(flow, s.normals),
    }


def machine() -> dict:
    """What the numbers were measured on."""
    import os

    processor = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            processor = next(
                (line.split(":", 1)[1].strip() for line in f if line.startswith("model name")),
                processor,
            )
    except OSError:
        pass
    return {
        "python": platform.python_version(),
        "cpus": os.cpu_count() or 1,
        "processor": processor,
    }


def _on(target: FieldResult, source: FieldResult, values: np.ndarray) -> np.ndarray:
    """Per-point values of ``source`` carried to ``target``'s points (same cloud, same order)."""
    if len(target.cloud) == len(source.cloud):
        return values
    q = source.surface.tree.query(target.surface.points)[1]
    return values[q]
