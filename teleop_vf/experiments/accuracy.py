"""Accuracy on noisy camera clouds (``teleop-vf bench --accuracy``): guidance that agents follow,
and the force field against a dense clean reference, for ours and the authors' stack.

Views. A depth camera's view of a mesh: uniform surface samples the camera sees (ray casting),
each moved along its view ray by Gaussian depth noise σ; the noise-free point of each sample is
kept, so labels (as a camera's label image would give them) and errors refer to the true
surface. The bunny stands as the station places it (1.8×, x = 0.6 m, yaw 90°, the camera at
[1.25, 0, 0.7]); the sphere (R = 80 mm) is seen from 0.45 m.

Layouts. Obstacle and target balls on the bunny (the last with two obstacle balls 6 mm apart, a
narrow passage); on the sphere a wall along the equator with a gap of 4, 8 or 16 mm (the only
way to the target) and a ball. Starts: free points of the noise-free view whose graph path to
the target avoids the obstacle, spread by farthest-point sampling; the same samples at every σ.

Agents follow ``flow`` (:func:`teleop_vf.experiments.agents.follow_flow`, a step of h); success,
obstacle entries, lost agents and the path length against the graph-geodesic length (8 nearest,
through free points, on the noise-free view). Force: the Laplace field of two regions (5 N and
20 N) on the noisy view against the same field on a clean view of twice the samples, at the
noise-free positions of the free points.

Configurations, side by side on the same clouds in one run: ``ours`` (the default pipeline),
``ours, raw`` (no denoising and no flow barrier: the pipeline before either existed) and
``authors`` (:mod:`teleop_vf.experiments.reference`; skipped without the ``reference`` extra).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from teleop_vf.experiments import reference
from teleop_vf.experiments.agents import farthest_point_sample, follow_flow
from teleop_vf.experiments.data import load_bunny_mesh, visible_samples
from teleop_vf.field.cleaning import clean
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.diffusion import SolverCache
from teleop_vf.field.neighbors import knn, mean_spacing
from teleop_vf.field.pipeline import compute_field
from teleop_vf.field.regions import LabelSelector, segment
from teleop_vf.field.scalar_fields import guidance_field
from teleop_vf.field.spec import CleaningSpec, FieldSpec, RegionSpec
from teleop_vf.field.surface import build_surface

__all__ = [
    "CONFIGS",
    "SIGMAS_MM",
    "AccuracyReport",
    "Layout",
    "Shape",
    "View",
    "bunny_shape",
    "camera_view",
    "run_accuracy",
    "sphere_shape",
]

#: Depth noise levels (mm).
SIGMAS_MM = (0.0, 0.5, 1.0, 2.0, 3.0)
#: Configurations compared (module docstring).
CONFIGS = ("ours", "ours, raw", "authors")
#: Behaviour values of the force field's two regions (N).
FORCES = (5.0, 20.0)
#: Steps an agent may take, in multiples of the view's extent over h.
STEP_BUDGET = 3.0

Progress = Callable[[str], None] | None


@dataclass(frozen=True)
class View:
    """A camera's view: noisy points, their noise-free positions, the viewpoint."""

    points: np.ndarray
    clean: np.ndarray
    viewpoint: np.ndarray


def camera_view(
    vertices: np.ndarray,
    faces: np.ndarray,
    viewpoint: np.ndarray,
    samples: int,
    *,
    sigma: float = 0.0,
    seed: int = 0,
    noise_seed: int = 0,
) -> View:
    """The samples a camera at ``viewpoint`` sees, moved along their rays by N(0, σ) (m)."""
    clean_points, direction = visible_samples(vertices, faces, viewpoint, samples, seed=seed)
    rng = np.random.default_rng([noise_seed, 1])
    noisy = clean_points + rng.normal(scale=sigma, size=(len(clean_points), 1)) * direction
    return View(noisy if sigma > 0 else clean_points, clean_points, np.asarray(viewpoint, float))


