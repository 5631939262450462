"""From a cloud and a field specification to a computed fixture field, and its export.

cleaning → denoising → surface (normals, spacing, operators, open boundary) → regions and boundaries →
field (behaviour, guidance, distance, direction or orientation) → per-point values, gradients
and flow.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from teleop_vf.arrays import freeze_fields
from teleop_vf.field.cleaning import clean
from teleop_vf.field.cloud import CloudError, PointCloud
from teleop_vf.field.cloud_io import write_cloud_ply
from teleop_vf.field.denoise import NO_DENOISING, Denoising, denoise
from teleop_vf.field.diffusion import SolverCache
from teleop_vf.field.query import FieldQuery, SurfaceSample
from teleop_vf.field.regions import Segmentation, region_boundaries, segment
from teleop_vf.field.scalar_fields import (
    BehaviourField,
    GeodesicDistance,
    GuidanceField,
    behaviour_field,
    geodesic_distance,
    guidance_field,
)
from teleop_vf.field.spec import FieldSpec, load_spec, parse_spec
from teleop_vf.field.surface import Surface, build_surface
from teleop_vf.field.vector_fields import (
    DirectionField,
    OrientationField,
    direction_field,
    orientation_field,
)


@dataclass(frozen=True)
class FieldResult:
    """A computed field on a cleaned cloud: everything a controller or a file needs.

    ``source_index`` maps each point back to the input cloud; ``cloud`` holds the cleaned and
    denoised points (``denoising`` says what was applied). Exactly one of ``behaviour``,
    ``guidance``, ``distance``, ``direction`` and ``orientation`` is set, by the spec's field
    kind. Immutable (its arrays are read-only), so it can be handed across threads and ports;
    :meth:`query` answers the field at any point near the surface.
    """

    spec: FieldSpec
    cloud: PointCloud
    source_index: np.ndarray
    surface: Surface
    segmentation: Segmentation
    boundary: np.ndarray  # (N,) bool: points next to another region (∂Ωi, Ω0 included)
    behaviour: BehaviourField | None
    guidance: GuidanceField | None
    distance: GeodesicDistance | None = None
    direction: DirectionField | None = None
    orientation: OrientationField | None = None
    denoising: Denoising = NO_DENOISING

    def __post_init__(self) -> None:
        freeze_fields(self)

    @property
    def value(self) -> np.ndarray:
        """The behaviour field, the target potential for guidance, the distance, a direction
        field's confidence or an orientation field's (applied) tilt in degrees."""
        if self.behaviour is not None:
            return self.behaviour.value
        if self.distance is not None:
            return self.distance.distance
        if self.direction is not None:
            return self.direction.confidence
        if self.orientation is not None:
            return self.orientation.tilt
        assert self.guidance is not None
        return self.guidance.target_potential

    @property
    def gradient(self) -> np.ndarray:
        """The tangent gradient of :attr:`value`."""
        if self.behaviour is not None:
            return self.behaviour.gradient
        if self.distance is not None:
            return self.distance.gradient
        if self.direction is not None:
            return self.direction.gradient
        if self.orientation is not None:
            return self.orientation.gradient
        assert self.guidance is not None
        return self.guidance.gradient

    @property
    def flow(self) -> np.ndarray | None:
        """A unit tangent per point: the guidance flow, or a direction field's direction."""
        if self.direction is not None:
            return self.direction.direction
        return None if self.guidance is None else self.guidance.flow

    @cached_property
    def field_query(self) -> FieldQuery:
        """The field as a :class:`~teleop_vf.field.query.FieldQuery` (built once), for single
        points (:meth:`FieldQuery.at`) and batches (:meth:`FieldQuery.many`)."""
        return FieldQuery.from_result(self)

    def query(self, x: Any) -> SurfaceSample:
        """The field at the 3-D point ``x`` near the surface: the nearest surface point, its
        normal and region, and the value, gradient and flow interpolated there."""
        return self.field_query.at(x)


