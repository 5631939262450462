"""``teleop-vf field`` run as a user runs it: a subprocess on real files.

Success paths on the bunny scan with the example specs (NPZ and PLY), on a labelled cloud (PLY
``label`` and NPZ ``labels``) and on a coloured cloud; every bad input exits with status 2 and
one line on stderr naming the problem. The subprocesses of each group run concurrently (they are
independent), which keeps the module fast on a small machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml
from plyfile import PlyData, PlyElement
from scipy.spatial import cKDTree

from teleop_vf.experiments.data import bunny_scan_path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
WORKERS = max(2, min(4, os.cpu_count() or 2))


def _run(args: list[str], cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "teleop_vf", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def _run_all(jobs: dict[str, list]) -> dict[str, subprocess.CompletedProcess]:
    with ThreadPoolExecutor(WORKERS) as pool:
        futures = {name: pool.submit(_run, args) for name, args in jobs.items()}
        return {name: future.result() for name, future in futures.items()}


def _sphere(n: int, radius: float) -> np.ndarray:
    """A Fibonacci sphere centred at the origin: near-uniform, no open edge."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return radius * np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _write_ply(path: Path, points: np.ndarray, **props: np.ndarray) -> Path:
    """A binary PLY written with plyfile directly (independent of the code under test)."""
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    for name, value in props.items():
        fields.append((name, "u1" if value.dtype == np.uint8 else "<i4"))
    table = np.empty(len(points), dtype=fields)
    for i, axis in enumerate("xyz"):
        table[axis] = points[:, i]
    for name, value in props.items():
        table[name] = value
    PlyData([PlyElement.describe(table, "vertex")], text=False).write(str(path))
    return path


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _spacing(points: np.ndarray) -> float:
    return float(cKDTree(points).query(points, k=7)[0][:, 1:].mean())


# ------------------------------------------------------------------------------------------------
# Success: the bunny scan with the three example specs, as NPZ and as PLY

BUNNY_SPECS = ("field_force", "field_guidance", "field_force_heat")


@pytest.fixture(scope="module")
def bunny_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    out = tmp_path_factory.mktemp("bunny")
    scan = bunny_scan_path()
    jobs, paths = {}, {}
    for spec in BUNNY_SPECS:
        for ext in ("npz", "ply"):
            paths[f"{spec}.{ext}"] = out / f"{spec}.{ext}"
            jobs[f"{spec}.{ext}"] = [
                "field",
                scan,
                "--spec",
                CONFIGS / f"{spec}.yaml",
                "--out",
                out / f"{spec}.{ext}",
            ]
    runs = _run_all(jobs)
    return {name: (runs[name], paths[name]) for name in jobs}


def _assert_ok(run: subprocess.CompletedProcess, out: Path) -> None:
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    assert "Warning" not in run.stderr, run.stderr  # no Python warning leaks to the user
    assert out.is_file()
    assert str(out) in run.stdout and "points" in run.stdout


def _check_layout(a: dict[str, np.ndarray], n_regions: int, guidance: bool) -> int:
    for name in ("points", "normals", "region", "boundary", "value", "gradient"):
        assert name in a, name
    n = len(a["points"])
    assert n > 100
    assert a["points"].shape == a["normals"].shape == a["gradient"].shape == (n, 3)
    assert a["region"].shape == a["boundary"].shape == a["value"].shape == (n,)
    assert a["region"].dtype.kind == "i"
    assert a["boundary"].dtype == bool
    for name in ("points", "normals", "value", "gradient"):
        assert np.all(np.isfinite(a[name])), name
    np.testing.assert_allclose(np.linalg.norm(a["normals"], axis=1), 1.0, atol=1e-9)
    assert set(np.unique(a["region"])) == set(range(n_regions + 1))  # 0 free, 1..R regions
    # The gradient is tangent to the surface.
    g = a["gradient"]
    along = np.abs(np.einsum("nc,nc->n", g, a["normals"]))
    assert along.max() <= 1e-9 * max(1.0, np.linalg.norm(g, axis=1).max())
    # Boundary points: every region has some, and each lies next to a point of another region.
    h = _spacing(a["points"])
    for r in range(n_regions + 1):
        mine = a["region"] == r
        edge = mine & a["boundary"]
        assert edge.any(), f"region {r} has no boundary points"
        d, _ = cKDTree(a["points"][~mine]).query(a["points"][edge])
        assert d.max() < 4 * h
    if guidance:
        assert a["flow"].shape == (n, 3)
        assert not np.isnan(a["flow"]).any()
        norm = np.linalg.norm(a["flow"], axis=1)
        unit = np.abs(norm - 1.0) < 1e-9
        assert np.all(unit | (norm == 0.0)), "flow rows must be unit or zero"
    else:
        assert "flow" not in a
    return n


