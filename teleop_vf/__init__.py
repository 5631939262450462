"""teleop_vf: diffusion-based virtual fixtures for shared-control teleoperation on surfaces.

Behaviours marked on regions of a point cloud (press with 5 N here, slow down there, keep out of
this region, head for that one, stroke this way, hold the tool tilted so) are diffused over the
surface along its own metric (steady Laplace or heat with the Laplace–Beltrami operator; tangent
directions by the vector heat method), and their values, gradients, flows, directions and tool
axes become virtual fixtures. The fields from Python::

    import teleop_vf as tvf

    cloud = tvf.read_cloud("scan.ply")                  # PLY, PCD, XYZ or NPZ
    result = tvf.compute_field(cloud, "spec.yaml")      # a spec file, a mapping or a FieldSpec
    sample = result.query([0.60, 0.00, 0.20])           # value, gradient, flow near the surface
    L, M = tvf.point_cloud_laplacian(cloud.points)      # the operator alone

Every result is immutable. Every error raised here derives from :class:`TeleopVFError`.

The package's layers, each importing only those before it: :mod:`teleop_vf.field` (the fields),
:mod:`teleop_vf.control` (the fixture and force/motion law), :mod:`teleop_vf.link` (the zenoh
operator link), :mod:`teleop_vf.experiments` (benchmarks and the paper's experiments), none of
them importing pydrake; then the Drake systems :mod:`teleop_vf.systems`, the diagrams
:mod:`teleop_vf.diagrams` and the command line :mod:`teleop_vf.cli`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: The public API: each name and the module it comes from (imported when first used, so that
#: ``import teleop_vf`` stays cheap for the command line).
_API = {
    "compute_field": "teleop_vf.field.pipeline",
    "write_result": "teleop_vf.field.pipeline",
    "FieldResult": "teleop_vf.field.pipeline",
    "DirectionField": "teleop_vf.field.vector_fields",
    "OrientationField": "teleop_vf.field.vector_fields",
    "FieldQuery": "teleop_vf.field.query",
    "SurfaceSample": "teleop_vf.field.query",
    "FieldSpec": "teleop_vf.field.spec",
    "RegionSpec": "teleop_vf.field.spec",
    "load_spec": "teleop_vf.field.spec",
    "parse_spec": "teleop_vf.field.spec",
    "PointCloud": "teleop_vf.field.cloud",
    "read_cloud": "teleop_vf.field.cloud_io",
    "write_cloud_ply": "teleop_vf.field.cloud_io",
    "clean": "teleop_vf.field.cleaning",
    "build_surface": "teleop_vf.field.surface",
    "Surface": "teleop_vf.field.surface",
    "point_cloud_laplacian": "teleop_vf.field.surface",
    "TeleopVFError": "teleop_vf.errors",
    "CloudError": "teleop_vf.field.cloud",
    "SpecError": "teleop_vf.field.spec",
    "RegionError": "teleop_vf.field.regions",
    "FieldError": "teleop_vf.field.scalar_fields",
    "DiffusionError": "teleop_vf.field.diffusion",
}

__all__ = [
    "CloudError",
    "DiffusionError",
    "DirectionField",
    "FieldError",
    "FieldQuery",
    "FieldResult",
    "FieldSpec",
    "OrientationField",
    "PointCloud",
    "RegionError",
    "RegionSpec",
    "SpecError",
    "Surface",
    "SurfaceSample",
    "TeleopVFError",
    "__version__",
    "build_surface",
    "clean",
    "compute_field",
    "load_spec",
    "parse_spec",
    "point_cloud_laplacian",
    "read_cloud",
    "write_cloud_ply",
    "write_result",
]

if TYPE_CHECKING:
    from teleop_vf.errors import TeleopVFError
    from teleop_vf.field.cleaning import clean
    from teleop_vf.field.cloud import CloudError, PointCloud
    from teleop_vf.field.cloud_io import read_cloud, write_cloud_ply
    from teleop_vf.field.diffusion import DiffusionError
    from teleop_vf.field.pipeline import FieldResult, compute_field, write_result
    from teleop_vf.field.query import FieldQuery, SurfaceSample
    from teleop_vf.field.regions import RegionError
    from teleop_vf.field.scalar_fields import FieldError
    from teleop_vf.field.spec import FieldSpec, RegionSpec, SpecError, load_spec, parse_spec
    from teleop_vf.field.surface import Surface, build_surface, point_cloud_laplacian
    from teleop_vf.field.vector_fields import DirectionField, OrientationField


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'teleop_vf' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
