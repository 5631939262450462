"""Benchmark: our field pipeline against the authors' reference stack (:mod:`teleop_vf.experiments.reference`).

For each size the bunny is resampled once and both stacks run the whole pipeline on the same
cloud with the same two sphere regions (an obstacle on the bunny's face, a target on its tail):
cleaning → normals → boundaries → operator → Laplace and heat behaviour fields, obstacle and
target potentials → gradients. Runs are interleaved (ours, reference, ours, reference, …) in one
process so machine noise hits both, timed with ``time.perf_counter``; medians over the repeats.
One untimed warm-up run of both stacks comes first, so numba's JIT (or cache load) and the
imports of Open3D, robust_laplacian and pcdiff are not counted.

Accuracy: the steady Dirichlet problem on the unit sphere, u = 1 on the cap θ ≤ 30°, u = 0 for
θ ≥ 120°, whose exact solution is u = a + b·ln tan(θ/2), solved with each operator.

Direction fields: on the same bunny cloud, the scalar heat field and the direction fields (heat
and steady) of the same two regions, interleaved, each alone with its own solver cache; and on
the Fibonacci sphere of each size our direction field against potpourri3d's point-cloud vector
heat method (:func:`teleop_vf.experiments.reference.transport_tangent_vectors`), both carrying
+x from a polar cap, compared with each other and with the exact transport along the meridians.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy
import scipy.sparse as sp

from teleop_vf.experiments import reference
from teleop_vf.experiments.data import bunny_cloud, load_bunny_mesh
from teleop_vf.field.cleaning import clean
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.connection import connection, smoothed_normals
from teleop_vf.field.diffusion import SolverCache, cholmod_available, resolve_backend
from teleop_vf.field.query import FieldQuery
from teleop_vf.field.regions import Segmentation, SphereSelector, segment
from teleop_vf.field.scalar_fields import behaviour_field, guidance_field
from teleop_vf.field.surface import (
    Surface,
    build_surface,
)
from teleop_vf.field.vector_fields import direction_field
from teleop_vf.timing import Stopwatch

__all__ = [
    "BenchReport",
    "BenchRow",
    "DirectionRow",
    "FlatCheck",
    "Machine",
    "bench_regions",
    "fibonacci_sphere_points",
    "flat_checks",
    "load_average",
    "machine",
    "meridian_transport",
    "run_bench",
    "sphere_direction_comparison",
    "sphere_errors",
    "sphere_points",
]

Progress = Callable[[str], None] | None

#: Region radius as a fraction of the bunny's bounding-box diagonal.
REGION_RADIUS = 0.12
#: Behaviour values of the obstacle and target regions (e.g. contact forces in N).
VALUES = (5.0, 20.0)
#: Cap boundaries of the sphere test (polar angle from +z).
CAP_HOT, CAP_COLD = np.radians(30.0), np.radians(120.0)
#: Threads the three fields of a cloud are computed on: one per field, even on two cores (a
#: field waiting for the shared analysis or inside CHOLMOD holds no core and no GIL).
FIELD_THREADS = 3
#: Size of the untimed warm-up run (smaller if every benchmark size is smaller).
WARMUP_POINTS = 2000
#: Directions of the obstacle and target regions in the direction fields (cloud frame).
DIRECTIONS = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0))
#: The sphere comparison's cap around the north pole: geodesic radius in spacings.
CAP_SPACINGS = 5.0
#: Points beyond this polar angle (near the antipode, where the transport is singular) are left
#: out of the sphere comparison.
ANTIPODE_DEG = 170.0


# ----------------------------------------------------------------------------------------------
# Report


@dataclass(frozen=True)
class Machine:
    """Where the benchmark ran; ``load`` is the 1-minute load average before and after."""

    cores: int
    cpu: str
    python: str
    numpy: str
    scipy: str
    system: str
    load: tuple[float, float]
    solver: str = ""


@dataclass(frozen=True)
class BenchRow:
    """One cloud size: median totals (s), stage medians (s), sphere errors, region sizes, RSS."""

    points: int
    ours_s: float
    reference_s: float
    ours_stages: dict[str, float]
    surface_stages: dict[str, float]
    reference_stages: dict[str, float]
    sphere_max_ours: float
    sphere_max_ref: float
    sphere_rms_ours: float
    sphere_rms_ref: float
    region_sizes: tuple[int, int]
    rss_peak_mib: float
    rss_growth_mib: float
    query_single_us: float = float("nan")
    query_batch_us: float = float("nan")
    field_stages: dict[str, float] = field(default_factory=dict)
    directions: DirectionRow | None = None

    @property
    def speedup(self) -> float:
        """Reference time / our time."""
        return self.reference_s / self.ours_s


@dataclass(frozen=True)
class DirectionRow:
    """One size: median seconds of the scalar heat field and of the direction fields on the
    same bunny cloud, of two of the direction field's stages (the smoothed transport normals and
    the connection), and the sphere comparison with potpourri3d: seconds of each (surface or
    solver construction included), their angular difference and each one's error against the
    exact transport (median and 95th percentile, degrees)."""

    points: int
    scalar_heat_s: float
    direction_heat_s: float
    direction_laplace_s: float
    smoothing_s: float
    connection_s: float
    sphere_points: int
    sphere_ours_s: float
    sphere_reference_s: float
    difference_deg: tuple[float, float]
    ours_exact_deg: tuple[float, float]
    reference_exact_deg: tuple[float, float]

    @property
    def heat_ratio(self) -> float:
        """Direction heat field / scalar heat field."""
        return self.direction_heat_s / self.scalar_heat_s


@dataclass(frozen=True)
class FlatCheck:
    """A direction given in one region of a flat surface, where it is a parallel field: the
    angle (degrees, median and 95th percentile over the free points) between the field and that
    direction, in the cloud's own tangent planes."""

    surface: str
    noise_h: float  # σ of the noise along the normals, in spacings
    method: str
    points: int
    median_deg: float
    p95_deg: float