@pytest.mark.parametrize("spec", BUNNY_SPECS)
def test_field_on_the_bunny_scan_npz(bunny_runs, spec):
    run, out = bunny_runs[f"{spec}.npz"]
    _assert_ok(run, out)
    a = _npz(out)
    data = yaml.safe_load((CONFIGS / f"{spec}.yaml").read_text())
    regions = data["regions"]
    guidance = data.get("field") == "guidance"
    _check_layout(a, len(regions), guidance)
    points, region = a["points"], a["region"]
    # Each region holds exactly the points its sphere selects (on the cleaned cloud).
    for r, entry in enumerate(regions, start=1):
        sphere = entry["select"]["sphere"]
        d = np.linalg.norm(points - np.asarray(sphere["center"]), axis=1)
        radius = sphere["radius"]
        assert np.all(d[region == r] <= radius * (1 + 1e-9))
        assert np.all(d[region != r] > radius * (1 - 1e-9))
    if guidance:
        roles = [e["role"] for e in regions]
        target = np.isin(region, [i + 1 for i, role in enumerate(roles) if role == "target"])
        np.testing.assert_array_equal(a["flow"][target], 0.0)
        free = (region == 0) & ~a["unreached"]
        np.testing.assert_allclose(np.linalg.norm(a["flow"][free], axis=1), 1.0, atol=1e-9)
        assert free.sum() > 0.9 * (region == 0).sum()
    else:
        values = [float(e["value"]) for e in regions]
        for r, value in enumerate(values, start=1):
            np.testing.assert_array_equal(a["value"][region == r], value)
        free = region == 0
        assert a["value"][free].min() >= min(values) - 1e-9
        assert a["value"][free].max() <= max(values) + 1e-9
        assert np.ptp(a["value"][free]) > 0.5 * (max(values) - min(values))  # it interpolates


