"""The README's main command: ``teleop-vf demo --quick`` runs end to end and writes its report."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from teleop_vf.experiments.report import metric

#: The keys the demo's metrics.json promises (issue: the paper's experiments, reproducible).
KEYS = [
    "exp1.force_rms_error_n",
    "exp1.force_range_n",
    "exp1.contact_fraction",
    "exp1.speed_rms_error_mps",
    "exp2.robot.success_rate",
    "exp2.robot.obstacle_entries",
    "exp2.robot.contact_fraction",
    "exp2.robot.median_time_to_target_s",
    *(
        f"exp2.field.{m}.sigma_{s}mm"
        for m in ("success_rate", "obstacle_entries")
        for s in (0, 1, 2)
    ),
    *(
        f"baseline.exp2.field.{m}.sigma_{s}mm"
        for m in ("success_rate", "obstacle_entries")
        for s in (0, 1, 2)
    ),
    "baseline.exp1.force_max_difference_n",
    "exp3.stroke.stroke_rms_error_deg",
    "exp3.stroke.force_rms_error_n",
    "exp3.orientation.tool_axis_rms_error_deg",
    "exp3.orientation.force_rms_error_n",
    "realtime_factor",
]


# The operator's jobs run on the station's clock, so a station below real time (a loaded
# machine) takes longer in wall time: the suite's 300 s per test is below the run's own bound.
@pytest.mark.timeout(660)
def test_demo_quick_writes_the_report_and_meets_its_targets(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_vf", "demo", "--quick", "--no-meshcat", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in (
        "report.md",
        "metrics.json",
        "figure1.png",
        "baseline.png",
        "robot_paths.png",
        "exp1_force/force.png",
        "exp1_speed/speed.png",
        "experiment3.png",
        "force.npz",
        "guidance.ply",
    ):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    for key in KEYS:
        assert isinstance(metric(m, key), (int, float)), key
    assert m["targets_met"] is True
    assert metric(m, "exp1.force_rms_error_n") <= 0.1 * metric(m, "exp1.force_range_n")
    robot = m["exp2"]["robot"]
    assert robot["starts"] >= 2 and robot["crossing_starts"] >= 1
    assert len(robot["runs"]) == 2 * robot["starts"]
    assert {r["alpha"] for r in robot["runs"]} == {1.0, 0.5}
    assert all(r["reached"] and r["obstacle_entries"] == 0 for r in robot["runs"])
    # The baseline is not ours: straight lines in R³ cross the obstacle.
    assert sum(m["baseline"]["exp2"]["field"]["obstacle_entries"].values()) > 0
    assert m["link"]["accepted"] > 100 and m["link"]["endpoint"].startswith("tcp/127.0.0.1:")
    report = (out / "report.md").read_text()
    # Experiment 3: the stroke corrects the operator's weave, the tool tilts as the field says.
    e3 = m["exp3"]
    assert e3["stroke"]["stroke_rms_error_deg"] < e3["stroke"]["operator_rms_error_deg"]
    assert e3["orientation"]["tilt_max_deg"] > 10.0
    figures = ("figure1.png", "baseline.png", "robot_paths.png", "exp1_force/force.png")
    for figure in (*figures, "experiment3.png"):
        assert f"]({figure})" in report, figure
    assert "missed" not in report
    assert "exp2.robot.success_rate" in proc.stdout and f"report: {out}" in proc.stdout


def test_demo_rejects_an_output_that_is_a_file(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_vf", "demo", "--out", str(target)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"error: --out {target}: not a folder"]
