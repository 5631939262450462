"""The fields from Python, without the command line: a guidance field on a camera's view of the
Stanford bunny, queried where a controller would ask, and the cloud's Laplace–Beltrami operator.

    python examples/fields_from_python.py [--out field.npz]
"""

from __future__ import annotations

import argparse

import numpy as np

import teleop_vf as tvf
from teleop_vf.experiments.data import load_bunny_mesh, synthetic_partial_view


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the field here (.npz or .ply)")
    args = parser.parse_args()

    # A camera's partial, noisy view of the bunny (1 mm depth noise), in the scan's frame.
    vertices, faces = load_bunny_mesh()
    camera = np.array([-0.05, 0.32, 0.42])
    cloud = synthetic_partial_view(vertices, faces, camera, 60_000, noise_std=0.001, seed=0)

    # Keep out of a sphere on the back, head for a sphere on the rump (metres, scan frame).
    def sphere(center: list[float], radius: float) -> dict:
        return {"sphere": {"center": center, "radius": radius}}

    spec = {
        "field": "guidance",
        "regions": [
            {"name": "hole", "select": sphere([-0.015, 0.135, 0.04], 0.018), "role": "obstacle"},
            {"name": "goal", "select": sphere([0.04, 0.1, 0.035], 0.016), "role": "target"},
        ],
    }
    result = tvf.compute_field(cloud, spec)
    print(f"{len(result.cloud)} points, spacing h = {result.surface.spacing * 1e3:.2f} mm")

    # What a controller asks once per step: the field at the tool's position.
    sample = result.query(result.cloud.points[0] + 0.002 * result.surface.normals[0])
    print(f"region {result.segmentation.name_of(sample.region)}, flow {np.round(sample.flow, 3)}")

    # The operator alone, in one call.
    L, M = tvf.point_cloud_laplacian(result.cloud.points)
    print(f"L: {L.shape[0]} × {L.shape[1]}, {L.nnz} non-zeros; area {M.diagonal().sum():.4f} m²")

    if args.out:
        print(f"wrote {tvf.write_result(result, args.out)}")


if __name__ == "__main__":
    main()