@pytest.mark.parametrize("spec", BUNNY_SPECS)
def test_field_on_the_bunny_scan_ply(bunny_runs, spec):
    run, out = bunny_runs[f"{spec}.ply"]
    _assert_ok(run, out)
    assert out.read_bytes()[:3] == b"ply"
    vertex = PlyData.read(str(out))["vertex"].data
    names = set(vertex.dtype.names)
    guidance = spec == "field_guidance"
    vectors = ["normals", "gradient"] + (["flow"] if guidance else [])
    expected = {"x", "y", "z", "region", "boundary", "value", "red", "green", "blue"}
    expected |= {f"{v}_{axis}" for v in vectors for axis in "xyz"}
    assert expected <= names, sorted(expected - names)
    for channel in ("red", "green", "blue"):
        assert vertex[channel].dtype == np.uint8
    # The PLY holds the same field as the NPZ of the same run (float32 in the PLY).
    npz_run, npz_out = bunny_runs[f"{spec}.npz"]
    assert npz_run.returncode == 0
    a = _npz(npz_out)
    assert len(vertex) == len(a["points"])
    points = np.column_stack([vertex[c] for c in "xyz"])
    np.testing.assert_allclose(points, a["points"], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(vertex["region"], a["region"])
    np.testing.assert_array_equal(vertex["boundary"].astype(bool), a["boundary"])
    np.testing.assert_allclose(vertex["value"], a["value"], rtol=1e-6, atol=1e-30)
    for v in vectors:
        ply = np.column_stack([vertex[f"{v}_{axis}"] for axis in "xyz"])
        scale = np.abs(a[v]).max()
        np.testing.assert_allclose(ply, a[v], rtol=1e-5, atol=1e-6 * scale)
    # Coloured by value: the lowest and the highest values get different colours.
    rgb = np.column_stack([vertex[c] for c in ("red", "green", "blue")]).astype(int)
    lo, hi = np.argmin(a["value"]), np.argmax(a["value"])
    assert np.abs(rgb[lo] - rgb[hi]).sum() > 100


# ------------------------------------------------------------------------------------------------
# Success: regions by label (PLY 'label', NPZ 'labels') and by colour

LABEL_RADIUS = 0.05


def _label_cloud() -> tuple[np.ndarray, np.ndarray]:
    points = _sphere(1500, LABEL_RADIUS)
    z = points[:, 2] / LABEL_RADIUS
    labels = np.where(z > 0.6, 1, np.where(z < -0.6, 2, 0)).astype(np.int32)
    labels[np.abs(z) < 0.1] = 7  # a label no region uses stays free
    return points, labels


def _color_cloud() -> tuple[np.ndarray, np.ndarray]:
    # 1 cm spacing: each of the spec's 2 mm voxels holds one point, so colours stay unmixed.
    points = _sphere(2000, 0.1)
    z = points[:, 2] / 0.1
    colors = np.full((len(points), 3), 128, dtype=np.uint8)
    colors[z > 0.5] = [230, 20, 10]  # within the tolerance 60 of pure red
    colors[z < -0.5] = [0, 30, 240]  # and of pure blue
    return points, colors


@pytest.fixture(scope="module")
def painted_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    d = tmp_path_factory.mktemp("painted")
    points, labels = _label_cloud()
    _write_ply(d / "labelled.ply", points, label=labels)
    np.savez(d / "labelled.npz", points=points, labels=labels)
    cpoints, colors = _color_cloud()
    _write_ply(d / "coloured.ply", cpoints, red=colors[:, 0], green=colors[:, 1], blue=colors[:, 2])
    by_label, by_color = CONFIGS / "field_by_label.yaml", CONFIGS / "field_by_color.yaml"
    jobs = {
        "label.ply": ["field", d / "labelled.ply", "--spec", by_label, "--out", d / "l1.npz"],
        "label.npz": ["field", d / "labelled.npz", "--spec", by_label, "--out", d / "l2.npz"],
        "color.ply": ["field", d / "coloured.ply", "--spec", by_color, "--out", d / "c.npz"],
    }
    runs = _run_all(jobs)
    return {name: (runs[name], Path(jobs[name][-1])) for name in jobs}


@pytest.mark.parametrize("source", ["label.ply", "label.npz"])
def test_field_by_label(painted_runs, source):
    run, out = painted_runs[source]
    _assert_ok(run, out)
    a = _npz(out)
    _check_layout(a, 2, guidance=False)
    _, labels = _label_cloud()
    expected = np.where(np.isin(labels, [1, 2]), labels, 0)[a["source_index"]]
    np.testing.assert_array_equal(a["region"], expected)
    np.testing.assert_array_equal(a["value"][a["region"] == 1], 5.0)
    np.testing.assert_array_equal(a["value"][a["region"] == 2], 20.0)
    free = a["value"][a["region"] == 0]
    assert free.min() >= 5.0 - 1e-9 and free.max() <= 20.0 + 1e-9


def test_field_by_color(painted_runs):
    run, out = painted_runs["color.ply"]
    _assert_ok(run, out)
    a = _npz(out)
    _check_layout(a, 2, guidance=False)
    points, colors = _color_cloud()
    src = a["source_index"]
    assert len(src) > 0.9 * len(points)  # the outlier filter keeps a clean sphere
    np.testing.assert_allclose(a["points"], points[src], atol=1e-6)  # float32 PLY coordinates
    np.testing.assert_array_equal(a["colors"], colors[src])
    red = np.linalg.norm(colors[src] - [255, 0, 0], axis=1) <= 60
    blue = np.linalg.norm(colors[src] - [0, 0, 255], axis=1) <= 60
    np.testing.assert_array_equal(a["region"], np.where(red, 1, np.where(blue, 2, 0)))
    np.testing.assert_array_equal(a["value"][red], 5.0)
    np.testing.assert_array_equal(a["value"][blue], 20.0)


# ------------------------------------------------------------------------------------------------
# Bad input: exit status 2, one line on stderr that names the problem, no traceback, no output


def _small_cloud(d: Path) -> Path:
    path = d / "small.npz"
    if not path.exists():
        np.savez(path, points=_sphere(400, 1.0))
    return path


def _spec_file(d: Path, name: str, text: str) -> Path:
    path = d / name
    path.write_text(textwrap.dedent(text))
    return path


CAPS = """\
    regions:
      - {name: north, select: {box: {min: [-2, -2, 0.6], max: [2, 2, 2]}}, value: 1.0}
      - {name: south, select: {box: {min: [-2, -2, -2], max: [2, 2, -0.6]}}, value: 2.0}
    """


def _case_missing_cloud(d):
    return [d / "nope.ply", "--spec", _spec_file(d, "s.yaml", CAPS)], ["nope.ply", "no such file"]


def _case_garbage_cloud(d):
    path = d / "garbage.ply"
    path.write_bytes(bytes(range(256)) * 4)
    return [path, "--spec", _spec_file(d, "s.yaml", CAPS)], ["garbage.ply", "PLY"]


def _case_no_points(d):
    path = d / "empty.ply"
    _write_ply(path, np.zeros((0, 3)))
    return [path, "--spec", _spec_file(d, "s.yaml", CAPS)], ["empty.ply", "no points"]


def _case_only_non_finite_points(d):
    path = d / "nan.npz"
    points = np.full((50, 3), np.nan)
    points[::2, 1] = np.inf
    np.savez(path, points=points)
    return [path, "--spec", _spec_file(d, "s.yaml", CAPS)], ["nan.npz", "non-finite"]


def _case_points_on_a_line(d):
    path = d / "line.npz"
    np.savez(path, points=np.linspace(0, 1, 200)[:, None] * np.array([[1.0, -2.0, 0.5]]))
    return [path, "--spec", _spec_file(d, "s.yaml", CAPS)], ["line.npz", "line"]


def _case_selects_nothing(d):
    spec = _spec_file(
        d,
        "nothing.yaml",
        """\
        regions:
          - {name: north, select: {box: {min: [-2, -2, 0.6], max: [2, 2, 2]}}, value: 1.0}
          - {name: faraway, select: {sphere: {center: [9, 9, 9], radius: 0.5}}, value: 2.0}
        """,
    )
    return [_small_cloud(d), "--spec", spec], ["faraway", "selects no points"]


def _case_overlapping_regions(d):
    spec = _spec_file(
        d,
        "overlap.yaml",
        """\
        regions:
          - {name: north, select: {box: {min: [-2, -2, 0.2], max: [2, 2, 2]}}, value: 1.0}
          - {name: cap, select: {sphere: {center: [0, 0, 1], radius: 0.3}}, value: 2.0}
        """,
    )
    return [_small_cloud(d), "--spec", spec], ["north", "cap", "overlap"]


def _case_empty_regions(d):
    return [_small_cloud(d), "--spec", _spec_file(d, "empty.yaml", "regions: []\n")], ["regions"]


def _case_guidance_without_target(d):
    spec = _spec_file(
        d,
        "notarget.yaml",
        """\
        regions:
          - {name: hole, select: {box: {min: [-2, -2, 0.6], max: [2, 2, 2]}}, role: obstacle}
        field: guidance
        """,
    )
    return [_small_cloud(d), "--spec", spec], ["target"]


def _case_unknown_field_kind(d):
    spec = _spec_file(d, "kind.yaml", CAPS + "field: poisson\n")
    return [_small_cloud(d), "--spec", spec], ["field kind", "poisson"]


def _case_nan_value(d):
    spec = _spec_file(d, "nan.yaml", CAPS.replace("value: 2.0", "value: .nan"))
    return [_small_cloud(d), "--spec", spec], ["south", "finite"]


def _case_inf_value(d):
    spec = _spec_file(d, "inf.yaml", CAPS.replace("value: 1.0", "value: -.inf"))
    return [_small_cloud(d), "--spec", spec], ["north", "finite"]


def _case_unknown_denoising(d):
    spec = _spec_file(d, "denoise.yaml", CAPS + "cleaning: {denoise: median}\n")
    return [_small_cloud(d), "--spec", spec], ["cleaning.denoise", "median"]


def _case_denoising_support_too_small(d):
    spec = _spec_file(d, "support.yaml", CAPS + "cleaning: {denoise: mls, denoise_neighbors: 3}\n")
    return [_small_cloud(d), "--spec", spec], ["cleaning.denoise_neighbors"]


def _case_malformed_yaml(d):
    spec = _spec_file(d, "bad.yaml", "regions:\n  - {name: a, select: {label: 1}, value: 1\n")
    return [_small_cloud(d), "--spec", spec], ["bad.yaml", "YAML"]


def _case_missing_spec(d):
    return [_small_cloud(d), "--spec", d / "nospec.yaml"], ["nospec.yaml", "no such"]


def _case_binary_spec(d):
    path = d / "binary.yaml"
    path.write_bytes(b"\xc0\xff\xfe\x00" * 64)  # not UTF-8 text
    return [_small_cloud(d), "--spec", path], ["binary.yaml"]


def _case_unknown_output_extension(d):
    args = [_small_cloud(d), "--spec", _spec_file(d, "s.yaml", CAPS)]
    return [*args, "--out", d / "field.vtk"], ["field.vtk", "format"]


def _case_missing_output_folder(d):
    args = [_small_cloud(d), "--spec", _spec_file(d, "s.yaml", CAPS)]
    return [*args, "--out", d / "no_such_dir" / "field.npz"], ["no_such_dir", "does not exist"]


def _case_unknown_option(d):
    args = [_small_cloud(d), "--spec", _spec_file(d, "s.yaml", CAPS), "--frobnicate"]
    return args, ["--frobnicate"]


def _case_missing_spec_option(d):
    return [_small_cloud(d)], ["--spec"]


BAD_CASES: dict[str, Callable[[Path], tuple[list, list[str]]]] = {
    name.removeprefix("_case_"): fn
    for name, fn in dict(globals()).items()
    if name.startswith("_case_")
}


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, list[str], Path]]:
    jobs, meta = {}, {}
    for name, make in BAD_CASES.items():
        d = tmp_path_factory.mktemp(name)
        args, keywords = make(d)
        if "--out" not in map(str, args):
            args = [*args, "--out", d / "out.npz"]
        out = Path(args[list(map(str, args)).index("--out") + 1])
        jobs[name] = ["field", *args]
        meta[name] = (keywords, out)
    runs = _run_all(jobs)
    return {name: (runs[name], *meta[name]) for name in jobs}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_exits_2_with_one_line(bad_runs, case):
    run, keywords, out = bad_runs[case]
    context = f"exit {run.returncode}, stderr:\n{run.stderr}"
    assert "Traceback" not in run.stderr, context
    assert run.returncode == 2, context
    lines = run.stderr.splitlines()
    assert len(lines) == 1, context
    for keyword in keywords:
        assert keyword.lower() in lines[0].lower(), context
    assert not out.exists(), "no output is written for bad input"