def compute_field(
    cloud: PointCloud | np.ndarray,
    spec: FieldSpec | Mapping[str, Any] | str | Path,
    *,
    cache: SolverCache | None = None,
    name: str = "cloud",
) -> FieldResult:
    """Run the whole pipeline of ``spec`` on ``cloud`` (a :class:`PointCloud` or an (N, 3)
    array of points). ``spec`` is a :class:`FieldSpec`, the mapping a YAML spec holds, or the
    path of a YAML spec file. ``cache`` shares factorizations between fields of one cloud."""
    if not isinstance(cloud, PointCloud):
        cloud = PointCloud(np.asarray(cloud, dtype=np.float64))
    if isinstance(spec, (str, Path)):
        spec = load_spec(spec)
    elif not isinstance(spec, FieldSpec):
        spec = parse_spec(spec)
    cleaned, index = clean(
        cloud,
        voxel_size=spec.cleaning.voxel_size,
        outlier_neighbors=spec.cleaning.outlier_neighbors,
        outlier_std_ratio=spec.cleaning.outlier_std_ratio,
    )
    viewpoint = spec.viewpoint if spec.viewpoint is not None else cleaned.viewpoint
    # A voxel size is the spec's own choice of denoising: `auto` then leaves the points alone.
    method = spec.cleaning.denoise
    if method == "auto" and spec.cleaning.voxel_size is not None:
        method = "none"
    points, denoising = denoise(
        cleaned.points,
        None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64),
        method=method,
        neighbors=spec.cleaning.denoise_neighbors,
        passes=spec.cleaning.denoise_passes,
    )
    if denoising.method != "none":
        cleaned = PointCloud(points, cleaned.colors, cleaned.labels, cleaned.viewpoint)
    surface = build_surface(cleaned.points, viewpoint=viewpoint, name=name)
    seg = segment(cleaned, [(r.name, r.select) for r in spec.regions], normals=surface.normals)
    cache = cache if cache is not None else SolverCache()
    behaviour = guidance = distance = direction = orientation = None
    if spec.field == "direction":
        direction = direction_field(
            surface,
            seg,
            spec.directions,  # type: ignore[arg-type]
            method=spec.method,  # type: ignore[arg-type]
            heat_time_factor=spec.heat_time_factor,
            cache=cache,
        )
    elif spec.field == "orientation":
        orientation = _orientation(spec, cleaned, surface, seg, cache)
    elif spec.field == "distance":
        distance = geodesic_distance(
            surface, seg.region > 0, heat_time_factor=spec.heat_time_factor, cache=cache
        )
    elif spec.field == "guidance":
        guidance = guidance_field(
            surface, seg, spec.roles, heat_time_factor=spec.heat_time_factor, cache=cache
        )
    else:
        behaviour = behaviour_field(
            surface,
            seg,
            spec.values,
            method=spec.field,
            heat_time_factor=spec.heat_time_factor,
            fallback=spec.fallback,
            cache=cache,
        )
    return FieldResult(
        spec=spec,
        cloud=cleaned,
        source_index=index,
        surface=surface,
        segmentation=seg,
        boundary=region_boundaries(seg.region, surface.operator.weights),
        behaviour=behaviour,
        guidance=guidance,
        distance=distance,
        direction=direction,
        orientation=orientation,
        denoising=denoising,
    )


def _orientation(
    spec: FieldSpec,
    cloud: PointCloud,
    surface: Surface,
    segmentation: Segmentation,
    cache: SolverCache,
) -> OrientationField:
    """An orientation spec's field: its tilts toward its regions' directions, or toward the
    field of its ``tilt_direction`` spec computed on the same cleaned cloud (a direction field's
    direction and confidence, or a guidance flow with confidence 1 where it is not zero)."""
    common = {
        "method": spec.method,
        "heat_time_factor": spec.heat_time_factor,
        "cache": cache,
    }
    source = spec.tilt_direction
    if source is None:
        return orientation_field(
            surface, segmentation, spec.tilts, directions=spec.directions, **common
        )  # type: ignore[arg-type]
    seg = segment(cloud, [(r.name, r.select) for r in source.regions], normals=surface.normals)
    if source.field == "direction":
        d = direction_field(
            surface,
            seg,
            source.directions,  # type: ignore[arg-type]
            method=source.method,  # type: ignore[arg-type]
            heat_time_factor=source.heat_time_factor,
            cache=cache,
        )
        return orientation_field(
            surface,
            segmentation,
            spec.tilts,
            tilt_direction=d.direction,
            tilt_confidence=d.confidence,
            **common,  # type: ignore[arg-type]
        )
    g = guidance_field(
        surface, seg, source.roles, heat_time_factor=source.heat_time_factor, cache=cache
    )
    return orientation_field(surface, segmentation, spec.tilts, tilt_direction=g.flow, **common)  # type: ignore[arg-type]