@dataclass(frozen=True)
class BenchReport:
    """Rows per size, the settings and the machine."""

    rows: tuple[BenchRow, ...]
    repeats: int
    seed: int
    machine: Machine
    command: str
    warmup_points: int
    flat_checks: tuple[FlatCheck, ...] = ()

    def to_dict(self) -> dict:
        """Plain data (JSON-ready)."""
        rows = [asdict(row) | {"speedup": row.speedup} for row in self.rows]
        return {
            "command": self.command,
            "repeats": self.repeats,
            "seed": self.seed,
            "warmup_points": self.warmup_points,
            "machine": asdict(self.machine),
            "rows": rows,
        }

    def to_markdown(self) -> str:
        """The report as Markdown: machine, command, main table, per-stage tables."""
        return "\n".join(
            [
                *_machine_lines(self),
                "",
                *_main_table(self.rows),
                "",
                "Our stages, median seconds. `fields` is the wall time of the three fields "
                f"(Laplace and heat behaviour fields, guidance), computed at once on {FIELD_THREADS} "
                "threads, gradients included; the `surface:` rows re-run `build_surface`'s steps "
                "separately after the timed runs, so their sum only approximates `surface`; the "
                "`fields:` rows are seconds summed over the threads: each field's own time, then "
                "their time by solver phase (reduced-system assembly, CHOLMOD's analysis — AMD "
                "ordering and symbolic factorization, once for the systems that share unknowns —, "
                "numeric factorization, solves) and the rest (boundaries, right-hand sides, "
                "logarithms, gradients, flow).",
                "",
                *_stage_table(self.rows, _ours_stage_rows),
                "",
                "Reference stages, median seconds:",
                "",
                *_stage_table(self.rows, lambda row: list(row.reference_stages.items())),
                "",
                *_direction_tables([r.directions for r in self.rows if r.directions is not None]),
                *_flat_table(self.flat_checks),
            ]
        )