def test_values_whose_field_overflows_are_refused_or_stay_finite(tmp_path):
    # ±1e308 are finite numbers, but their differences overflow float64. The command must either
    # refuse them (status 2, one line) or write a field without NaN/inf and without a warning.
    spec = _spec_file(
        tmp_path,
        "huge.yaml",
        CAPS.replace("value: 1.0", "value: 1.0e+308").replace("value: 2.0", "value: -1.0e+308"),
    )
    out = tmp_path / "huge.npz"
    run = _run(["field", _small_cloud(tmp_path), "--spec", spec, "--out", out])
    context = f"exit {run.returncode}, stderr:\n{run.stderr}"
    assert "Traceback" not in run.stderr, context
    if run.returncode == 2:
        assert len(run.stderr.splitlines()) == 1, context
        return
    assert run.returncode == 0, context
    assert "Warning" not in run.stderr, context
    a = _npz(out)
    for name in ("value", "gradient"):
        bad = ~np.isfinite(a[name])
        assert not bad.any(), f"{name}: {int(bad.sum())} non-finite entries; {context}"


def test_usage_without_a_command_exits_2():
    run = _run([])
    assert run.returncode == 2
    assert len(run.stderr.splitlines()) == 1
    assert "Traceback" not in run.stderr


# ------------------------------------------------------------------------------------------------
# `field` does not import pydrake


