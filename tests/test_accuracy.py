"""``teleop-vf bench --accuracy`` in its short setting, run as a user runs it: the sphere's camera
view at σ = 0 and 2 mm, a narrow passage and a ball, 20 agents, ours and the reference stack.
The full setting is a benchmark (docs/accuracy.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teleop_vf.experiments.accuracy import CONFIGS, camera_view, sphere_shape
from teleop_vf.experiments.agents import follow_flow

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("accuracy") / "report"
    run = subprocess.run(
        [sys.executable, "-m", "teleop_vf", "bench", "--accuracy", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    return run, out


def test_the_short_setting_writes_the_report_table_and_figure(quick):
    run, out = quick
    assert run.returncode == 0, run.stderr
    assert (out / "accuracy.png").stat().st_size > 10_000
    text = (out / "accuracy.md").read_text()
    assert "| sphere | 2 |" in text and "Force field" in text and "Machine:" in text
    assert text.strip() in run.stdout
    data = json.loads((out / "accuracy.json").read_text())
    configs = data["setting"]["configs"]
    assert configs[:2] == ["ours", "ours, raw"]
    kinds = {(r["kind"], r["config"], r["sigma_mm"]) for r in data["rows"]}
    for c in configs:
        for s in (0.0, 2.0):
            assert ("agents", c, s) in kinds and ("force", c, s) in kinds


def test_ours_leads_every_agent_to_the_target_and_none_into_an_obstacle(quick):
    run, out = quick
    assert run.returncode == 0, run.stderr
    rows = json.loads((out / "accuracy.json").read_text())["rows"]
    ours = [r for r in rows if r["kind"] == "agents" and r["config"] == "ours"]
    assert ours and all(r["entered"] == 0 for r in ours), ours
    assert sum(r["reached"] for r in ours) >= 0.95 * sum(r["agents"] for r in ours), ours
    noisy = [r for r in ours if r["sigma_mm"] == 2.0]
    assert all(r["applied"].startswith("mls") for r in noisy), noisy
    for r in ours:
        if r["path_ratio_median"] is not None:
            assert 0.8 < r["path_ratio_median"] < 1.5, r
    force = {(r["config"], r["sigma_mm"]): r for r in rows if r["kind"] == "force"}
    # The denoised force field is no worse than the raw one under noise.
    assert force[("ours", 2.0)]["rms_n"] <= force[("ours, raw", 2.0)]["rms_n"] * 1.05


def test_accuracy_options_are_checked():
    for args in (["--accuracy", "--sizes", "1000"], ["--quick"]):
        run = subprocess.run(
            [sys.executable, "-m", "teleop_vf", "bench", *args],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )
        assert run.returncode == 2, run.stderr
        assert len(run.stderr.splitlines()) == 1 and "Traceback" not in run.stderr


def test_an_agent_follows_a_uniform_flow_along_the_surface():
    """On the sphere's view, a flow due north: agents move north by h per step, stay on the
    surface, and reach a cap around the north pole of the view."""
    shape = sphere_shape(samples=12_000)
    v = camera_view(shape.vertices, shape.faces, shape.viewpoint, shape.samples)
    p = v.clean
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    north = np.array([0.0, 0.0, 1.0]) - n[:, 2:3] * n
    flow = north / np.linalg.norm(north, axis=1, keepdims=True)
    target = n[:, 2] > 0.8
    obstacle = np.zeros(len(p), bool)
    starts = p[(np.abs(n[:, 2]) < 0.1) & (n[:, 0] > 0.9)][:10]
    w = follow_flow(p, n, flow, obstacle, target, starts, step=0.002, max_steps=200)
    assert w.reached.all() and not w.entered.any()
    # Along a meridian from the start's latitude to asin(0.8), within a step.
    arc = 0.08 * (np.arcsin(0.8) - np.arcsin(starts[:, 2] / 0.08))
    np.testing.assert_allclose(w.length, arc, rtol=0.05, atol=0.002)
    assert set(CONFIGS) >= {"ours", "authors"}
