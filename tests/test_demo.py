"""The README's main command: ``teleop-vf demo --quick`` runs end to end and writes its report."""

from __future__ import annotations

import json
import subprocess
import sys


def test_demo_quick_writes_the_report_and_meets_its_targets(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_vf", "demo", "--quick", "--no-meshcat", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    for name in ("report.md", "metrics.json", "figure1.png", "force.npz", "guidance.ply"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    field = metrics["exp2"]["field"]
    for sigma in ("sigma_0mm", "sigma_1mm", "sigma_2mm"):
        assert field["success_rate"][sigma] == 1.0, (sigma, field)
        assert field["obstacle_entries"][sigma] == 0, (sigma, field)
    e1 = metrics["exp1"]
    assert 5.0 <= e1["force_min_n"] <= e1["force_max_n"] <= 20.0
    assert "![Figure 1](figure1.png)" in (out / "report.md").read_text()