def test_field_command_does_not_import_pydrake(tmp_path):
    cloud = _small_cloud(tmp_path)
    spec = _spec_file(tmp_path, "s.yaml", CAPS)
    out = tmp_path / "f.npz"
    script = textwrap.dedent(
        f"""
        import sys
        from teleop_vf.cli import main
        status = main(["field", {str(cloud)!r}, "--spec", {str(spec)!r}, "--out", {str(out)!r}])
        assert status == 0, status
        loaded = sorted(m for m in sys.modules if m == "pydrake" or m.startswith("pydrake."))
        print("PYDRAKE:", loaded)
        """
    )
    run = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    assert out.is_file()
    assert "PYDRAKE: []" in run.stdout, run.stdout


def test_bench_link_with_a_missing_config_exits_2_with_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_vf", "bench-link", "--config", str(tmp_path / "no.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no such file" in lines[0], proc.stderr


# ------------------------------------------------------------------------------------------------
# Direction and orientation fields: the summary line, the files, bad specs

VECTOR_SPECS = ("field_direction", "field_orientation", "field_orientation_flow")


@pytest.fixture(scope="module")
def vector_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    out = tmp_path_factory.mktemp("vector")
    jobs = {
        f"{spec}.{ext}": [
            "field",
            bunny_scan_path(),
            "--spec",
            CONFIGS / f"{spec}.yaml",
            "--out",
            out / f"{spec}.{ext}",
        ]
        for spec in VECTOR_SPECS
        for ext in ("npz", "ply")
    }
    runs = _run_all(jobs)
    return {name: (runs[name], Path(jobs[name][-1])) for name in jobs}


