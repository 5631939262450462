"""``teleop-vf bench --whole-process``: both commands as processes on a small cloud (results,
not timing), and the refusal while numba's cache lacks kernels."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from teleop_vf.experiments.whole_process import run_whole_process


def test_both_processes_run_and_the_report_has_every_round(tmp_path):
    report = run_whole_process((2000,), rounds=1)
    assert [(r.points, r.round) for r in report.runs] == [(2000, 0), (2000, 1)]
    for r in report.runs:
        assert r.ours_s > r.ours_compute_s > 0 and r.reference_s > r.reference_compute_s > 0
        assert np.isfinite(r.ratio) and r.ratio > 0
    assert report.runs[0].ours_first and not report.runs[1].ours_first
    text = report.to_markdown()
    assert "0 (first run)" in text and "median of 1" in text
    assert "teleop-vf bench --whole-process --sizes 2000 --repeats 1" in text


def test_the_reference_script_writes_the_field_of_a_sphere_spec(tmp_path):
    from teleop_vf.experiments.bench import VALUES, bench_regions
    from teleop_vf.experiments.data import bunny_cloud

    cloud = tmp_path / "c.npz"
    np.savez(cloud, points=np.asarray(bunny_cloud(3000, seed=1).points))
    lines = ["regions:"]
    for (name, sphere), value in zip(bench_regions(), VALUES):
        center = [float(c) for c in sphere.center]
        lines.append(
            f"  - {{name: {name}, select: {{sphere: {{center: {center}, "
            f"radius: {float(sphere.radius)}}}}}, value: {value}}}"
        )
    spec = tmp_path / "s.yaml"
    spec.write_text("\n".join(lines) + "\n")
    out = tmp_path / "o.npz"
    run = subprocess.run(
        [sys.executable, "-m", "teleop_vf.experiments.reference_field", cloud, spec, out],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    assert "computed in" in run.stdout
    field = np.load(out)
    value = field["value"]
    assert np.isfinite(value).all()
    assert value.min() >= min(VALUES) - 1e-9 and value.max() <= max(VALUES) + 1e-9  # max. principle
    assert field["gradient"].shape == (len(value), 3)


def test_it_refuses_while_kernels_are_not_compiled(tmp_path):
    """With numba's cache in an empty folder every kernel is missing: one line, exit 2."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    run = subprocess.run(
        [sys.executable, "-m", "teleop_vf", "bench", "--whole-process", "--sizes", "2000"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=tmp_path,
    )
    assert run.returncode == 2, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "not compiled" in run.stderr and "./run setup" in run.stderr
