"""Direction and tool-axis fields from Python, and the figure of docs/field-spec.md: stroke
directions on the Stanford bunny scan (configs/field_direction.yaml) and tool axes tilted
between an upright and a leaning region (configs/field_orientation.yaml).

    python examples/direction_fields.py [--figure docs/images/direction_fields.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import teleop_vf as tvf
from teleop_vf.experiments.data import bunny_scan_path
from teleop_vf.experiments.figures import direction_figure

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
#: Where the figure looks from (the scan's frame, y up): above the bunny's front.
VIEWPOINT = np.array([-0.05, 0.32, 0.42])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figure", help="write the three-panel figure here (.png)")
    args = parser.parse_args()

    cloud = tvf.read_cloud(bunny_scan_path())
    strokes = tvf.compute_field(cloud, CONFIGS / "field_direction.yaml")
    axes = tvf.compute_field(cloud, CONFIGS / "field_orientation.yaml")
    d, o = strokes.direction, axes.orientation
    free = strokes.segmentation.region == 0
    print(
        f"{len(strokes.cloud)} points; direction field: confidence on the free region median "
        f"{np.median(d.confidence[free]):.2f}, min {d.confidence[free].min():.2f}; "
        f"{int(d.unreached.sum())} points unreached"
    )
    print(
        f"tool axes: tilt {o.tilt.min():.1f}–{o.tilt.max():.1f}°, median {np.median(o.tilt):.1f}°"
    )

    # What a controller would ask: the stroke direction near a point of the surface.
    sample = strokes.query(strokes.cloud.points[0] + 0.002 * strokes.surface.normals[0])
    print(f"stroke at point 0: {np.round(sample.flow, 3)} (confidence {sample.value:.2f})")

    if args.figure:
        lean = np.sin(np.radians(o.tilt))[:, None] * o.tilt_direction
        labels = [f"{r.name} ({r.tilt_deg:g}°)" for r in axes.spec.regions]
        path = direction_figure(
            args.figure,
            strokes.surface.points,
            strokes.surface.normals,
            strokes.segmentation.region,
            strokes.boundary,
            list(strokes.segmentation.names),
            np.array(strokes.spec.directions, dtype=np.float64),
            d.direction,
            d.confidence,
            axes.segmentation.region,
            axes.boundary,
            labels,
            o.tilt,
            lean,
            VIEWPOINT,
        )
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