@pytest.mark.parametrize("spec", VECTOR_SPECS)
def test_direction_and_orientation_fields_on_the_bunny_scan(vector_runs, spec):
    run, out = vector_runs[f"{spec}.npz"]
    _assert_ok(run, out)
    (line,) = run.stdout.splitlines()
    a = _npz(out)
    n = len(a["points"])
    for name, array in a.items():
        if array.dtype.kind == "f":
            assert np.all(np.isfinite(array)), name
    if spec == "field_direction":
        assert "direction field (heat; confidence on the free region median" in line, line
        norm = np.linalg.norm(a["direction"], axis=1)
        assert np.all((np.abs(norm - 1) < 1e-9) | ((norm == 0) & (a["direction_confidence"] == 0)))
        assert a["direction_confidence"].shape == (n,)
        assert np.abs(np.einsum("nc,nc->n", a["direction"], a["normals"])).max() < 1e-9
    else:
        assert "orientation field (laplace; tilt 0.0–" in line, line
        source = "regions" if spec == "field_orientation" else "a guidance field"
        assert f"toward the directions of {source}" in line, line
        axis, tilt = a["tool_axis"], a["tilt"]
        np.testing.assert_allclose(np.linalg.norm(axis, axis=1), 1.0, atol=1e-9)
        cos = np.einsum("nc,nc->n", axis, -a["normals"])
        np.testing.assert_allclose(cos, np.cos(np.radians(tilt)), atol=1e-9)
        assert 0.0 <= tilt.min() and tilt.max() < 90.0


@pytest.mark.parametrize("spec", VECTOR_SPECS)
def test_direction_and_orientation_ply_hold_the_npz_arrays(vector_runs, spec):
    run, out = vector_runs[f"{spec}.ply"]
    _assert_ok(run, out)
    vertex = PlyData.read(str(out))["vertex"].data
    a = _npz(vector_runs[f"{spec}.npz"][1])
    vector = "direction" if spec == "field_direction" else "tool_axis"
    ply = np.column_stack([vertex[f"{vector}_{axis}"] for axis in "xyz"])
    np.testing.assert_allclose(ply, a[vector], atol=1e-6)


def _plane_cloud(d: Path) -> Path:
    """A 21 × 21 grid of the plane z = 0 with unit spacing."""
    x, y = np.meshgrid(np.arange(21.0), np.arange(21.0))
    path = d / "plane.npz"
    np.savez(path, points=np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)]))
    return path


DIRECTION_CAPS = """\
    regions:
      - {name: north, select: {box: {min: [-2, -2, 0.6], max: [2, 2, 2]}}, direction: [1, 0, 0]}
      - {name: south, select: {box: {min: [-2, -2, -2], max: [2, 2, -0.6]}}, direction: [0, 1, 0]}
    field: direction
    """
TILT_CAPS = """\
    regions:
      - {name: north, select: {box: {min: [-2, -2, 0.6], max: [2, 2, 2]}}, tilt_deg: 0}
      - {name: south, select: {box: {min: [-2, -2, -2], max: [2, 2, -0.6]}}, tilt_deg: 20, direction: [0, 1, 0]}
    field: orientation
    """

