"""``teleop-vf demo``: the paper's two experiments on the field alone, on a partial, noisy view
of the Stanford bunny — force interpolation (Laplace), and guidance around an obstacle with agents
integrated along the flow from many starts at depth noise σ = 0, 1 and 2 mm. Writes the fields
(NPZ and PLY), Figure 1's three panels, ``metrics.json`` and ``report.md``.
"""

from __future__ import annotations

import json
import platform
import time
from importlib import resources
from pathlib import Path

import numpy as np

from .agents import integrate_flow
from .data import load_bunny_mesh, synthetic_partial_view
from .figures import figure_one
from .pipeline import FieldResult, compute_field, write_result
from .query import FieldQuery
from .spec import FieldSpec, load_spec

#: Where the simulated camera looks at the bunny from (metres, scan coordinates).
CAMERA = np.array([-0.05, 0.32, 0.42])
SAMPLES = 60_000  # surface samples before visibility: about 25k points in view


def config_path(name: str) -> Path:
    """A file of the repository's ``configs/`` folder."""
    here = Path(__file__).resolve().parent.parent / "configs" / name
    if here.exists():
        return here
    return Path(str(resources.files("teleop_vf") / "configs" / name))


def _starts(result: FieldResult, count: int, seed: int) -> np.ndarray:
    """Free points spread over the visible surface (farthest-point sampling, seeded)."""
    free = np.flatnonzero(result.segmentation.region == 0)
    rng = np.random.default_rng(seed)
    pts = result.surface.points
    chosen = [int(rng.choice(free))]
    d = np.linalg.norm(pts[free] - pts[chosen[0]], axis=1)
    for _ in range(count - 1):
        i = int(free[np.argmax(d)])
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(pts[free] - pts[i], axis=1))
    return pts[chosen]


def _guidance_run(result: FieldResult, count: int, seed: int) -> dict:
    q = FieldQuery.from_result(result)
    roles = result.spec.roles
    targets = [i + 1 for i, r in enumerate(roles) if r == "target"]
    obstacles = [i + 1 for i, r in enumerate(roles) if r == "obstacle"]
    h = result.surface.spacing
    extent = float(np.ptp(result.surface.points, axis=0).max())
    run = integrate_flow(
        q,
        _starts(result, count, seed),
        targets=np.array(targets),
        obstacles=np.array(obstacles),
        step=0.5 * h,
        max_steps=int(6 * extent / (0.5 * h)),
    )
    return {
        "run": run,
        "success_rate": run.success_rate,
        "obstacle_entries": int(run.obstacle_entries.sum()),
        "agents": len(run.reached),
        "median_path_steps": float(np.median(run.steps)),
    }


def run_field_demo(out: Path, *, quick: bool = False, log=print) -> int:
    """Run the field-only experiments and write the report folder; returns an exit status."""
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    vertices, faces = load_bunny_mesh()
    force_spec: FieldSpec = load_spec(config_path("field_force.yaml"))
    guide_spec: FieldSpec = load_spec(config_path("field_guidance.yaml"))
    n_agents = 40 if quick else 200
    metrics: dict = {"exp1": {}, "exp2": {"field": {"success_rate": {}, "obstacle_entries": {}}}}
    results = {}
    for sigma_mm in (0, 1, 2):
        log(f"[demo] camera view of the bunny, depth noise σ = {sigma_mm} mm")
        cloud = synthetic_partial_view(
            vertices, faces, CAMERA, SAMPLES // (2 if quick else 1), noise_std=sigma_mm * 1e-3
        )
        t0 = time.perf_counter()
        guide = compute_field(cloud, guide_spec, name=f"bunny σ={sigma_mm} mm")
        t_field = time.perf_counter() - t0
        log(f"[demo]   guidance field on {len(guide.cloud)} points in {t_field:.2f} s; agents…")
        g = _guidance_run(guide, n_agents, seed=sigma_mm)
        key = f"sigma_{sigma_mm}mm"
        metrics["exp2"]["field"]["success_rate"][key] = g["success_rate"]
        metrics["exp2"]["field"]["obstacle_entries"][key] = g["obstacle_entries"]
        log(
            f"[demo]   {g['agents']} agents: success {g['success_rate']:.3f}, "
            f"obstacle entries {g['obstacle_entries']}"
        )
        if sigma_mm == 1:
            results["guidance"] = (guide, g["run"])
            t0 = time.perf_counter()
            force = compute_field(cloud, force_spec, name="bunny σ=1 mm")
            metrics["exp1"]["field_seconds"] = time.perf_counter() - t0
            results["force"] = force
    force = results["force"]
    guide, run = results["guidance"]
    v = force.behaviour.value
    metrics["exp1"].update(
        {
            "points": len(force.cloud),
            "spacing_m": force.surface.spacing,
            "force_range_n": float(np.ptp(force.spec.values)),
            "force_min_n": float(v.min()),
            "force_max_n": float(v.max()),
        }
    )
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
    metrics["seconds"] = time.perf_counter() - t_start
    metrics["machine"] = {"python": platform.python_version(), "cpus": _cpus()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "report.md").write_text(_report(metrics, fig.name))
    log(f"[demo] report: {out / 'report.md'} ({metrics['seconds']:.1f} s)")
    return 0


def _on(target: FieldResult, source: FieldResult, values: np.ndarray) -> np.ndarray:
    """Per-point values of ``source`` carried to ``target``'s points (same cloud, same order)."""
    if len(target.cloud) == len(source.cloud):
        return values
    q = source.surface.tree.query(target.surface.points)[1]
    return values[q]


def _cpus() -> int:
    import os

    return os.cpu_count() or 1


def _report(m: dict, figure: str) -> str:
    f = m["exp2"]["field"]
    rows = "\n".join(
        f"| {k.replace('sigma_', 'σ = ').replace('mm', ' mm')} | {f['success_rate'][k]:.3f} | "
        f"{f['obstacle_entries'][k]} |"
        for k in f["success_rate"]
    )
    e1 = m["exp1"]
    return f"""# Diffusion-based virtual fixtures on the bunny — field experiments

A simulated depth camera sees part of the Stanford bunny ({e1["points"]} points, mean spacing
h = {e1["spacing_m"] * 1000:.2f} mm). Two regions carry contact forces; an obstacle and a target
carry guidance.

![Figure 1]({figure})

## Experiment 1 — force interpolation (Laplace)

Diffused force between {e1["force_min_n"]:.2f} N and {e1["force_max_n"]:.2f} N (regions
{e1["force_range_n"]:.0f} N apart); computed in {e1["field_seconds"]:.2f} s.

## Experiment 2 — guidance on the field alone

Agents follow the flow from starts spread over the free surface.

| depth noise | success rate | obstacle entries |
|---|---|---|
{rows}

Total time {m["seconds"]:.1f} s on {m["machine"]["cpus"]} CPUs, Python {m["machine"]["python"]}.
"""