def result_arrays(result: FieldResult) -> dict[str, np.ndarray]:
    """The per-point arrays of a result, by name (the NPZ and PLY layout of docs/field-spec.md)."""
    s = result.surface
    out: dict[str, np.ndarray] = {
        "points": s.points,
        "normals": s.normals,
        "region": result.segmentation.region,
        "boundary": result.boundary,
        "open_boundary": s.edge.mask,
        "value": result.value,
        "gradient": result.gradient,
        "source_index": result.source_index,
    }
    if result.cloud.colors is not None:
        out["colors"] = np.asarray(result.cloud.colors)
    if result.guidance is not None:
        g = result.guidance
        out["flow"] = g.flow
        out["flow_strength"] = g.strength
        out["obstacle_potential"] = g.obstacle_potential
        out["unreached"] = g.unreached
    if result.behaviour is not None:
        out["unconstrained"] = result.behaviour.unconstrained
    if result.direction is not None:
        d = result.direction
        out["direction"] = d.direction
        out["direction_confidence"] = d.confidence
        out["unreached"] = d.unreached
    if result.orientation is not None:
        o = result.orientation
        out["tool_axis"] = o.tool_axis
        out["tilt"] = o.tilt
        out["tilt_direction"] = o.tilt_direction
        out["tilt_confidence"] = o.tilt_confidence
        out["unconstrained"] = o.unconstrained
    if result.distance is not None:
        out["unreached"] = result.distance.unreached | ~np.isfinite(result.distance.distance)
        # Unreachable points: the largest finite distance marks them in files (no inf there).
        d = result.distance.distance
        out["value"] = np.where(np.isfinite(d), d, np.max(d[np.isfinite(d)], initial=0.0))
    return out


def value_colors(value: np.ndarray) -> np.ndarray:
    """Viridis-like colours (uint8) for a scalar field, for viewers that show vertex colours."""
    v = np.asarray(value, dtype=np.float64)
    finite = np.isfinite(v)
    lo, hi = (np.min(v[finite]), np.max(v[finite])) if finite.any() else (0.0, 1.0)
    t = np.clip((v - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    t = np.where(finite, t, 0.0)
    # Piecewise-linear viridis: dark purple → teal → yellow.
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]])
    x = t * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - i)[:, None]
    return np.round(stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


def write_result(result: FieldResult, path: str | Path) -> Path:
    """Write a result as .npz (arrays by name) or .ply (vertex properties, coloured by value);
    both say what denoising was applied (the NPZ's ``denoising`` string, a PLY comment)."""
    p = Path(path)
    arrays = result_arrays(result)
    suffix = p.suffix.lower()
    if suffix not in (".npz", ".ply"):
        raise CloudError(f"{p}: unsupported output format '{p.suffix}' (use .npz or .ply)")
    if p.parent and not p.parent.exists():
        raise CloudError(f"{p}: the folder {p.parent} does not exist")
    if suffix == ".npz":
        text = np.array(result.denoising.describe())
        np.savez(
            p, denoising=text, **arrays
        )  # uncompressed: zlib would cost more than the write (performance.md)
    else:
        props = {k: v for k, v in arrays.items() if k not in ("points", "colors")}
        props["region"] = props["region"].astype(np.int32)
        props["source_index"] = props["source_index"].astype(np.int32)
        write_cloud_ply(
            p,
            arrays["points"],
            colors=value_colors(arrays["value"]),
            comments=(f"denoising {result.denoising.describe()}",),
            **props,
        )
    return p
