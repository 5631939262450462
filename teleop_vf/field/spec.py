"""The field specification: which regions, selected how, with which behaviour, diffused how.

Read from YAML (the format: docs/field-spec.md); every problem is a :class:`SpecError`
naming the offending entry.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import yaml

from teleop_vf.errors import TeleopVFError
from teleop_vf.field.creases import check_crease_parameters
from teleop_vf.field.denoise import DENOISE_METHODS, PASSES, DenoiseMethod
from teleop_vf.field.regions import (
    COLOR_SPACES,
    BoxSelector,
    ColorSelector,
    CreaseSelector,
    IndexSelector,
    LabelSelector,
    Selector,
    SphereSelector,
)
from teleop_vf.field.vector_fields import DIFFUSIONS, MAX_TILT_DEG, Diffusion

#: What a spec diffuses (see :class:`FieldSpec`).
FieldKind = Literal["laplace", "heat", "guidance", "distance", "direction", "orientation"]
FIELD_KINDS: tuple[FieldKind, ...] = get_args(FieldKind)
#: A region's part in a guidance field.
Role = Literal["obstacle", "target"]
ROLES: tuple[Role, ...] = get_args(Role)
#: How a direction or orientation field interpolates by default (its ``diffusion``): by the
#: vector heat method for directions (local, robust to the curvature noise of a camera's cloud),
#: by the steady, smoothest interpolation for tool tilts (an axis that turns gradually).
DEFAULT_DIFFUSION: dict[str, Diffusion] = {"direction": "heat", "orientation": "laplace"}
#: The spec kinds a tilt direction can come from.
TILT_DIRECTION_KINDS = ("direction", "guidance")
#: Bounds of a spec's denoising support (neighbours) and passes.
MIN_NEIGHBORS, MAX_NEIGHBORS = 8, 128
MAX_PASSES = 5
#: Region keys of every kind, and the behaviour keys of each kind. The scalar kinds accept
#: both ``value`` and ``role`` (and use their own); the others take only their own.
_REGION_KEYS = {"name", "select", "color"}
_KIND_KEYS: dict[str, set[str]] = {
    "laplace": {"value"},
    "heat": {"value"},
    "guidance": {"role"},
    "distance": set(),
    "direction": {"direction"},
    "orientation": {"tilt_deg", "direction"},
}
_SCALAR_KEYS = {"value", "role"}
_BEHAVIOUR_KEYS = _SCALAR_KEYS | {"direction", "tilt_deg"}


class SpecError(TeleopVFError, ValueError):
    """A field specification that cannot be used."""


@dataclass(frozen=True)
class RegionSpec:
    """One region: its name, how its points are selected, and its behaviour (a value for
    laplace/heat fields, a role for guidance, a direction for direction fields, a tilt and
    optionally a direction for orientation fields), and optionally the colour (RGB 0–255) it is
    painted with on a simulated object. ``direction`` is a vector in the cloud's frame, projected
    onto each region point's tangent plane; ``tilt_deg`` the tool axis's angle from −n."""

    name: str
    select: Selector
    value: float | None = None
    role: Role | None = None
    color: tuple[float, float, float] | None = None
    direction: tuple[float, float, float] | None = None
    tilt_deg: float | None = None


@dataclass(frozen=True)
class CleaningSpec:
    """How a cloud is cleaned and denoised before the fields (docs/field-spec.md): ``denoise``
    ``auto`` measures the depth noise against the spacing and projects the points by moving
    least squares where it matters (:mod:`teleop_vf.field.denoise`); ``denoise_neighbors`` fixes
    the projection's support (None: chosen from the noise), ``denoise_passes`` its passes."""

    voxel_size: float | None = None
    outlier_neighbors: int | None = None
    outlier_std_ratio: float = 2.0
    denoise: DenoiseMethod = "auto"
    denoise_neighbors: int | None = None
    denoise_passes: int = PASSES