@dataclass(frozen=True)
class Layout:
    """Obstacle balls and a target ball (centre, radius in m) labelling the noise-free points,
    or a wall on a sphere with a gap (``wall_gap`` m) and the target ball."""

    obstacles: tuple[tuple[tuple[float, float, float], float], ...]
    target: tuple[tuple[float, float, float], float]
    wall_gap: float | None = None
    wall_radius: float = 0.0
    wall_half_width: float = 0.006

    def labels(self, p: np.ndarray) -> np.ndarray:
        """0 free, 1 obstacle, 2 target."""
        lab = np.zeros(len(p), dtype=np.int64)
        for c, r in self.obstacles:
            lab[np.linalg.norm(p - np.asarray(c), axis=1) <= r] = 1
        if self.wall_gap is not None:
            R = self.wall_radius
            lat = R * np.arcsin(np.clip(p[:, 2] / R, -1, 1))
            lon = R * np.arctan2(p[:, 1], p[:, 0])
            lab[(np.abs(lat) < self.wall_half_width) & (np.abs(lon) > 0.5 * self.wall_gap)] = 1
        c, r = self.target
        lab[np.linalg.norm(p - np.asarray(c), axis=1) <= r] = 2
        return lab


@dataclass(frozen=True)
class Shape:
    """A mesh, the camera, the samples of a view, the layouts and the force field's regions."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    viewpoint: np.ndarray
    samples: int
    layouts: dict[str, Layout]
    force: Layout


def _ball(c: Sequence[float], r: float) -> tuple[tuple[float, float, float], float]:
    return (tuple(float(x) for x in c), float(r))  # type: ignore[return-value]


#: The station's bunny placement and camera (diagrams.models, configs/bunny_*.yaml).
BUNNY_SCALE, BUNNY_XY, BUNNY_CAMERA = 1.8, (0.6, 0.0), (1.25, 0.0, 0.7)


def bunny_shape(samples: int = 101_880) -> Shape:
    """The bunny as the station places it, five ball layouts and a narrow passage (two
    obstacles 6 mm apart); 101,880 samples give the station's view of about 43,700 points."""
    v, f = load_bunny_mesh()
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    used, f = np.unique(f, return_inverse=True)
    f = f.reshape(-1, 3)
    p = BUNNY_SCALE * np.column_stack([v[used, 0], -v[used, 2], v[used, 1]])
    lo, hi = p.min(axis=0), p.max(axis=0)
    p -= [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
    p = p @ np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) + [*BUNNY_XY, 0.0]
    flank, back = (0.67511526, 0.01045203, 0.14633157), (0.60785391, 0.0418926, 0.17483159)
    c = np.array(flank)
    layouts = {
        "flank": Layout((_ball(flank, 0.018),), _ball(back, 0.012)),
        "flank_head": Layout(
            (_ball([0.6815, -0.0043, 0.1226], 0.018),), _ball([0.6453, -0.134, 0.2056], 0.012)
        ),
        "flank_low": Layout(
            (_ball([0.7051, 0.0347, 0.0726], 0.018),), _ball([0.6739, -0.05, 0.0511], 0.012)
        ),
        "back": Layout(
            (_ball([0.6135, -0.0455, 0.2138], 0.018),), _ball([0.6362, 0.0019, 0.171], 0.012)
        ),
        "flank_rear": Layout(
            (_ball([0.6911, 0.0586, 0.1092], 0.018),), _ball([0.6808, -0.0397, 0.0881], 0.012)
        ),
        "passage_6mm": Layout(
            (_ball(c + np.array([0, -0.021, 0]), 0.018), _ball(c + np.array([0, 0.021, 0]), 0.018)),
            _ball(back, 0.012),
        ),
    }
    force = Layout((_ball(flank, 0.02),), _ball([0.6453, -0.134, 0.2056], 0.02))
    return Shape("bunny", p, f.astype(np.int64), np.array(BUNNY_CAMERA), samples, layouts, force)


def sphere_shape(samples: int = 48_000, radius: float = 0.08) -> Shape:
    """A sphere seen from 0.45 m: walls along the equator with gaps of 4, 8 and 16 mm, and a
    ball; 48,000 samples give about 19,700 points in view (h ≈ 1.3 mm)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=200)
    V, F = np.asarray(m.vertices), np.asarray(m.triangles).astype(np.int64)
    top = (radius * np.cos(0.5), 0.0, radius * np.sin(0.5))
    layouts = {
        f"wall_gap_{g}mm": Layout((), _ball(top, 0.012), wall_gap=g * 1e-3, wall_radius=radius)
        for g in (4, 8, 16)
    }
    side = (radius * np.cos(0.35), -radius * np.sin(0.35), 0.0)
    layouts["ball"] = Layout((_ball([radius, 0, 0], 0.018),), _ball(side, 0.012))
    force = Layout(
        (_ball([radius * np.cos(0.4), 0, -radius * np.sin(0.4)], 0.02),), _ball(top, 0.02)
    )
    return Shape("sphere", V, F, np.array([0.45, 0.0, 0.0]), samples, layouts, force)


# ----------------------------------------------------------------------------------------------
# The stacks


@dataclass(frozen=True)
class Flowed:
    """One configuration's guidance on one cloud: points, normals, flow, labels, h, seconds."""

    points: np.ndarray
    normals: np.ndarray
    flow: np.ndarray
    region: np.ndarray
    spacing: float
    seconds: float
    applied: str


