"""The benchmark and the reference stack: results, accuracy and import hygiene (no timing)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from teleop_vf.experiments import reference
from teleop_vf.experiments.bench import (
    BenchReport,
    bench_regions,
    run_bench,
    sphere_direction_comparison,
    sphere_errors,
    sphere_points,
)
from teleop_vf.experiments.data import bunny_cloud
from teleop_vf.field.diffusion import PHASES
from teleop_vf.field.surface import build_surface

COLUMNS = (
    "points",
    "ours (s)",
    "reference (s)",
    "speed-up",
    "sphere max err ours",
    "sphere max err ref",
    "sphere RMS ours",
    "sphere RMS ref",
)


@pytest.fixture(scope="module")
def report() -> BenchReport:
    return run_bench(sizes=(2000,), repeats=1)


def test_report_has_positive_times_and_finite_errors(report: BenchReport) -> None:
    (row,) = report.rows
    assert row.points == 2000
    assert row.ours_s > 0 and row.reference_s > 0 and row.speedup > 0
    assert all(t >= 0 for t in row.ours_stages.values())
    assert all(t >= 0 for t in row.reference_stages.values())
    assert all(t >= 0 for t in row.surface_stages.values())
    assert np.isclose(sum(row.ours_stages.values()), row.ours_s)
    # Each field's own time, and the same time by solver phase and what is not solving.
    fields = {f"{name} field" for name in ("laplace", "heat", "guidance")}
    assert set(row.field_stages) == {*fields, *PHASES, "rest"}
    assert row.field_stages["rest"] >= 0  # the phases happen within the fields' own time
    assert all(row.field_stages[phase] >= 0 for phase in PHASES)
    assert "fields: numeric" in report.to_markdown()
    errors = [row.sphere_max_ours, row.sphere_max_ref, row.sphere_rms_ours, row.sphere_rms_ref]
    assert np.all(np.isfinite(errors)) and min(errors) > 0
    assert min(row.region_sizes) > 0


def test_markdown_has_the_columns_and_the_machine(report: BenchReport) -> None:
    text = report.to_markdown()
    header = next(line for line in text.splitlines() if line.startswith("| points"))
    cells = [c.strip() for c in header.strip("|").split("|")]
    assert cells[: len(COLUMNS)] == list(COLUMNS)
    assert "teleop-vf bench" in text and "cores" in text and "numpy" in text
    assert "our sparse factorization: CHOLMOD" in text or "SuperLU" in text
    assert "| laplacian |" in text and "| surface |" in text
    json.dumps(report.to_dict())  # plain data


def test_sphere_errors_of_both_operators_are_small_and_ours_no_worse() -> None:
    points = sphere_points(3000, seed=0)
    ours_max, ours_rms = sphere_errors(points, build_surface(points, normals=points).operator.L)
    ref_max, ref_rms = sphere_errors(points, reference.laplacian(points)[0])
    assert ours_max < 0.1 and ref_max < 0.1
    assert ours_max <= 1.5 * ref_max
    assert ours_rms <= 1.5 * ref_rms


def test_reference_fields_respect_the_maximum_principle() -> None:
    regions = bench_regions()
    spheres = [(np.asarray(s.center), s.radius) for _, s in regions]
    result = reference.run_pipeline(bunny_cloud(2000).points, spheres, (5.0, 20.0))
    f = result.fields
    tol = 1e-9
    assert f.laplace.min() >= 5 - tol and f.laplace.max() <= 20 + tol
    assert f.heat.min() >= 5 - tol and f.heat.max() <= 20 + tol
    for u in (f.obstacle, f.target):
        assert u.min() >= -tol and u.max() <= 1 + tol
    for g in f.gradients.values():
        assert np.isfinite(g).all()
    assert list(result.stages)[:4] == ["clean", "normals", "boundary", "laplacian"]


def test_missing_reference_package_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def absent(name: str) -> None:
        raise ImportError(f"No module named '{name}'")

    monkeypatch.setattr(reference.importlib, "import_module", absent)
    with pytest.raises(reference.ReferenceUnavailable, match=r"robust_laplacian.*reference"):
        reference.laplacian(sphere_points(100))


def test_bench_does_not_import_pydrake() -> None:
    code = (
        "import sys\n"
        "from teleop_vf.experiments.bench import run_bench\n"
        "run_bench(sizes=(500,), repeats=1).to_markdown()\n"
        "print('pydrake' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_report_has_the_direction_fields_beside_the_scalar_heat_field(report: BenchReport) -> None:
    (row,) = report.rows
    d = row.directions
    assert d is not None and d.points == row.points == d.sphere_points
    times = (d.scalar_heat_s, d.direction_heat_s, d.direction_laplace_s, d.smoothing_s)
    assert min(times) > 0 and d.connection_s > 0
    assert d.sphere_ours_s > 0 and d.sphere_reference_s > 0
    for median, p95 in (d.difference_deg, d.ours_exact_deg, d.reference_exact_deg):
        assert 0 <= median <= p95 < 180
    # On this coarse sphere both transports are still within a few degrees of the exact one.
    assert d.ours_exact_deg[0] < 2.0 and d.reference_exact_deg[0] < 3.0
    text = report.to_markdown()
    assert "## Direction fields (the vector heat method)" in text
    assert "| points | scalar heat (s) | direction, heat (s) | ratio |" in text
    assert "ours vs potpourri3d (°)" in text


def test_the_sphere_comparison_agrees_with_potpourri3d_on_a_fine_sphere() -> None:
    """On the 10,000-point Fibonacci sphere our heat field and potpourri3d's differ by a median
    of 0.06° (measured), and each is about 0.45° from the exact transport."""
    result = sphere_direction_comparison(10_000)
    assert result["difference_deg"][0] < 0.2
    assert result["ours_exact_deg"][0] < 1.0 and result["ours_exact_deg"][1] < 3.0


def test_report_has_the_flat_surface_checks(report: BenchReport) -> None:
    checks = report.flat_checks
    assert {c.surface for c in checks} == {
        "plane",
        "cylinder, along its axis",
        "cylinder, around it",
    }
    assert {(c.noise_h, c.method) for c in checks} == {
        (noise, method) for noise in (0.0, 0.5) for method in ("heat", "laplace")
    }
    for c in checks:
        assert 0 <= c.median_deg <= c.p95_deg < 180
        if c.surface == "plane" and c.noise_h == 0:
            assert c.p95_deg < 1e-6  # nothing turns on a plane
    assert "| surface | noise | diffusion | error (°) |" in report.to_markdown()