@dataclass(frozen=True)
class FieldSpec:
    """A field specification (docs/field-spec.md). ``diffusion`` is how a direction or
    orientation field interpolates (None: :data:`DEFAULT_DIFFUSION`); ``tilt_direction`` is the
    spec whose field gives an orientation field's tilt direction (a direction or guidance spec;
    None: the regions' own directions)."""

    regions: tuple[RegionSpec, ...]
    field: FieldKind = "laplace"
    heat_time_factor: float = 1.0
    fallback: float | None = None
    cleaning: CleaningSpec = CleaningSpec()
    viewpoint: tuple[float, float, float] | None = None
    diffusion: Diffusion | None = None
    tilt_direction: FieldSpec | None = None

    @property
    def values(self) -> list[float]:
        return [float(r.value) for r in self.regions]  # type: ignore[arg-type]

    @property
    def roles(self) -> list[str]:
        return [str(r.role) for r in self.regions]

    @property
    def directions(self) -> list[tuple[float, float, float] | None]:
        return [r.direction for r in self.regions]

    @property
    def tilts(self) -> list[float]:
        return [float(r.tilt_deg) for r in self.regions]  # type: ignore[arg-type]

    @property
    def method(self) -> Diffusion | None:
        """How a direction or orientation field interpolates (its ``diffusion`` or the kind's
        default); None for the other kinds."""
        return self.diffusion or DEFAULT_DIFFUSION.get(self.field)


