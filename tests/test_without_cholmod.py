"""Without the optional ``cholmod`` extra (cvxopt, GPL-3.0) a user loses only speed: the
``field`` command, run as a user runs it in a process where cvxopt cannot be imported, factors
with SuperLU (the direction fields' complex systems too) and writes the same fields as with
CHOLMOD."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teleop_vf.experiments.data import bunny_scan_path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

#: Run the CLI with cvxopt unimportable, as where the extra is not installed.
WITHOUT_CVXOPT = (
    "import sys\n"
    "for name in ('cvxopt', 'cvxopt.cholmod', 'cvxopt.amd'):\n"
    "    sys.modules[name] = None\n"
    "from teleop_vf.field.diffusion import cholmod_available\n"
    "assert not cholmod_available()\n"
    "from teleop_vf.cli.main import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.mark.parametrize(
    "spec",
    ["field_force.yaml", "field_guidance.yaml", "field_direction.yaml", "field_orientation.yaml"],
)
def test_the_field_command_without_cvxopt_writes_the_same_fields(tmp_path, spec):
    from teleop_vf.field.diffusion import cholmod_available

    assert cholmod_available(), "the test environment installs the cholmod extra"
    args = [str(bunny_scan_path()), "--spec", str(CONFIGS / spec)]
    outputs = {}
    for name, command in (
        ("cholmod", [sys.executable, "-m", "teleop_vf", "field"]),
        ("superlu", [sys.executable, "-c", WITHOUT_CVXOPT, "field"]),
    ):
        out = tmp_path / f"{name}.npz"
        done = subprocess.run(
            [*command, *args, "--out", str(out)], capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr
        outputs[name] = np.load(out)
    fast, slow = outputs["cholmod"], outputs["superlu"]
    assert set(fast.files) == set(slow.files)
    for key in fast.files:
        a, b = fast[key], slow[key]
        if a.dtype.kind in "fc":
            scale = max(1.0, float(np.nanmax(np.abs(a))) if a.size else 1.0)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-8 * scale, err_msg=key)
        else:
            np.testing.assert_array_equal(a, b, err_msg=key)
