"""The authors' reference stack as a user's script, for ``teleop-vf bench --whole-process``:

    python -m teleop_vf.experiments.reference_field CLOUD.npz SPEC.yaml OUT.npz

computes the field ``teleop-vf field CLOUD.npz --spec SPEC.yaml --out OUT.npz`` computes for a
Laplace spec whose regions are spheres, with the tools of :mod:`teleop_vf.experiments.reference`
(Open3D cleaning and normals, the PCL-style open boundary, robust_laplacian, pcdiff, scipy's
``spsolve``): read the cloud (the NPZ ``points`` array), clean, normals, open boundary,
Laplacian, gradient operator, regions, one Laplace solve and its gradient, write an NPZ. It
prints one line: the points and the seconds spent importing and computing. Other specs exit
with status 2 and one line.
"""

from __future__ import annotations

import sys
import time

_started = time.perf_counter()

from collections.abc import Sequence  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from teleop_vf.experiments import reference  # noqa: E402


def _regions(path: str) -> tuple[list[tuple[np.ndarray, float]], np.ndarray]:
    """The spheres and values of a Laplace spec whose regions are all spheres."""
    with open(path, encoding="utf-8") as stream:
        spec = yaml.safe_load(stream)
    if not isinstance(spec, dict) or spec.get("field", "laplace") != "laplace":
        raise ValueError(f"{path}: the reference script computes Laplace fields only")
    spheres, values = [], []
    for region in spec.get("regions") or []:
        sphere = (region.get("select") or {}).get("sphere")
        if sphere is None or "value" not in region:
            raise ValueError(f"{path}: every region must select a sphere and have a value")
        spheres.append((np.asarray(sphere["center"], dtype=np.float64), float(sphere["radius"])))
        values.append(float(region["value"]))
    if not spheres:
        raise ValueError(f"{path}: no regions")
    return spheres, np.asarray(values)


def main(argv: Sequence[str] | None = None) -> int:
    """Compute and write the field; returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 3:
        print(
            "usage: python -m teleop_vf.experiments.reference_field CLOUD SPEC OUT", file=sys.stderr
        )
        return 2
    cloud, spec, out = args
    imported = time.perf_counter() - _started
    try:
        points = np.load(cloud)["points"]
        spheres, values = _regions(spec)
    except (OSError, KeyError, ValueError, TypeError, AttributeError, yaml.YAMLError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    points = reference.clean_cloud(points)
    normals = reference.estimate_normals(points)
    boundary = reference.open_boundary(points, normals)
    L, _ = reference.laplacian(points)
    gradient = reference.gradient_operator(points)
    region = reference.label_points(points, spheres)
    value = reference.behaviour_laplace(reference.edge_weights(L), region, values)
    g = gradient.grad(value)
    computed = time.perf_counter() - start
    np.savez(
        out,
        points=points,
        normals=normals,
        region=region,
        open_boundary=boundary,
        value=value,
        gradient=g,
    )
    print(f"{out}: {len(points)} points; imports {imported:.2f} s, computed in {computed:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