def _number(x: Any, where: str, *, positive: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise SpecError(f"{where} must be a number, got {x!r}")
    v = float(x)
    if not math.isfinite(v):
        raise SpecError(f"{where} must be finite, got {x!r}")
    if positive and v <= 0:
        raise SpecError(f"{where} must be positive, got {x!r}")
    return v


def _count(x: Any, where: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 1:
        raise SpecError(f"{where} must be a positive integer, got {x!r}")
    return int(x)


def _vector(x: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(x, (list, tuple)) or len(x) != n:
        raise SpecError(f"{where} must be a list of {n} numbers, got {x!r}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(x))


def _direction(x: Any, where: str) -> tuple[float, float, float]:
    """A non-zero vector of 3 finite numbers."""
    v = _vector(x, 3, where)
    if not any(v):
        raise SpecError(f"{where} must not be zero, got {x!r}")
    return v  # type: ignore[return-value]


def _tilt(x: Any, where: str) -> float:
    v = _number(x, where)
    if not 0 <= v < MAX_TILT_DEG:
        raise SpecError(f"{where} must be in [0, {MAX_TILT_DEG:g}) degrees, got {x!r}")
    return v


def _selector(sel: Any, where: str) -> Selector:
    if not isinstance(sel, Mapping) or not sel:
        raise SpecError(f"{where}.select must be a mapping such as {{label: 1}}")
    keys = set(sel) - {"tol", "space"}
    if len(keys) != 1:
        raise SpecError(
            f"{where}.select needs exactly one of label, color, sphere, box, indices, crease; got "
            f"{sorted(sel)}"
        )
    (kind,) = keys
    arg = sel[kind]
    if kind == "label":
        if isinstance(arg, bool) or not isinstance(arg, int):
            raise SpecError(f"{where}.select.label must be an integer, got {arg!r}")
        return LabelSelector(int(arg))
    if kind == "color":
        space = sel.get("space", "rgb")
        if space not in COLOR_SPACES:
            raise SpecError(f"{where}.select.space must be rgb or chroma, got {space!r}")
        default_tol = 30.0 if space == "rgb" else 0.2
        tol = _number(sel.get("tol", default_tol), f"{where}.select.tol", positive=True)
        return ColorSelector(_vector(arg, 3, f"{where}.select.color"), tol, space)  # type: ignore[arg-type]
    if kind == "sphere":
        if not isinstance(arg, Mapping):
            raise SpecError(f"{where}.select.sphere must be {{center: [x, y, z], radius: r}}")
        return SphereSelector(
            _vector(arg.get("center"), 3, f"{where}.select.sphere.center"),  # type: ignore[arg-type]
            _number(arg.get("radius"), f"{where}.select.sphere.radius", positive=True),
        )
    if kind == "box":
        if not isinstance(arg, Mapping):
            raise SpecError(f"{where}.select.box must be {{min: [x, y, z], max: [x, y, z]}}")
        return BoxSelector(
            _vector(arg.get("min"), 3, f"{where}.select.box.min"),  # type: ignore[arg-type]
            _vector(arg.get("max"), 3, f"{where}.select.box.max"),  # type: ignore[arg-type]
        )
    if kind == "indices":
        if not isinstance(arg, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in arg
        ):
            raise SpecError(f"{where}.select.indices must be a list of integers")
        return IndexSelector(tuple(arg))
    if kind == "crease":
        return _crease(arg, f"{where}.select.crease")
    raise SpecError(
        f"{where}.select: unknown selector '{kind}' (use label, color, sphere, box, indices or "
        "crease)"
    )


def _crease(arg: Any, where: str) -> CreaseSelector:
    """``{tip_radius: r, tolerance: t, margin: m, clearance: c}``: r > 0, 0 ≤ t < r, m, c ≥ 0."""
    if not isinstance(arg, Mapping) or "tip_radius" not in arg:
        raise SpecError(f"{where} must be {{tip_radius: r, tolerance: t, margin: m, clearance: c}}")
    extra = set(arg) - {"tip_radius", "tolerance", "margin", "clearance"}
    if extra:
        raise SpecError(
            f"{where}: unknown key(s) {', '.join(sorted(map(str, extra)))} (use tip_radius, "
            "tolerance, margin, clearance)"
        )
    radius = _number(arg["tip_radius"], f"{where}.tip_radius")
    tolerance = _number(arg.get("tolerance", 0.001), f"{where}.tolerance")
    margin = _number(arg.get("margin", 0.0), f"{where}.margin")
    clearance = _number(arg.get("clearance", 0.0), f"{where}.clearance")
    try:
        check_crease_parameters(radius, tolerance, margin, clearance)
    except ValueError as e:
        raise SpecError(f"{where}.{e}") from None
    return CreaseSelector(radius, tolerance, margin, clearance)


def with_region(spec: FieldSpec, region: RegionSpec) -> FieldSpec:
    """``spec`` with ``region`` appended (its name must be new, its behaviour fit the field)."""
    if region.name in {r.name for r in spec.regions}:
        raise SpecError(f"region '{region.name}' is already in the spec")
    if spec.field == "guidance" and region.role not in ROLES:
        raise SpecError(f"region '{region.name}': guidance needs role obstacle or target")
    if spec.field in ("laplace", "heat") and region.value is None:
        raise SpecError(f"region '{region.name}': a {spec.field} field needs a value per region")
    if spec.field == "direction" and region.direction is None:
        raise SpecError(f"region '{region.name}': a direction field needs a direction per region")
    if spec.field == "orientation" and region.tilt_deg is None:
        raise SpecError(f"region '{region.name}': an orientation field needs tilt_deg per region")
    return dataclasses.replace(spec, regions=(*spec.regions, region))


def _tilt_direction(x: Any, base: Path | None) -> FieldSpec | None:
    """``regions`` (None: the regions' own directions) or ``{spec: PATH}``, PATH relative to
    ``base`` (the folder of the spec that names it; else the working folder): a direction or
    guidance spec."""
    if x is None or x == "regions":
        return None
    if not isinstance(x, Mapping) or set(x) != {"spec"} or not isinstance(x["spec"], str):
        raise SpecError(f"tilt_direction must be 'regions' or {{spec: FILE.yaml}}, got {x!r}")
    path = Path(x["spec"])
    if base is not None and not path.is_absolute():
        path = base / path
    try:
        other = load_spec(path)
    except SpecError as e:
        raise SpecError(f"tilt_direction: {e}") from None
    if other.field not in TILT_DIRECTION_KINDS:
        raise SpecError(
            f"tilt_direction: {path}: a direction or guidance spec is needed, got a "
            f"{other.field} field"
        )
    return other


def parse_spec(data: Any, base: str | Path | None = None) -> FieldSpec:
    """A :class:`FieldSpec` from the parsed YAML document; ``base`` is the folder that a
    ``tilt_direction`` spec's path is relative to (default: the working folder)."""
    if not isinstance(data, Mapping):
        raise SpecError("the spec must be a YAML mapping with 'regions' and 'field'")
    unknown = set(data) - {
        "regions",
        "field",
        "heat_time_factor",
        "fallback",
        "cleaning",
        "viewpoint",
        "diffusion",
        "tilt_direction",
    }
    if unknown:
        raise SpecError(f"unknown spec key(s): {', '.join(sorted(map(str, unknown)))}")
    kind = data.get("field", "laplace")
    if kind not in FIELD_KINDS:
        raise SpecError(
            f"unknown field kind {kind!r} (use laplace, heat, guidance, distance, direction or "
            "orientation)"
        )
    diffusion = data.get("diffusion")
    if diffusion is not None:
        if kind not in DEFAULT_DIFFUSION:
            raise SpecError(
                f"diffusion applies to direction and orientation fields, not to a {kind} field"
            )
        if diffusion not in DIFFUSIONS:
            raise SpecError(f"diffusion must be heat or laplace, got {diffusion!r}")
    if "tilt_direction" in data and kind != "orientation":
        raise SpecError(f"tilt_direction applies to orientation fields, not to a {kind} field")
    tilt_direction = _tilt_direction(
        data.get("tilt_direction"), None if base is None else Path(base)
    )
    kind_keys = _KIND_KEYS[kind]
    accepted = _REGION_KEYS | kind_keys | (set() if kind in DEFAULT_DIFFUSION else _SCALAR_KEYS)
    raw_regions = data.get("regions")
    if not isinstance(raw_regions, list) or not raw_regions:
        raise SpecError("the spec needs a non-empty list 'regions' (no Dirichlet region)")
    regions = []
    for i, r in enumerate(raw_regions):
        where = f"regions[{i}]"
        if not isinstance(r, Mapping):
            raise SpecError(f"{where} must be a mapping with name, select and value or role")
        name = r.get("name", f"region{i + 1}")
        if not isinstance(name, str) or not name:
            raise SpecError(f"{where}.name must be a non-empty string")
        where = f"region '{name}'"
        extra = set(r) - accepted
        if extra & _BEHAVIOUR_KEYS:
            raise SpecError(
                f"{where}: a {kind} field takes no {', '.join(sorted(map(str, extra)))} "
                f"(its regions take {', '.join(sorted(kind_keys)) or 'no behaviour'})"
            )
        if extra:
            raise SpecError(f"{where}: unknown key(s) {', '.join(sorted(map(str, extra)))}")
        sel = _selector(r.get("select"), where)
        color = None if r.get("color") is None else _vector(r["color"], 3, f"{where}.color")
        if color is not None and not all(0 <= c <= 255 for c in color):
            raise SpecError(f"{where}.color must be RGB in 0–255, got {r['color']!r}")
        if kind == "distance":
            regions.append(RegionSpec(name, sel, color=color))  # type: ignore[arg-type]
        elif kind == "direction":
            if "direction" not in r:
                raise SpecError(f"{where}: a direction field needs a direction per region")
            direction = _direction(r["direction"], f"{where}.direction")
            regions.append(RegionSpec(name, sel, color=color, direction=direction))  # type: ignore[arg-type]
        elif kind == "orientation":
            if "tilt_deg" not in r:
                raise SpecError(f"{where}: an orientation field needs tilt_deg per region")
            tilt = _tilt(r["tilt_deg"], f"{where}.tilt_deg")
            direction = None
            if "direction" in r:
                if tilt_direction is not None:
                    raise SpecError(
                        f"{where}: a direction here and a tilt_direction spec are ambiguous "
                        "(give one of them)"
                    )
                direction = _direction(r["direction"], f"{where}.direction")
            elif tilt > 0 and tilt_direction is None:
                raise SpecError(
                    f"{where}: a tilted region needs a direction to tilt toward (or give the "
                    "spec a tilt_direction)"
                )
            regions.append(
                RegionSpec(name, sel, color=color, direction=direction, tilt_deg=tilt)  # type: ignore[arg-type]
            )
        elif kind == "guidance":
            role = r.get("role")
            if role not in ROLES:
                raise SpecError(f"{where}: guidance needs role obstacle or target, got {role!r}")
            regions.append(RegionSpec(name, sel, role=role, color=color))  # type: ignore[arg-type]
        else:
            if "value" not in r:
                raise SpecError(f"{where}: a {kind} field needs a value per region")
            value = _number(r["value"], f"{where}.value")
            regions.append(RegionSpec(name, sel, value=value, color=color))  # type: ignore[arg-type]
    names = [r.name for r in regions]
    if len(set(names)) != len(names):
        raise SpecError("region names must be unique")
    if kind == "guidance" and not any(r.role == "target" for r in regions):
        raise SpecError("guidance needs at least one region with role target (no Dirichlet region)")
    cleaning = _cleaning(data.get("cleaning") or {})
    viewpoint = (
        None if data.get("viewpoint") is None else _vector(data["viewpoint"], 3, "viewpoint")
    )
    if tilt_direction is not None and (
        tilt_direction.cleaning != cleaning or tilt_direction.viewpoint != viewpoint
    ):
        raise SpecError(
            "tilt_direction: its spec's cleaning and viewpoint must be this spec's (both fields "
            "are computed on one cleaned cloud)"
        )
    return FieldSpec(
        regions=tuple(regions),
        field=kind,
        heat_time_factor=_number(
            data.get("heat_time_factor", 1.0), "heat_time_factor", positive=True
        ),
        fallback=None if data.get("fallback") is None else _number(data["fallback"], "fallback"),
        cleaning=cleaning,
        viewpoint=viewpoint,  # type: ignore[arg-type]
        diffusion=diffusion,
        tilt_direction=tilt_direction,
    )


_CLEANING_KEYS = (
    "voxel_size",
    "outlier_neighbors",
    "outlier_std_ratio",
    "denoise",
    "denoise_neighbors",
    "denoise_passes",
)


def _cleaning(c: Any) -> CleaningSpec:
    if not isinstance(c, Mapping) or set(c) - set(_CLEANING_KEYS):
        raise SpecError(f"cleaning takes {', '.join(_CLEANING_KEYS[:-1])} and {_CLEANING_KEYS[-1]}")
    denoise = c.get("denoise", "auto")
    if denoise is False:  # YAML reads a bare `none`/`off` as a string, `no`/`false` as False
        denoise = "none"
    if denoise not in DENOISE_METHODS:
        raise SpecError(
            f"cleaning.denoise must be one of {', '.join(DENOISE_METHODS)}, got {denoise!r}"
        )
    neighbors = c.get("denoise_neighbors")
    if neighbors is not None:
        neighbors = _count(neighbors, "cleaning.denoise_neighbors")
        if not MIN_NEIGHBORS <= neighbors <= MAX_NEIGHBORS:
            raise SpecError(
                f"cleaning.denoise_neighbors must be in {MIN_NEIGHBORS}..{MAX_NEIGHBORS}, "
                f"got {neighbors}"
            )
    passes = _count(c.get("denoise_passes", PASSES), "cleaning.denoise_passes")
    if passes > MAX_PASSES:
        raise SpecError(f"cleaning.denoise_passes must be at most {MAX_PASSES}, got {passes}")
    if denoise == "none" and (neighbors is not None or "denoise_passes" in c):
        raise SpecError("cleaning: denoise_neighbors and denoise_passes need denoise auto or mls")
    return CleaningSpec(
        voxel_size=None
        if c.get("voxel_size") is None
        else _number(c["voxel_size"], "cleaning.voxel_size", positive=True),
        outlier_neighbors=None
        if c.get("outlier_neighbors") is None
        else _count(c["outlier_neighbors"], "cleaning.outlier_neighbors"),
        outlier_std_ratio=_number(
            c.get("outlier_std_ratio", 2.0), "cleaning.outlier_std_ratio", positive=True
        ),
        denoise=denoise,
        denoise_neighbors=neighbors,
        denoise_passes=passes,
    )


class _Loader(yaml.SafeLoader):
    """YAML 1.1 reads ``1e3`` as a string; numbers in a spec are numbers."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def load_spec(path: str | Path) -> FieldSpec:
    """Read and validate a YAML field specification."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise SpecError(f"{p}: no such spec file") from None
    except OSError as e:
        raise SpecError(f"{p}: cannot read spec ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise SpecError(f"{p}: not a text file (the spec must be UTF-8 YAML)") from None
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or "malformed YAML"
        raise SpecError(f"{p}: malformed YAML{at}: {problem}") from None
    try:
        return parse_spec(data, base=p.parent)
    except SpecError as e:
        raise SpecError(f"{p}: {e}") from None