VECTOR_BAD_SPECS = {
    "zero direction": (DIRECTION_CAPS.replace("[1, 0, 0]", "[0, 0, 0]"), ["north", "zero"]),
    "short direction": (DIRECTION_CAPS.replace("[1, 0, 0]", "[1, 0]"), ["north", "direction"]),
    "direction with a value": (
        DIRECTION_CAPS.replace("direction: [1, 0, 0]", "direction: [1, 0, 0], value: 2"),
        ["north", "takes no value"],
    ),
    "no direction": (
        DIRECTION_CAPS.replace(", direction: [1, 0, 0]", ""),
        ["north", "needs a direction"],
    ),
    "direction along every normal": (
        DIRECTION_CAPS.replace("[1, 0, 0]", "[0, 0, 1]")
        .replace("min: [-2, -2, 0.6], max: [2, 2, 2]", "min: [0, 0, -1], max: [3, 20, 1]")
        .replace("min: [-2, -2, -2], max: [2, 2, -0.6]", "min: [16, 0, -1], max: [20, 20, 1]"),
        ["north", "along the surface normal"],
    ),
    "bad diffusion": (DIRECTION_CAPS + "diffusion: wave\n", ["diffusion", "heat or laplace"]),
    "diffusion on a laplace field": (CAPS + "diffusion: heat\n", ["diffusion", "laplace field"]),
    "tilt of 90": (TILT_CAPS.replace("tilt_deg: 20", "tilt_deg: 90"), ["south", "tilt_deg"]),
    "tilt without a direction": (
        TILT_CAPS.replace(", direction: [0, 1, 0]", ""),
        ["south", "tilted region needs a direction"],
    ),
    "missing tilt_direction spec": (
        TILT_CAPS.replace(", direction: [0, 1, 0]", "") + "tilt_direction: {spec: nope.yaml}\n",
        ["tilt_direction", "nope.yaml", "no such spec file"],
    ),
    "tilt_direction from a laplace spec": (
        TILT_CAPS.replace(", direction: [0, 1, 0]", "") + "tilt_direction: {spec: s.yaml}\n",
        ["tilt_direction", "direction or guidance spec"],
    ),
}

#: Cases run on :func:`_plane_cloud` instead of the small sphere.
ON_THE_PLANE = {"direction along every normal"}


@pytest.fixture(scope="module")
def vector_bad_runs(tmp_path_factory):
    jobs, meta = {}, {}
    for name, (text, keywords) in VECTOR_BAD_SPECS.items():
        d = tmp_path_factory.mktemp("vector_bad")
        _spec_file(d, "s.yaml", CAPS)  # a laplace spec beside it, for tilt_direction
        spec = _spec_file(d, "bad.yaml", text)
        cloud = _plane_cloud(d) if name in ON_THE_PLANE else _small_cloud(d)
        jobs[name] = ["field", cloud, "--spec", spec, "--out", d / "out.npz"]
        meta[name] = (keywords, d / "out.npz")
    runs = _run_all(jobs)
    return {name: (runs[name], *meta[name]) for name in jobs}


@pytest.mark.parametrize("case", sorted(VECTOR_BAD_SPECS))
def test_bad_direction_and_orientation_specs_exit_2_with_one_line(vector_bad_runs, case):
    run, keywords, out = vector_bad_runs[case]
    context = f"exit {run.returncode}, stderr:\n{run.stderr}"
    assert "Traceback" not in run.stderr, context
    assert run.returncode == 2, context
    lines = run.stderr.splitlines()
    assert len(lines) == 1, context
    for keyword in keywords:
        assert keyword.lower() in lines[0].lower(), context
    assert not out.exists()


# ------------------------------------------------------------------------------------------------
# A fast command line: help without the numerical stack


@pytest.mark.parametrize("argv", [["--help"], ["field", "--help"], ["operator", "--help"]])
def test_help_imports_neither_numba_scipy_nor_pydrake(argv):
    """Help is argparse's: it exits through SystemExit, which no handler may answer by
    importing the field layer (numba, scipy) or the link's zenoh, let alone pydrake."""
    script = textwrap.dedent(
        f"""
        import sys
        from teleop_vf.cli import main
        try:
            main({argv!r})
        except SystemExit as e:
            status = e.code
        heavy = ("numba", "scipy", "pydrake", "zenoh", "numpy")
        print("HEAVY:", sorted(m for m in sys.modules if m.split(".")[0] in heavy))
        print("STATUS:", status)
        """
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "usage: teleop-vf" in run.stdout
    assert "STATUS: 0" in run.stdout
    assert "HEAVY: []" in run.stdout, run.stdout.splitlines()[-2]