def _guidance_spec(cleaning: CleaningSpec | None = None) -> FieldSpec:
    return FieldSpec(
        regions=(
            RegionSpec("obstacle", LabelSelector(1), role="obstacle"),
            RegionSpec("target", LabelSelector(2), role="target"),
        ),
        field="guidance",
        cleaning=cleaning or CleaningSpec(),
    )


def _force_spec(cleaning: CleaningSpec | None = None) -> FieldSpec:
    return FieldSpec(
        regions=(
            RegionSpec("soft", LabelSelector(1), value=FORCES[0]),
            RegionSpec("firm", LabelSelector(2), value=FORCES[1]),
        ),
        field="laplace",
        cleaning=cleaning or CleaningSpec(),
    )


def _ours(cloud: PointCloud) -> Flowed:
    t0 = time.perf_counter()
    r = compute_field(cloud, _guidance_spec())
    g = r.guidance
    assert g is not None
    s = r.surface
    return Flowed(
        s.points,
        s.normals,
        g.flow,
        r.segmentation.region,
        s.spacing,
        time.perf_counter() - t0,
        r.denoising.describe(),
    )


def _ours_raw(cloud: PointCloud) -> Flowed:
    """The pipeline without denoising and without the flow barrier."""
    t0 = time.perf_counter()
    cleaned, _ = clean(cloud)
    s = build_surface(cleaned.points, viewpoint=cleaned.viewpoint)
    seg = segment(cleaned, [("obstacle", LabelSelector(1)), ("target", LabelSelector(2))])
    g = guidance_field(s, seg, ["obstacle", "target"], cache=SolverCache(), barrier_spacings=0.0)
    return Flowed(
        s.points, s.normals, g.flow, seg.region, s.spacing, time.perf_counter() - t0, "raw"
    )


