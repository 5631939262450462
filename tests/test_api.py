"""The Python API: ``import teleop_vf as tvf`` and the fields in a few calls, as the package's
docstring and ``examples/`` show them."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import teleop_vf as tvf
from teleop_vf.experiments.data import bunny_cloud

ROOT = Path(__file__).resolve().parents[1]


def test_every_public_name_resolves_and_is_documented():
    for name in tvf.__all__:
        value = getattr(tvf, name)
        if name != "__version__":
            assert (value.__doc__ or "").strip(), f"tvf.{name} has no docstring"
    assert set(tvf.__all__) <= set(dir(tvf))
    with pytest.raises(AttributeError):
        _ = tvf.no_such_name


def test_importing_the_package_imports_no_numerics_and_no_drake():
    code = (
        "import sys, teleop_vf\n"
        "heavy = [m for m in ('numpy', 'scipy', 'numba', 'pydrake', 'zenoh') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == ""


def test_every_error_of_the_package_derives_from_one_base():
    for name in ("CloudError", "SpecError", "RegionError", "FieldError", "DiffusionError"):
        error = getattr(tvf, name)
        assert issubclass(error, tvf.TeleopVFError) and issubclass(error, ValueError)
    with pytest.raises(tvf.TeleopVFError, match="field"):
        tvf.compute_field(np.zeros((10, 3)), {"field": "no_such_kind", "regions": []})


@pytest.fixture(scope="module")
def bunny():
    return bunny_cloud(8000, seed=2)


def test_a_field_from_points_and_a_mapping_is_an_immutable_value(bunny):
    spec = {
        "field": "laplace",
        "regions": [
            {"name": "soft", "select": {"sphere": {"center": [-0.02, 0.1, 0.04], "radius": 0.02}}, "value": 5.0},
            {"name": "firm", "select": {"sphere": {"center": [0.04, 0.1, 0.03], "radius": 0.02}}, "value": 20.0},
        ],
    }  # fmt: skip
    result = tvf.compute_field(bunny.points, spec)
    assert isinstance(result, tvf.FieldResult) and result.spec == tvf.parse_spec(spec)
    assert 5.0 - 1e-9 <= result.value.min() and result.value.max() <= 20.0 + 1e-9
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.spec = None  # type: ignore[misc]
    with pytest.raises(ValueError):
        result.value[0] = 0.0
    # The same field from a spec file, and its value queried at a cloud point.
    path = ROOT / "configs" / "field_force.yaml"
    from_file = tvf.compute_field(tvf.PointCloud(bunny.points), path)
    assert from_file.spec == tvf.load_spec(path)
    i = 123
    sample = result.query(result.cloud.points[i])
    assert isinstance(sample, tvf.SurfaceSample) and sample.index == i
    assert abs(sample.value - result.value[i]) < 0.05 * np.ptp(result.value)
    assert result.field_query is result.field_query  # built once


def test_the_laplacian_in_one_call_annihilates_constants_and_is_symmetric(bunny):
    L, M = tvf.point_cloud_laplacian(bunny.points)
    n = len(bunny.points)
    assert L.shape == M.shape == (n, n) and sp.issparse(L) and sp.issparse(M)
    assert abs(L - L.T).max() < 1e-12
    np.testing.assert_allclose(L @ np.ones(n), 0.0, atol=1e-9)
    mass = M.diagonal()
    assert (mass > 0).all() and (M - sp.diags(mass)).count_nonzero() == 0
    # Positive semi-definite: u·Lu ≥ 0 for random u.
    u = np.random.default_rng(0).normal(size=(n, 5))
    assert (np.einsum("ij,ij->j", u, L @ u) >= -1e-9).all()
    # The lumped mass is the surface's area: within 5 % of the scan mesh's triangles.
    from teleop_vf.experiments.data import load_bunny_mesh
    from teleop_vf.field.mesh import face_area_normals

    vertices, faces = load_bunny_mesh()
    area = 0.5 * np.linalg.norm(face_area_normals(vertices, faces), axis=1).sum()
    assert abs(mass.sum() - area) < 0.05 * area


def test_the_example_script_runs(tmp_path):
    out = tmp_path / "field.npz"
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "fields_from_python.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "region" in done.stdout and "non-zeros" in done.stdout
    assert set(np.load(out).files) >= {"points", "value", "flow"}


def test_the_direction_example_runs_and_draws_its_figure(tmp_path):
    figure = tmp_path / "directions.png"
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "direction_fields.py"), "--figure", str(figure)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "direction field: confidence" in done.stdout and "tool axes: tilt" in done.stdout
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_direction_and_orientation_results_from_the_api(bunny):
    spec = tvf.load_spec(ROOT / "configs" / "field_direction.yaml")
    result = tvf.compute_field(bunny.points, spec)
    assert isinstance(result.direction, tvf.DirectionField)
    assert result.flow is result.direction.direction  # what a query interpolates
    axes = tvf.compute_field(bunny.points, ROOT / "configs" / "field_orientation.yaml")
    assert isinstance(axes.orientation, tvf.OrientationField)