def _machine_lines(report: BenchReport) -> list[str]:
    m = report.machine
    return [
        "## Benchmark: ours vs the reference stack (robust_laplacian, Open3D, pcdiff, scipy)",
        "",
        f"- command: `{report.command}`",
        f"- machine: {m.cores} cores, {m.cpu}; {m.system}",
        f"- Python {m.python}, numpy {m.numpy}, scipy {m.scipy}",
        f"- our sparse factorization: {m.solver}",
        f"- load average (1 min) before / after: {m.load[0]:.2f} / {m.load[1]:.2f}",
        f"- OpenMP wait policy (both stacks share the process): "
        f"{os.environ.get('OMP_WAIT_POLICY', 'the runtime default')}",
        f"- median of {report.repeats} interleaved runs per size (ours, reference, …), "
        f"`time.perf_counter`, bunny resampled with seed {report.seed}; one untimed warm-up run "
        f"of both stacks on {report.warmup_points:,} points first (numba JIT / cache load and the imports "
        "of Open3D, robust_laplacian, pcdiff are not counted)",
        "- speed-up = reference / ours; sphere errors: steady Dirichlet problem on the unit "
        "sphere (u = 1 for θ ≤ 30°, 0 for θ ≥ 120°, exact a + b·ln tan(θ/2)), over free points",
        "- reference: Open3D cleaning (non-finite, duplicates; the authors' DBSCAN step left out), "
        "normals and orientation (k = 20), PCL-style boundary (20 nearest), robust_laplacian "
        "defaults, pcdiff (k = 20), `spsolve` / `splu` (COLAMD), heat t = h² with the authors' h "
        "(mean distance to the 2 nearest)",
    ]


def _main_table(rows: Sequence[BenchRow]) -> list[str]:
    lines = [
        "| points | ours (s) | reference (s) | speed-up | sphere max err ours | sphere max err ref "
        "| sphere RMS ours | sphere RMS ref | regions (obstacle / target) | peak RSS (MiB) "
        "| RSS growth (MiB) | query, one (µs) | query, batch (µs/point) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.points:,} | {r.ours_s:.3f} | {r.reference_s:.3f} | {r.speedup:.1f}× "
            f"| {r.sphere_max_ours:.4f} | {r.sphere_max_ref:.4f} | {r.sphere_rms_ours:.4f} "
            f"| {r.sphere_rms_ref:.4f} | {r.region_sizes[0]:,} / {r.region_sizes[1]:,} "
            f"| {r.rss_peak_mib:.0f} | {r.rss_growth_mib:.0f} | {r.query_single_us:.1f} "
            f"| {r.query_batch_us:.2f} |"
        )
    return lines