class _Authors:
    """The authors' stack on one cloud: its geometry (normals, Laplacian, gradient) once, then
    per layout the target and obstacle potentials and flow = the unit gradient of the target
    potential on free points, of the obstacle potential inside obstacles, zero in targets."""

    def __init__(self, points: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.points = reference.clean_cloud(points)
        if len(self.points) != len(points):
            raise RuntimeError("the reference cleaning changed the cloud; labels would not match")
        self.normals = reference.estimate_normals(self.points)
        L, self.mass = reference.laplacian(self.points)
        self.W = reference.edge_weights(sp.csr_matrix(L))
        self.gradient = reference.gradient_operator(self.points)
        self.h = reference.mean_edge_length(self.points)
        # Agents step by the spacing ours uses (mean distance to the 6 nearest), for equal steps.
        self.step = mean_spacing(knn(self.points, 6))
        self.seconds = time.perf_counter() - t0

    def guidance(self, region: np.ndarray) -> Flowed:
        t0 = time.perf_counter()
        W, mass, t = self.W, self.mass, self.h * self.h
        obstacle, target = region == 1, region == 2
        u_o = reference._potential(W, mass, obstacle, reference._border(obstacle, W), t)
        tb = reference._border(target, W)
        u_t = reference._potential(W, mass, (region == 0) | tb, tb, t)
        d_t = reference._unit(self.gradient.grad(u_t))
        d_o = reference._unit(self.gradient.grad(u_o))
        flow = np.nan_to_num(np.where(obstacle[:, None], d_o, d_t))
        flow[target] = 0.0
        seconds = self.seconds + time.perf_counter() - t0
        return Flowed(self.points, self.normals, flow, region, self.step, seconds, "")

    def force(self, region: np.ndarray) -> np.ndarray:
        return reference.behaviour_laplace(self.W, region, np.asarray(FORCES))


def _authors_available() -> bool:
    try:
        reference._require("robust_laplacian")
        reference._require("pcdiff")
    except reference.ReferenceUnavailable:
        return False
    return True


# ----------------------------------------------------------------------------------------------
# The run


def _graph_geodesic(points: np.ndarray, labels: np.ndarray, k: int = 8) -> np.ndarray:
    """Shortest path length along the kNN graph from every point to the target (label 2),
    through non-obstacle points."""
    from scipy.sparse.csgraph import dijkstra

    nb = knn(points, k)
    rows = np.repeat(np.arange(len(points)), nb.k)
    cols, w = nb.index.ravel(), nb.distance.ravel()
    keep = (labels[rows] != 1) & (labels[cols] != 1)
    g = sp.csr_matrix((w[keep], (rows[keep], cols[keep])), shape=(len(points),) * 2)
    g = g.maximum(g.T)
    return dijkstra(g, directed=False, indices=np.flatnonzero(labels == 2), min_only=True)


def _starts(clean_points: np.ndarray, labels: np.ndarray, count: int, seed: int = 0):
    """Indices of ``count`` free points that reach the target avoiding the obstacle, spread by
    farthest-point sampling from a seeded random one, and their graph-geodesic lengths."""
    d = _graph_geodesic(clean_points, labels)
    cand = np.flatnonzero((labels == 0) & np.isfinite(d))
    first = int(np.random.default_rng(seed).choice(cand))
    rest = cand[farthest_point_sample(clean_points[cand], count - 1, initial=clean_points[[first]])]
    idx = np.concatenate([[first], rest])
    return idx, d[idx]


@dataclass(frozen=True)
class AccuracyReport:
    """Rows (dicts: kind ``agents`` or ``force``), the setting and the machine."""

    rows: tuple[dict, ...]
    setting: dict
    machine: dict

    def to_dict(self) -> dict:
        return {"rows": list(self.rows), "setting": self.setting, "machine": self.machine}

    def to_markdown(self) -> str:
        return accuracy_markdown(self)


def run_accuracy(
    *,
    shapes: Sequence[Shape] | None = None,
    sigmas_mm: Sequence[float] = SIGMAS_MM,
    agents: int = 150,
    configs: Sequence[str] = CONFIGS,
    layouts: int | None = None,
    progress: Progress = None,
    seed: int = 0,
) -> AccuracyReport:
    """Every shape × σ × layout × configuration (module docstring). ``layouts`` keeps the first
    so many layouts of each shape; ``authors`` is dropped without the ``reference`` extra."""
    from teleop_vf.experiments.bench import load_average, machine

    load0 = load_average()
    t_start = time.perf_counter()
    shapes = list(shapes) if shapes is not None else [bunny_shape(), sphere_shape()]
    configs = [c for c in configs if c != "authors" or _authors_available()]
    rows: list[dict] = []

    def say(msg: str) -> None:
        if progress is not None:
            progress(msg)

    for shape in shapes:
        chosen = dict(list(shape.layouts.items())[:layouts] if layouts else shape.layouts)
        base = camera_view(shape.vertices, shape.faces, shape.viewpoint, shape.samples, seed=seed)
        starts = {n: _starts(base.clean, L.labels(base.clean), agents) for n, L in chosen.items()}
        dense = camera_view(
            shape.vertices, shape.faces, shape.viewpoint, 2 * shape.samples, seed=seed + 1
        )
        truth = compute_field(
            PointCloud(
                dense.clean, labels=shape.force.labels(dense.clean), viewpoint=dense.viewpoint
            ),
            _force_spec(CleaningSpec(denoise="none")),
        )
        from scipy.spatial import cKDTree

        dense_tree = cKDTree(truth.surface.points)
        extent = float(np.ptp(base.clean, axis=0).max())
        for sigma in sigmas_mm:
            v = camera_view(
                shape.vertices,
                shape.faces,
                shape.viewpoint,
                shape.samples,
                sigma=sigma * 1e-3,
                seed=seed,
                noise_seed=seed,
            )
            authors = _Authors(v.points) if "authors" in configs else None
            rows += _force_rows(shape, sigma, v, truth.value, dense_tree, configs, authors)
            for r in rows[-len(configs) :]:
                say(json.dumps(r))
            for name, layout in chosen.items():
                lab = layout.labels(v.clean)
                cloud = PointCloud(v.points, labels=lab, viewpoint=v.viewpoint)
                idx, geodesic = starts[name]
                for config in configs:
                    if config == "ours":
                        f = _ours(cloud)
                    elif config == "ours, raw":
                        f = _ours_raw(cloud)
                    else:
                        f = authors.guidance(lab)  # type: ignore[union-attr]
                    w = follow_flow(
                        f.points,
                        f.normals,
                        f.flow,
                        f.region == 1,
                        f.region == 2,
                        v.points[idx],
                        step=f.spacing,
                        max_steps=int(STEP_BUDGET * extent / f.spacing),
                    )
                    ratio = w.length[w.reached] / np.maximum(geodesic[w.reached], 1e-12)
                    rows.append(
                        {
                            "kind": "agents",
                            "shape": shape.name,
                            "layout": name,
                            "sigma_mm": float(sigma),
                            "config": config,
                            "agents": len(idx),
                            "points": len(f.points),
                            "reached": int(w.reached.sum()),
                            "entered": int(w.entered.sum()),
                            "lost": int(w.lost.sum()),
                            "path_ratio_median": float(np.median(ratio)) if len(ratio) else None,
                            "path_ratio_p90": float(np.percentile(ratio, 90))
                            if len(ratio)
                            else None,
                            "seconds": float(f.seconds),
                            "applied": f.applied,
                        }
                    )
                    say(json.dumps(rows[-1]))
    setting = {
        "shapes": [s.name for s in shapes],
        "samples": {s.name: s.samples for s in shapes},
        "sigmas_mm": [float(s) for s in sigmas_mm],
        "agents": agents,
        "configs": list(configs),
        "layouts": layouts,
        "seconds": time.perf_counter() - t_start,
    }
    return AccuracyReport(tuple(rows), setting, asdict(machine(load0)))


def _force_rows(shape, sigma, v, truth, dense_tree, configs, authors) -> list[dict]:
    """The force field's error (N) on the free points, per configuration."""
    lab = shape.force.labels(v.clean)
    cloud = PointCloud(v.points, labels=lab, viewpoint=v.viewpoint)
    _, near = dense_tree.query(v.clean)
    expected = truth[near]
    free = lab == 0
    out = []
    for config in configs:
        t0 = time.perf_counter()
        if config == "authors":
            value = authors.force(lab)
        else:
            denoise = "auto" if config == "ours" else "none"
            r = compute_field(cloud, _force_spec(CleaningSpec(denoise=denoise)))
            if len(r.source_index) != len(cloud) or not np.array_equal(
                r.source_index, np.arange(len(cloud))
            ):
                raise RuntimeError("cleaning dropped points; errors would not match")
            value = r.value
        e = np.abs(np.asarray(value) - expected)[free]
        out.append(
            {
                "kind": "force",
                "shape": shape.name,
                "sigma_mm": float(sigma),
                "config": config,
                "rms_n": float(np.sqrt(np.mean(e**2))),
                "p99_n": float(np.percentile(e, 99)),
                "max_n": float(e.max()),
                "seconds": time.perf_counter() - t0,
            }
        )
    return out


# ----------------------------------------------------------------------------------------------
# Report


def _agent_totals(rows: Sequence[dict]) -> dict:
    """Per (shape, σ, config): sums over layouts, the worst layout and the median path ratio."""
    out: dict = {}
    for r in rows:
        if r["kind"] != "agents":
            continue
        a = out.setdefault(
            (r["shape"], r["sigma_mm"], r["config"]),
            {"agents": 0, "reached": 0, "entered": 0, "lost": 0, "worst": None, "ratios": []},
        )
        for k in ("agents", "reached", "entered", "lost"):
            a[k] += r[k]
        share = r["reached"] / max(r["agents"], 1)
        a["worst"] = share if a["worst"] is None else min(a["worst"], share)
        if r["path_ratio_median"] is not None:
            a["ratios"].append(r["path_ratio_median"])
    return out


def accuracy_markdown(report: AccuracyReport) -> str:
    rows = report.rows
    configs = report.setting["configs"]
    m = report.machine
    lines = [
        "# Accuracy on noisy camera views",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; load "
        f"{m['load'][0]:.2f} before, {m['load'][1]:.2f} after. Setting: "
        f"{', '.join(report.setting['shapes'])}; σ = "
        f"{', '.join(f'{s:g}' for s in report.setting['sigmas_mm'])} mm; "
        f"{report.setting['agents']} agents per layout; {report.setting['seconds']:.0f} s.",
        "",
        "## Agents along `flow` (sums over layouts)",
        "",
        "reached / entered an obstacle / lost, of all agents; success %; the worst layout's "
        "success; median path length / graph geodesic.",
        "",
        "| shape | σ (mm) | " + " | ".join(configs) + " |",
        "|---|---:|" + "---|" * len(configs),
    ]
    totals = _agent_totals(rows)
    for shape, sigma in sorted({(k[0], k[1]) for k in totals}):
        cells = []
        for c in configs:
            a = totals.get((shape, sigma, c))
            if a is None:
                cells.append("–")
                continue
            ratio = f"{np.median(a['ratios']):.2f}" if a["ratios"] else "–"
            cells.append(
                f"{a['reached']}/{a['entered']}/{a['lost']} of {a['agents']}: "
                f"{100 * a['reached'] / max(a['agents'], 1):.1f} % (worst {100 * a['worst']:.0f} %)"
                f", path {ratio}"
            )
        lines.append(f"| {shape} | {sigma:g} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Per layout",
        "",
        "| shape | layout | σ (mm) | " + " | ".join(configs) + " | ours applied |",
        "|---|---|---:|" + "---|" * len(configs) + "---|",
    ]
    agent_rows = [r for r in rows if r["kind"] == "agents"]
    for key in sorted({(r["shape"], r["layout"], r["sigma_mm"]) for r in agent_rows}):
        by = {r["config"]: r for r in agent_rows if (r["shape"], r["layout"], r["sigma_mm"]) == key}
        cells = [
            "–" if c not in by else f"{by[c]['reached']}/{by[c]['entered']}/{by[c]['lost']}"
            for c in configs
        ]
        applied = by.get("ours", {}).get("applied", "")
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]:g} | " + " | ".join(cells) + f" | {applied} |"
        )
    lines += [
        "",
        "## Force field against the dense clean reference (N, free points)",
        "",
        "| shape | σ (mm) | " + " | ".join(f"{c}: RMS / p99" for c in configs) + " |",
        "|---|---:|" + "---|" * len(configs),
    ]
    force = [r for r in rows if r["kind"] == "force"]
    for key in sorted({(r["shape"], r["sigma_mm"]) for r in force}):
        by = {r["config"]: r for r in force if (r["shape"], r["sigma_mm"]) == key}
        cells = [
            "–" if c not in by else f"{by[c]['rms_n']:.3f} / {by[c]['p99_n']:.3f}" for c in configs
        ]
        lines.append(f"| {key[0]} | {key[1]:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def accuracy_figure(report: AccuracyReport, path: str | Path) -> Path:
    """Success, obstacle entries, path ratio and force error against σ, per configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    totals = _agent_totals(report.rows)
    force = [r for r in report.rows if r["kind"] == "force"]
    fig, ax = plt.subplots(1, 4, figsize=(17, 4.2))
    for ci, config in enumerate(report.setting["configs"]):
        for shape, ls in zip(report.setting["shapes"], ("-", "--", ":")):
            keys = sorted(k for k in totals if k[0] == shape and k[2] == config)
            sig = [k[1] for k in keys]
            a = [totals[k] for k in keys]
            style = {"color": f"C{ci}", "linestyle": ls, "marker": "o"}
            success = [100 * t["reached"] / max(t["agents"], 1) for t in a]
            ax[0].plot(sig, success, label=f"{config}, {shape}", **style)
            ax[1].plot(sig, [t["entered"] for t in a], **style)
            ratio = [np.median(t["ratios"]) if t["ratios"] else np.nan for t in a]
            ax[2].plot(sig, ratio, **style)
            fr = sorted(
                (r for r in force if r["shape"] == shape and r["config"] == config),
                key=lambda r: r["sigma_mm"],
            )
            ax[3].plot([r["sigma_mm"] for r in fr], [r["rms_n"] for r in fr], **style)
    for a, label in zip(
        ax,
        (
            "agents reaching the target (%)",
            "agents entering an obstacle",
            "path length / graph geodesic (median)",
            "force field RMS error (N)",
        ),
    ):
        a.set_xlabel("depth noise σ (mm)")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p


def write_accuracy(report: AccuracyReport, folder: str | Path) -> list[Path]:
    """accuracy.md, accuracy.json and accuracy.png in ``folder``."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "accuracy.md"
    md.write_text(report.to_markdown() + "\n")
    js = out / "accuracy.json"
    js.write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    return [md, js, accuracy_figure(report, out / "accuracy.png")]


def quick_shapes() -> list[Shape]:
    """The short setting: the sphere alone, about 4,900 points in view, two layouts."""
    s = sphere_shape(samples=12_000)
    keep = ("wall_gap_8mm", "ball")
    return [
        Shape(
            s.name,
            s.vertices,
            s.faces,
            s.viewpoint,
            s.samples,
            {k: s.layouts[k] for k in keep},
            s.force,
        )
    ]