def _direction_tables(rows: Sequence[DirectionRow]) -> list[str]:
    if not rows:
        return []
    lines = [
        "## Direction fields (the vector heat method)",
        "",
        "On the same bunny cloud and regions (directions +z on the obstacle, +y on the target), "
        "median seconds, each field alone with a fresh solver cache, interleaved: the scalar "
        "heat field, the direction field by one heat step and by the steady problem. "
        "`smoothing` (the heat-smoothed transport normals) and `connection` (the transport "
        "phases) are parts of the direction field's time.",
        "",
        "| points | scalar heat (s) | direction, heat (s) | ratio | direction, laplace (s) "
        "| ratio | smoothing (s) | connection (s) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for d in rows:
        lines.append(
            f"| {d.points:,} | {d.scalar_heat_s:.3f} | {d.direction_heat_s:.3f} "
            f"| {d.heat_ratio:.2f}× | {d.direction_laplace_s:.3f} "
            f"| {d.direction_laplace_s / d.scalar_heat_s:.2f}× | {d.smoothing_s:.3f} "
            f"| {d.connection_s:.3f} |"
        )
    lines += [
        "",
        f"Sphere: the Fibonacci sphere of the same size, +x carried from the polar cap of radius "
        f"{CAP_SPACINGS:g} h by our heat field and by potpourri3d's "
        "`PointCloudHeatSolver.transport_tangent_vectors` (its own normals, frames and "
        "Laplacian) with the same data; angles in our tangent planes over the points with "
        f"θ < {ANTIPODE_DEG:g}° outside the cap, median / 95th percentile; seconds of one run "
        "each, building the surface or the solver included.",
        "",
        "| points | ours (s) | potpourri3d (s) | ours vs potpourri3d (°) | ours vs exact (°) "
        "| potpourri3d vs exact (°) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for d in rows:
        lines.append(
            f"| {d.sphere_points:,} | {d.sphere_ours_s:.3f} | {d.sphere_reference_s:.3f} "
            f"| {d.difference_deg[0]:.3f} / {d.difference_deg[1]:.3f} "
            f"| {d.ours_exact_deg[0]:.3f} / {d.ours_exact_deg[1]:.3f} "
            f"| {d.reference_exact_deg[0]:.3f} / {d.reference_exact_deg[1]:.3f} |"
        )
    return [*lines, ""]


def _flat_table(checks: Sequence[FlatCheck]) -> list[str]:
    if not checks:
        return []
    lines = [
        f"Flat surfaces ({checks[0].points:,} uniform random points): a direction given in a "
        f"disc of radius {CAP_SPACINGS:g} h is a parallel field there, reproduced everywhere "
        "else; angles to it in the cloud's tangent planes over the free points, median / 95th "
        "percentile, clean and with noise of σ = 0.5 h along the normals.",
        "",
        "| surface | noise | diffusion | error (°) |",
        "|---|---:|---|---:|",
    ]
    for c in checks:
        noise = "0" if c.noise_h == 0 else f"{c.noise_h:g} h"
        lines.append(
            f"| {c.surface} | {noise} | {c.method} | {c.median_deg:.3f} / {c.p95_deg:.3f} |"
        )
    return [*lines, ""]


def _ours_stage_rows(row: BenchRow) -> list[tuple[str, float]]:
    items = list(row.ours_stages.items())
    at = next(i for i, (name, _) in enumerate(items) if name == "surface") + 1
    parts = [(f"  surface: {name}", t) for name, t in row.surface_stages.items()]
    solves = [(f"  fields: {name}", t) for name, t in row.field_stages.items()]
    return items[:at] + parts + items[at:] + solves


def _stage_table(
    rows: Sequence[BenchRow], stages: Callable[[BenchRow], list[tuple[str, float]]]
) -> list[str]:
    names = [name for name, _ in stages(rows[0])]
    lines = [
        "| stage | " + " | ".join(f"{r.points:,}" for r in rows) + " |",
        "|---|" + "---:|" * len(rows),
    ]
    values = [dict(stages(r)) for r in rows]
    for name in names:
        cells = " | ".join(f"{v[name]:.3f}" for v in values)
        lines.append(f"| {name.replace('  ', '&nbsp;&nbsp;')} | {cells} |")
    return lines


# ----------------------------------------------------------------------------------------------
# Machine and memory


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as stream:
            for line in stream:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def load_average() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def _solver() -> str:
    """Which backend our fields' factorizations use (see :mod:`teleop_vf.field.diffusion`)."""
    if resolve_backend() != "superlu" and cholmod_available():
        version = importlib.metadata.version("cvxopt")
        return f"CHOLMOD supernodal Cholesky (bundled with cvxopt {version}, through ctypes)"
    return f"SuperLU (scipy {scipy.__version__})"


def machine(load_before: float) -> Machine:
    """This machine, with the load average ``load_before`` a run began with and the present."""
    return Machine(
        cores=_cores(),
        cpu=_cpu_model(),
        python=platform.python_version(),
        numpy=np.__version__,
        scipy=scipy.__version__,
        system=f"{platform.system()} {platform.release()}",
        load=(load_before, load_average()),
        solver=_solver(),
    )


def _peak_rss_mib() -> float:
    """The process's peak resident set so far (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


# ----------------------------------------------------------------------------------------------
# The two pipelines


def bench_regions() -> list[tuple[str, SphereSelector]]:
    """Obstacle around the bunny's foremost point (face, min x), target around its hindmost
    (tail, max x), radius 12 % of the bounding-box diagonal: disjoint, the same at every size."""
    vertices, _ = load_bunny_mesh()
    radius = REGION_RADIUS * float(np.linalg.norm(np.ptp(vertices, axis=0)))
    face = vertices[np.argmin(vertices[:, 0])]
    tail = vertices[np.argmax(vertices[:, 0])]
    if np.linalg.norm(face - tail) <= 2.0 * radius:
        raise RuntimeError("benchmark regions overlap: choose other centres")
    return [
        ("obstacle", SphereSelector(tuple(face), radius)),
        ("target", SphereSelector(tuple(tail), radius)),
    ]


def _run_ours(
    cloud: PointCloud,
    regions: Sequence[tuple[str, SphereSelector]],
    fields: dict[str, float] | None = None,
) -> dict:
    """Our whole pipeline; seconds per stage. The three fields of the cloud are computed at once
    on :data:`FIELD_THREADS` threads (CHOLMOD releases the GIL), as a station computes the
    fields of a new cloud. ``fields`` receives, summed over the threads, each field's own time
    and their time by solver phase (:data:`teleop_vf.field.diffusion.PHASES`) and the rest."""
    watch = Stopwatch()
    cleaned, _ = clean(cloud)
    watch.lap("clean")
    surface = build_surface(cleaned.points)
    watch.lap("surface")
    seg = segment(cleaned, regions)
    cache = SolverCache()
    watch.lap("segment")
    jobs = {
        "laplace": lambda: behaviour_field(surface, seg, VALUES, method="laplace", cache=cache),
        "heat": lambda: behaviour_field(surface, seg, VALUES, method="heat", cache=cache),
        "guidance": lambda: guidance_field(surface, seg, ["obstacle", "target"], cache=cache),
    }
    own: dict[str, float] = {}

    def timed(name: str, job: Callable[[], object]) -> None:
        start = time.perf_counter()
        job()
        own[name] = time.perf_counter() - start

    with ThreadPoolExecutor(FIELD_THREADS) as pool:
        for future in [pool.submit(timed, name, job) for name, job in jobs.items()]:
            future.result()
    watch.lap("fields")
    if fields is not None:
        fields.update({f"{name} field": t for name, t in own.items()})
        fields.update(cache.timings)
        fields["rest"] = sum(own.values()) - sum(cache.timings.values())
    return watch.stages


def _surface_breakdown(points: np.ndarray) -> dict[str, float]:
    """The steps of :func:`teleop_vf.field.surface.build_surface`, timed by the function itself."""
    timings: dict[str, float] = {}
    build_surface(points, timings=timings)
    return timings


def _spheres(regions: Sequence[tuple[str, SphereSelector]]) -> list[tuple[np.ndarray, float]]:
    return [(np.asarray(s.center), s.radius) for _, s in regions]


def _run_reference(cloud: PointCloud, regions: Sequence[tuple[str, SphereSelector]]) -> dict:
    """The reference pipeline; seconds per stage."""
    return reference.run_pipeline(cloud.points, _spheres(regions), VALUES).stages


# ----------------------------------------------------------------------------------------------
# Sphere accuracy


def sphere_points(n: int, seed: int = 0) -> np.ndarray:
    """``n`` uniform random points on the unit sphere."""
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def sphere_errors(points: np.ndarray, L: sp.spmatrix) -> tuple[float, float]:
    """Max and RMS error over the free points of the cap problem solved with stiffness ``L``."""
    theta = np.arccos(np.clip(points[:, 2], -1.0, 1.0))
    fixed = (theta <= CAP_HOT) | (theta >= CAP_COLD)
    g = np.where(theta <= CAP_HOT, 1.0, 0.0)
    ends = np.log(np.tan(0.5 * np.array([CAP_HOT, CAP_COLD])))
    b = 1.0 / (ends[0] - ends[1])
    exact = b * (np.log(np.tan(0.5 * theta)) - ends[1])
    error = (reference.dirichlet_solve(L, fixed, g) - exact)[~fixed]
    return float(np.abs(error).max()), float(np.sqrt(np.mean(error**2)))


def _sphere_test(n: int, seed: int) -> tuple[float, float, float, float]:
    """(max ours, max ref, RMS ours, RMS ref) on an n-point sphere."""
    points = sphere_points(n, seed)
    ours = sphere_errors(points, build_surface(points, normals=points).operator.L)
    ref = sphere_errors(points, reference.laplacian(points)[0])
    return ours[0], ref[0], ours[1], ref[1]


# ----------------------------------------------------------------------------------------------
# Direction fields


def fibonacci_sphere_points(n: int) -> np.ndarray:
    """``n`` points on the unit sphere along the Fibonacci (golden-angle) spiral."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def meridian_transport(points: np.ndarray) -> np.ndarray:
    """The unit field on the sphere that +x at the north pole becomes when carried along the
    meridians: cos φ e_θ − sin φ e_φ (singular at the south pole)."""
    p = points / np.linalg.norm(points, axis=1, keepdims=True)
    theta = np.arccos(np.clip(p[:, 2], -1.0, 1.0))
    phi = np.arctan2(p[:, 1], p[:, 0])
    e_theta = np.column_stack(
        [np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)]
    )
    e_phi = np.column_stack([-np.sin(phi), np.cos(phi), np.zeros(len(p))])
    return np.cos(phi)[:, None] * e_theta - np.sin(phi)[:, None] * e_phi


def _angles_deg(a: np.ndarray, b: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Angles between the rows of a and b projected onto the planes of ``normals``."""
    a = a - np.einsum("nc,nc->n", a, normals)[:, None] * normals
    b = b - np.einsum("nc,nc->n", b, normals)[:, None] * normals
    c = np.einsum("nc,nc->n", a, b)
    c = c / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _spread(angles: np.ndarray) -> tuple[float, float]:
    return float(np.median(angles)), float(np.percentile(angles, 95))


def sphere_direction_comparison(n: int) -> dict[str, object]:
    """Our heat direction field and potpourri3d's transport of +x from a polar cap of the
    ``n``-point Fibonacci sphere: seconds of each and the angles (median, p95) between them
    and to the exact meridian transport (see :func:`meridian_transport`)."""
    points = fibonacci_sphere_points(n)
    start = time.perf_counter()
    surface = build_surface(points)
    theta = np.arccos(np.clip(surface.points[:, 2], -1.0, 1.0))
    cap = theta < CAP_SPACINGS * np.sqrt(4.0 * np.pi / n)
    ours = direction_field(
        surface, Segmentation(cap.astype(np.int64), ("cap",)), [(1.0, 0.0, 0.0)]
    ).direction
    ours_s = time.perf_counter() - start
    source = np.flatnonzero(cap)
    normals = surface.normals
    data = np.tile([1.0, 0.0, 0.0], (len(source), 1))
    data -= np.einsum("nc,nc->n", data, normals[source])[:, None] * normals[source]
    start = time.perf_counter()
    theirs = reference.transport_tangent_vectors(surface.points, source, data)
    reference_s = time.perf_counter() - start
    away = ~cap & (np.degrees(theta) < ANTIPODE_DEG)
    exact = meridian_transport(surface.points)
    return {
        "sphere_points": n,
        "sphere_ours_s": ours_s,
        "sphere_reference_s": reference_s,
        "difference_deg": _spread(_angles_deg(ours[away], theirs[away], normals[away])),
        "ours_exact_deg": _spread(_angles_deg(ours[away], exact[away], normals[away])),
        "reference_exact_deg": _spread(_angles_deg(theirs[away], exact[away], normals[away])),
    }


def _flat_cases(n: int, seed: int) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, tuple]]:
    """(name, points, exact normals, exact field, the region's direction) of a unit plane square
    and of an open cylinder of radius 1 and height 2π with the direction along its axis and
    around it; the region is the first ``n`` points' geodesic disc (see :func:`flat_checks`)."""
    rng = np.random.default_rng(seed)
    plane = np.column_stack([rng.uniform(0.0, 1.0, (n, 2)), np.zeros(n)])
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    diagonal = np.tile([1.0, 1.0, 0.0], (n, 1)) / np.sqrt(2.0)
    theta = rng.uniform(0.0, 2.0 * np.pi, n)
    radial = np.column_stack([np.cos(theta), np.sin(theta), np.zeros(n)])
    tube = radial + np.column_stack([np.zeros((n, 2)), rng.uniform(0.0, 2.0 * np.pi, n)])
    around = np.column_stack([-np.sin(theta), np.cos(theta), np.zeros(n)])
    return [
        ("plane", plane, up, diagonal, (1.0, 1.0, 0.3)),
        ("cylinder, along its axis", tube, radial, up, (0.0, 0.0, 1.0)),
        ("cylinder, around it", tube, radial, around, (0.0, 1.0, 0.0)),
    ]


def flat_checks(n: int = 10_000, seed: int = 0) -> list[FlatCheck]:
    """The direction fields on flat surfaces (:class:`FlatCheck`): a unit plane square with the
    region around (0.15, 0.15) and the direction (1, 1, 0.3), and a cylinder with the region
    around θ = 0 at mid-height; ``n`` points, clean and moved along their normals by
    N(0, (0.5 h)²); each by one heat step and by the steady problem."""
    rows = []
    for name, points, normals, exact, given in _flat_cases(n, seed):
        h = np.sqrt((1.0 if name == "plane" else 4.0 * np.pi**2) / n)
        if name == "plane":
            distance = np.linalg.norm(points[:, :2] - 0.15, axis=1)
        else:
            theta = np.arctan2(points[:, 1], points[:, 0])
            distance = np.hypot(theta, points[:, 2] - np.pi)
        region = (distance < CAP_SPACINGS * h).astype(np.int64)
        free = region == 0
        for noise in (0.0, 0.5):
            shift = np.random.default_rng(seed + 1).normal(scale=noise * h, size=n)
            surface = build_surface(points + shift[:, None] * normals)
            for method in ("heat", "laplace"):
                f = direction_field(
                    surface, Segmentation(region, ("source",)), [given], method=method
                )
                error = _angles_deg(f.direction[free], exact[free], surface.normals[free])
                rows.append(FlatCheck(name, noise, method, n, *_spread(error)))
    return rows


def _direction_runs(surface: Surface, seg: Segmentation) -> dict[str, float]:
    """One interleaved round: the scalar heat field, then the direction fields, each alone."""
    times: dict[str, float] = {}
    jobs = {
        "scalar_heat_s": lambda: behaviour_field(
            surface, seg, VALUES, method="heat", cache=SolverCache()
        ),
        "direction_heat_s": lambda: direction_field(
            surface, seg, DIRECTIONS, method="heat", cache=SolverCache()
        ),
        "direction_laplace_s": lambda: direction_field(
            surface, seg, DIRECTIONS, method="laplace", cache=SolverCache()
        ),
    }
    for name, job in jobs.items():
        start = time.perf_counter()
        job()
        times[name] = time.perf_counter() - start
    start = time.perf_counter()
    normals = smoothed_normals(surface, cache=SolverCache())
    times["smoothing_s"] = time.perf_counter() - start
    start = time.perf_counter()
    connection(surface, normals)
    times["connection_s"] = time.perf_counter() - start
    return times


def _bench_directions(
    cloud: PointCloud,
    regions: Sequence[tuple[str, SphereSelector]],
    repeats: int,
    progress: Progress,
) -> DirectionRow:
    n = len(cloud)
    cleaned, _ = clean(cloud)
    surface = build_surface(cleaned.points)
    seg = segment(cleaned, regions)
    runs = [_direction_runs(surface, seg) for _ in range(repeats)]
    times = _median_stages(runs)
    _say(
        progress,
        f"n={n:,}: direction field {times['direction_heat_s']:.3f} s (heat), "
        f"{times['direction_laplace_s']:.3f} s (laplace); scalar heat "
        f"{times['scalar_heat_s']:.3f} s; sphere against potpourri3d",
    )
    sphere = sphere_direction_comparison(n)
    return DirectionRow(points=n, **times, **sphere)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# Driver


def _median_stages(runs: Sequence[dict[str, float]]) -> dict[str, float]:
    return {name: statistics.median(run[name] for run in runs) for name in runs[0]}


def _say(progress: Progress, message: str) -> None:
    if progress is not None:
        progress(message)


def _bench_size(
    n: int,
    repeats: int,
    seed: int,
    regions: Sequence[tuple[str, SphereSelector]],
    progress: Progress,
) -> BenchRow:
    rss_before = _peak_rss_mib()
    cloud = bunny_cloud(n, seed=seed)
    seg = segment(cloud, regions)  # raises if a region is empty at this size
    sizes = (int(seg.mask(1).sum()), int(seg.mask(2).sum()))
    ours, ref, parts, solves = [], [], [], []
    for r in range(repeats):
        solves.append({})
        ours.append(_run_ours(cloud, regions, solves[-1]))
        ref.append(_run_reference(cloud, regions))
        _say(
            progress,
            f"n={n:,} run {r + 1}/{repeats}: ours {sum(ours[-1].values()):.3f} s, "
            f"reference {sum(ref[-1].values()):.3f} s",
        )
    for _ in range(repeats):
        parts.append(_surface_breakdown(clean(cloud)[0].points))
    single_us, batch_us = _query_timing(cloud, regions, seed)
    _say(progress, f"n={n:,}: query {single_us:.1f} µs one, {batch_us:.2f} µs/point in a batch")
    _say(progress, f"n={n:,}: surface breakdown done; sphere test")
    sphere = _sphere_test(n, seed)
    _say(progress, f"n={n:,}: sphere max error ours {sphere[0]:.4f}, reference {sphere[1]:.4f}")
    rss_after = _peak_rss_mib()  # before the direction fields: the columns of the main table
    directions = _bench_directions(cloud, regions, repeats, progress)
    return BenchRow(
        points=n,
        ours_s=statistics.median(sum(run.values()) for run in ours),
        reference_s=statistics.median(sum(run.values()) for run in ref),
        ours_stages=_median_stages(ours),
        surface_stages=_median_stages(parts),
        reference_stages=_median_stages(ref),
        sphere_max_ours=sphere[0],
        sphere_max_ref=sphere[1],
        sphere_rms_ours=sphere[2],
        sphere_rms_ref=sphere[3],
        region_sizes=sizes,
        rss_peak_mib=rss_after,
        rss_growth_mib=rss_after - rss_before,
        query_single_us=single_us,
        query_batch_us=batch_us,
        field_stages=_median_stages(solves),
        directions=directions,
    )


def _query_timing(
    cloud: PointCloud, regions: Sequence[tuple[str, SphereSelector]], seed: int
) -> tuple[float, float]:
    """Median µs of one :meth:`FieldQuery.at` call (a controller's per-step lookup) and µs per
    point of one :meth:`FieldQuery.many` call, at points up to half a spacing off the surface."""
    cleaned, _ = clean(cloud)
    surface = build_surface(cleaned.points)
    seg = segment(cleaned, regions)
    g = guidance_field(surface, seg, ["obstacle", "target"])
    q = FieldQuery(
        surface.points,
        surface.normals,
        seg.region,
        g.target_potential,
        g.gradient,
        surface.spacing,
        g.flow,
    )
    rng = np.random.default_rng(seed)
    xs = surface.points[rng.integers(0, len(surface.points), 20_000)]
    xs = xs + rng.normal(scale=0.5 * surface.spacing, size=xs.shape)
    q.at(xs[0])  # compile / warm the grid path
    times = []
    for chunk in np.array_split(xs, 20):
        t0 = time.perf_counter()
        for x in chunk:
            q.at(x)
        times.append((time.perf_counter() - t0) / len(chunk))
    t0 = time.perf_counter()
    q.many(np.repeat(xs, 5, axis=0))
    batch = (time.perf_counter() - t0) / (5 * len(xs))
    return statistics.median(times) * 1e6, batch * 1e6


def _warm_up(n: int, regions: Sequence[tuple[str, SphereSelector]], seed: int) -> None:
    """One untimed run of everything, so JIT compilation and imports are not measured."""
    cloud = bunny_cloud(n, seed=seed)
    _run_ours(cloud, regions)
    _run_reference(cloud, regions)
    _surface_breakdown(clean(cloud)[0].points)
    _sphere_test(n, seed)
    _bench_directions(cloud, regions, 1, None)


def _default_command(sizes: Sequence[int], repeats: int, seed: int) -> str:
    """The CLI call for these settings (``--seed`` only when not the default 0)."""
    command = f"teleop-vf bench --sizes {' '.join(str(n) for n in sizes)} --repeats {repeats}"
    return command if seed == 0 else f"{command} --seed {seed}"


def run_bench(
    sizes: Sequence[int] = (10_000, 30_000, 100_000),
    repeats: int = 3,
    seed: int = 0,
    *,
    progress: Progress = None,
    command: str | None = None,
) -> BenchReport:
    """Time both stacks on the resampled bunny at each size and run the sphere test.

    ``progress`` receives one line per run and stage group; ``command`` is the command line to
    print in the report (default: the canonical ``teleop-vf bench`` call for these settings).
    Raises :class:`teleop_vf.experiments.reference.ReferenceUnavailable` if the reference stack is not installed.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    if not sizes or min(sizes) < 100:
        raise ValueError(f"sizes must be at least 100 points, got {list(sizes)}")
    # Both stacks run in this process and share its OpenMP runtime (our parallel kernels, Open3D
    # in the reference): waiting OpenMP threads sleep instead of spinning on the cores the other
    # stack needs next (docs/performance.md). Read when the runtime starts, before the first
    # parallel loop; an explicit setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    load_before = load_average()
    regions = bench_regions()
    warmup = min(WARMUP_POINTS, min(sizes))
    _say(progress, f"warm-up on {warmup:,} points (not timed)")
    _warm_up(warmup, regions, seed)
    rows = tuple(_bench_size(int(n), repeats, seed, regions, progress) for n in sizes)
    flat = min(sizes)
    _say(progress, f"direction fields on flat surfaces, {flat:,} points")
    checks = tuple(flat_checks(flat, seed))
    return BenchReport(
        rows=rows,
        repeats=repeats,
        seed=seed,
        machine=machine(load_before),
        command=command or _default_command(sizes, repeats, seed),
        warmup_points=warmup,
        flat_checks=checks,
    )
