"""Point clouds: reading, writing, cleaning, normals, spacing and connectivity.

A :class:`PointCloud` is an immutable value (its arrays are read-only), so it can be handed across
threads. Everything a user can get wrong with a file raises :class:`CloudError` with one line that
names the file and the problem.
"""

from __future__ import annotations

import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from teleop_vf.field.neighbors import Neighbors, knn

__all__ = [
    "CloudError",
    "PointCloud",
    "clean",
    "connected_components",
    "estimate_normals",
    "local_spacing",
    "mean_spacing",
    "read_cloud",
    "surface_rank_check",
    "write_cloud_ply",
]

SUPPORTED_FORMATS = (".ply", ".pcd", ".xyz", ".npz")

# Property names accepted for colours and labels, in order of preference.
_COLOR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)
_LABEL_NAMES = ("label", "labels", "class", "scalar_label")


class CloudError(ValueError):
    """A point cloud that cannot be used, with one line naming the file and the problem."""


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _owned(value: object, dtype: type) -> np.ndarray:
    """A read-only array of ``dtype`` that nobody else can write; copies unless it already is."""
    if (
        isinstance(value, np.ndarray)
        and value.dtype == dtype
        and not value.flags.writeable
        and value.flags.owndata  # a read-only view could still change through its base
    ):
        return value
    return _readonly(np.array(value, dtype=dtype, copy=True))


@dataclass(frozen=True)
class PointCloud:
    """Points with optional per-point colours and labels, and the camera position if known.

    ``points`` (N, 3) float64 (may hold non-finite rows until :func:`clean`), ``colors`` (N, 3)
    uint8, ``labels`` (N,) int64, ``viewpoint`` (3,) float64. All arrays are read-only.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    labels: np.ndarray | None = None
    viewpoint: np.ndarray | None = None

    def __post_init__(self) -> None:
        points = _owned(self.points, np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise CloudError(f"PointCloud: points have shape {points.shape}, expected (N, 3)")
        n = len(points)
        object.__setattr__(self, "points", points)
        if self.colors is not None:
            colors = np.asarray(self.colors)
            if colors.shape != (n, 3):
                raise CloudError(f"PointCloud: colors have shape {colors.shape}, expected ({n}, 3)")
            if colors.dtype != np.uint8:
                if colors.dtype.kind not in "iu" or (
                    colors.size and (colors.min() < 0 or colors.max() > 255)
                ):
                    raise CloudError(
                        f"PointCloud: colors must be integers in 0..255, got {colors.dtype}"
                    )
            object.__setattr__(self, "colors", _owned(colors, np.uint8))
        if self.labels is not None:
            labels = np.asarray(self.labels)
            if labels.shape != (n,):
                raise CloudError(f"PointCloud: labels have shape {labels.shape}, expected ({n},)")
            if labels.dtype.kind not in "iub":
                raise CloudError(f"PointCloud: labels must be integers, got {labels.dtype}")
            object.__setattr__(self, "labels", _owned(labels, np.int64))
        if self.viewpoint is not None:
            viewpoint = _owned(self.viewpoint, np.float64)
            if viewpoint.shape != (3,) or not np.isfinite(viewpoint).all():
                raise CloudError(f"PointCloud: viewpoint must be 3 finite numbers, got {viewpoint}")
            object.__setattr__(self, "viewpoint", viewpoint)

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, mask_or_index: np.ndarray) -> PointCloud:
        """The cloud restricted to a boolean mask (N,) or an integer index array, same viewpoint."""
        selector = np.asarray(mask_or_index)
        if selector.dtype == bool:
            if selector.shape != (len(self),):
                raise CloudError(
                    f"PointCloud.subset: mask has shape {selector.shape}, expected ({len(self)},)"
                )
        elif selector.dtype.kind in "iu":
            selector = selector.astype(np.int64, copy=False).reshape(-1)
        else:
            raise CloudError("PointCloud.subset: expected a boolean mask or integer index array")
        return PointCloud(
            points=self.points[selector],
            colors=None if self.colors is None else self.colors[selector],
            labels=None if self.labels is None else self.labels[selector],
            viewpoint=self.viewpoint,
        )


# ----------------------------------------------------------------------------------------------
# Reading and writing


def _colors_to_uint8(colors: np.ndarray, name: str) -> np.ndarray:
    """Colours as uint8: integers 0–255 kept, floats with max ≤ 1 scaled by 255, else rounded."""
    colors = np.asarray(colors)
    if colors.dtype == np.uint8:
        return colors
    if colors.dtype.kind == "b":
        return colors.astype(np.uint8) * 255
    if colors.dtype.kind not in "iuf":
        raise CloudError(f"{name}: colours have non-numeric type {colors.dtype}")
    values = colors.astype(np.float64)
    if values.size == 0:
        return values.astype(np.uint8)
    if not np.isfinite(values).all():
        raise CloudError(f"{name}: colours contain non-finite values")
    if colors.dtype.kind == "f" and values.max() <= 1.0:
        values = values * 255.0
    if values.min() < 0 or values.max() > 255:
        raise CloudError(
            f"{name}: colours span {values.min():g}..{values.max():g}, expected 0..255 or 0..1"
        )
    return np.rint(values).astype(np.uint8)


def _labels_to_int64(labels: np.ndarray, name: str) -> np.ndarray:
    """Integer labels as int64; float-typed labels are accepted when every value is integral."""
    labels = np.asarray(labels).reshape(-1)
    if labels.dtype.kind in "iub":
        return labels.astype(np.int64)
    if labels.dtype.kind == "f":
        if not np.isfinite(labels).all() or not np.array_equal(labels, np.rint(labels)):
            raise CloudError(f"{name}: labels are not all integers")
        return labels.astype(np.int64)
    raise CloudError(f"{name}: labels have non-numeric type {labels.dtype}")


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text if text else type(error).__name__


def _finished(cloud: PointCloud, name: str) -> PointCloud:
    """Refuse clouds that have no points or no finite point."""
    n = len(cloud)
    if n == 0:
        raise CloudError(f"{name}: no points")
    if not np.isfinite(cloud.points).all(axis=1).any():
        raise CloudError(f"{name}: all {n} points are non-finite")
    return cloud


def _read_ply(path: Path, name: str) -> PointCloud:
    from plyfile import PlyData

    try:
        with open(path, "rb") as stream:
            if stream.read(3) != b"ply":
                raise CloudError(f"{name}: not a PLY file (it does not start with 'ply')")
            stream.seek(0)
            data = PlyData.read(stream, mmap=False)
    except CloudError:
        raise
    except Exception as error:  # plyfile raises many types for corrupt input
        raise CloudError(f"{name}: not a readable PLY file ({_one_line(error)})") from None
    if "vertex" not in data:
        raise CloudError(f"{name}: PLY file has no 'vertex' element")
    vertex = data["vertex"].data
    fields = vertex.dtype.names or ()
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise CloudError(f"{name}: PLY vertices lack the {'/'.join(missing)} coordinate")
    points = np.column_stack([np.asarray(vertex[axis], dtype=np.float64) for axis in "xyz"])
    colors = None
    for channels in _COLOR_NAMES:
        if all(channel in fields for channel in channels):
            colors = _colors_to_uint8(np.column_stack([vertex[c] for c in channels]), name)
            break
    labels = None
    for label_name in _LABEL_NAMES:
        if label_name in fields:
            labels = _labels_to_int64(vertex[label_name], name)
            break
    viewpoint = None
    for comment in list(data.comments) + list(data.obj_info):
        words = comment.split()
        if len(words) == 4 and words[0].lower() == "viewpoint":
            try:
                viewpoint = np.array([float(w) for w in words[1:]])
            except ValueError:
                raise CloudError(f"{name}: malformed comment '{comment}'") from None
    return _finished(PointCloud(points, colors, labels, viewpoint), name)


def _pcd_header_words(path: Path) -> list[list[bytes]]:
    with open(path, "rb") as stream:
        return [raw.split() for raw in stream.read(4096).split(b"\n")]


def _pcd_viewpoint(path: Path) -> np.ndarray | None:
    """The translation of a PCD header's VIEWPOINT, unless it is the default origin."""
    for words in _pcd_header_words(path):
        if words[:1] == [b"DATA"]:
            break
        if words[:1] == [b"VIEWPOINT"] and len(words) >= 4:
            try:
                translation = np.array([float(w) for w in words[1:4]])
            except ValueError:
                return None
            return translation if np.any(translation != 0) else None
    return None


def _read_pcd(path: Path, name: str) -> PointCloud:
    import open3d as o3d

    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.t.io.read_point_cloud(
                str(path), remove_nan_points=False, remove_infinite_points=False
            )
    except Exception as error:
        raise CloudError(f"{name}: not a readable PCD file ({_one_line(error)})") from None
    attributes = cloud.point
    if "positions" not in attributes or len(attributes["positions"]) == 0:
        header = _pcd_header_words(path)
        if any(words[:2] == [b"POINTS", b"0"] for words in header):
            raise CloudError(f"{name}: no points")
        if not any(words[:1] == [b"FIELDS"] for words in header):
            raise CloudError(f"{name}: not a PCD file (no FIELDS line in its header)")
        raise CloudError(f"{name}: not a readable PCD file (open3d could not parse it)")
    points = attributes["positions"].numpy().astype(np.float64)
    colors = None
    if "colors" in attributes:
        colors = _colors_to_uint8(attributes["colors"].numpy(), name)
    labels = None
    for label_name in _LABEL_NAMES:
        if label_name in attributes:
            labels = _labels_to_int64(attributes[label_name].numpy(), name)
            break
    return _finished(PointCloud(points, colors, labels, _pcd_viewpoint(path)), name)


def _read_xyz(path: Path, name: str) -> PointCloud:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(path, comments="#", dtype=np.float64, ndmin=2, encoding="utf-8")
    except UnicodeDecodeError:
        raise CloudError(f"{name}: not a readable XYZ file (not UTF-8 text)") from None
    except ValueError as error:
        reason = _one_line(error).split("; use `usecols`")[0]  # numpy's hint does not apply
        raise CloudError(f"{name}: not a readable XYZ file ({reason})") from None
    if table.size == 0:
        raise CloudError(f"{name}: no points")
    if table.shape[1] not in (3, 6):
        raise CloudError(
            f"{name}: XYZ rows have {table.shape[1]} columns, expected 3 (x y z) or 6 (x y z r g b)"
        )
    colors = None
    if table.shape[1] == 6:
        colors = _colors_to_uint8(table[:, 3:], name)  # 0..255 as written, or 0..1 floats
    return _finished(PointCloud(table[:, :3], colors), name)


def _read_npz(path: Path, name: str) -> PointCloud:
    with open(path, "rb") as stream:
        if stream.read(4) != b"PK\x03\x04":
            raise CloudError(f"{name}: not an NPZ file (not a zip archive)")
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise CloudError(f"{name}: not a readable NPZ file ({_one_line(error)})") from None
    with archive:
        try:
            arrays = {key: archive[key] for key in archive.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise CloudError(f"{name}: corrupt NPZ archive ({_one_line(error)})") from None
    if "points" not in arrays:
        found = ", ".join(sorted(arrays)) or "nothing"
        raise CloudError(f"{name}: no 'points' array (found {found})")
    points = arrays["points"]
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "iuf":
        raise CloudError(f"{name}: 'points' has shape {points.shape}, expected (N, 3) numbers")
    n = len(points)
    colors = arrays.get("colors")
    if colors is not None:
        if colors.shape != (n, 3):
            raise CloudError(f"{name}: 'colors' has shape {colors.shape}, expected ({n}, 3)")
        colors = _colors_to_uint8(colors, name)
    labels = arrays.get("labels")
    if labels is not None:
        if labels.shape not in ((n,), (n, 1)):
            raise CloudError(f"{name}: 'labels' has shape {labels.shape}, expected ({n},)")
        labels = _labels_to_int64(labels, name)
    viewpoint = arrays.get("viewpoint")
    if viewpoint is not None:
        viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
        if viewpoint.shape != (3,) or not np.isfinite(viewpoint).all():
            raise CloudError(f"{name}: 'viewpoint' must be 3 finite numbers")
    return _finished(PointCloud(points, colors, labels, viewpoint), name)


_READERS = {".ply": _read_ply, ".pcd": _read_pcd, ".xyz": _read_xyz, ".npz": _read_npz}


def read_cloud(path: str | Path) -> PointCloud:
    """Read a point cloud from PLY (ASCII or binary), PCD, XYZ text or NPZ, chosen by extension.

    Non-finite rows are kept (see :func:`clean`); a file without points, or without a single
    finite point, is refused.
    """
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise CloudError(f"{name}: no such file")
    if path.is_dir():
        raise CloudError(f"{name}: is a directory, not a cloud file")
    suffix = path.suffix.lower()
    reader = _READERS.get(suffix)
    if reader is None:
        shown = suffix if suffix else "(no extension)"
        raise CloudError(
            f"{name}: unsupported cloud format '{shown}' (use .ply, .pcd, .xyz or .npz)"
        )
    try:
        if path.stat().st_size == 0:
            raise CloudError(f"{name}: empty file, no points")
        return reader(path, name)
    except PermissionError:
        raise CloudError(f"{name}: permission denied") from None
    except OSError as error:
        raise CloudError(f"{name}: cannot read ({_one_line(error)})") from None


def _ply_scalar(values: np.ndarray, prop: str, double: bool) -> tuple[np.ndarray, str]:
    """A PLY-compatible scalar column: float → f4 (f8 if double), bool/uint8 → u1, ints → i4."""
    kind = values.dtype.kind
    if kind == "b" or values.dtype == np.uint8:
        return values.astype(np.uint8), "u1"
    if kind in "iu":
        if values.size and (values.min() < -(2**31) or values.max() > 2**31 - 1):
            raise CloudError(f"write_cloud_ply: property '{prop}' does not fit in int32")
        return values.astype(np.int32), "i4"
    if kind == "f":
        return (values.astype(np.float64), "f8") if double else (values.astype(np.float32), "f4")
    raise CloudError(f"write_cloud_ply: property '{prop}' has unsupported type {values.dtype}")


def write_cloud_ply(
    path: str | Path,
    points: np.ndarray,
    *,
    viewpoint: np.ndarray | None = None,
    double: bool = False,
    **vertex_properties: np.ndarray | None,
) -> None:
    """Write a binary little-endian PLY with per-vertex properties, for MeshLab or CloudCompare.

    Each property is (N,) — float, int, uint8 or bool (stored as uchar) — or (N, 3), split into
    ``<name>_x/_y/_z``; ``colors`` becomes ``red/green/blue`` uchar. ``None`` values are skipped.
    Coordinates and floats are float32 unless ``double``. ``viewpoint`` is kept as a
    ``comment viewpoint x y z`` line, which :func:`read_cloud` understands.
    """
    from plyfile import PlyData, PlyElement

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudError(f"write_cloud_ply: points have shape {points.shape}, expected (N, 3)")
    n = len(points)
    coord = "f8" if double else "f4"
    columns: list[tuple[str, np.ndarray, str]] = [
        (axis, points[:, i].astype(coord), coord) for i, axis in enumerate("xyz")
    ]
    for prop, value in vertex_properties.items():
        if value is None:
            continue
        value = np.asarray(value)
        if value.ndim == 0 or len(value) != n:
            raise CloudError(f"write_cloud_ply: property '{prop}' does not have {n} rows")
        if prop == "colors":
            if value.shape != (n, 3):
                raise CloudError(f"write_cloud_ply: colors have shape {value.shape}, need ({n}, 3)")
            rgb = _colors_to_uint8(value, "write_cloud_ply")
            columns += [(c, rgb[:, i], "u1") for i, c in enumerate(("red", "green", "blue"))]
        elif value.shape == (n,):
            columns.append((prop, *_ply_scalar(value, prop, double)))
        elif value.shape == (n, 3):
            for i, axis in enumerate("xyz"):
                columns.append((f"{prop}_{axis}", *_ply_scalar(value[:, i], prop, double)))
        else:
            raise CloudError(
                f"write_cloud_ply: property '{prop}' has shape {value.shape}, need ({n},) or ({n}, 3)"
            )
    names = [column[0] for column in columns]
    if len(set(names)) != len(names):
        raise CloudError(f"write_cloud_ply: duplicate property names in {names}")
    table = np.empty(n, dtype=[(col, "<" + dtype) for col, _, dtype in columns])
    for col, values, _ in columns:
        table[col] = values
    comments = []
    if viewpoint is not None:
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
        if vp.shape != (3,) or not np.isfinite(vp).all():
            raise CloudError("write_cloud_ply: viewpoint must be 3 finite numbers")
        comments.append("viewpoint " + " ".join(repr(float(v)) for v in vp))
    element = PlyElement.describe(table, "vertex")
    PlyData([element], text=False, byte_order="<", comments=comments).write(str(path))


# ----------------------------------------------------------------------------------------------
# Cleaning


def _unique_rows_first(rows: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each distinct row of finite (N, 3) coordinates, in
    input order: one pass over an open-addressing hash table of the rows' bit patterns (−0.0
    taken as 0.0), linear in N where a sort of the rows is N log N."""
    bits = (np.ascontiguousarray(rows, dtype=np.float64) + 0.0).view(np.int64)
    return np.flatnonzero(_first_of_rows(bits))


@numba.njit(cache=True)
def _first_of_rows(bits):  # pragma: no cover - compiled
    """Whether each row of ``bits`` (N, 3) is the first with its value."""
    n = bits.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    table = np.full(size, -1, np.int64)
    mask = np.uint64(size - 1)
    first = np.zeros(n, np.bool_)
    for i in range(n):
        h = np.uint64(0x9E3779B97F4A7C15)
        for c in range(3):
            h = (h ^ np.uint64(bits[i, c])) * np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(31)
        slot = h & mask
        while True:
            j = table[slot]
            if j < 0:
                table[slot] = i
                first[i] = True
                break
            if bits[j, 0] == bits[i, 0] and bits[j, 1] == bits[i, 1] and bits[j, 2] == bits[i, 2]:
                break
            slot = (slot + np.uint64(1)) & mask
    return first


def _voxel_groups(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, int]:
    """The voxel number (0..V-1) of each point on a grid of cubes of side ``voxel_size``."""
    cells = np.floor((points - points.min(axis=0)) / voxel_size).astype(np.int64)
    extent = cells.max(axis=0) + 1
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2.0**62:
        key = cells[:, 0] + extent[0] * (cells[:, 1] + extent[1] * cells[:, 2])
        _, group = np.unique(key, return_inverse=True)
    else:
        _, group = np.unique(cells, axis=0, return_inverse=True)
    group = group.reshape(-1)
    return group, int(group.max()) + 1


def _first_per_group(group: np.ndarray, *order_keys: np.ndarray) -> np.ndarray:
    """For each group, the index of the element that sorts first by ``order_keys`` (primary last)."""
    order = np.lexsort((*order_keys, group))
    starts = np.flatnonzero(np.r_[True, group[order][1:] != group[order][:-1]])
    return order[starts]


def _majority(group: np.ndarray, n_groups: int, labels: np.ndarray) -> np.ndarray:
    """The most frequent label of each group; ties go to the smallest label."""
    values, code = np.unique(labels, return_inverse=True)
    key = group.astype(np.int64) * len(values) + code.reshape(-1)
    pairs, counts = np.unique(key, return_counts=True)
    pair_group = pairs // len(values)
    pair_code = pairs % len(values)
    best = _first_per_group(pair_group, pair_code, -counts)
    result = np.empty(n_groups, dtype=np.int64)
    result[pair_group[best]] = values[pair_code[best]]
    return result


def _voxel_downsample(cloud: PointCloud, voxel_size: float) -> tuple[PointCloud, np.ndarray]:
    points = cloud.points
    group, n_groups = _voxel_groups(points, voxel_size)
    counts = np.bincount(group, minlength=n_groups).astype(np.float64)
    means = np.column_stack(
        [np.bincount(group, weights=points[:, i], minlength=n_groups) / counts for i in range(3)]
    )
    # The representative is the input point closest to its voxel's mean.
    offset = np.einsum("ij,ij->i", points - means[group], points - means[group])
    representative = _first_per_group(group, offset)
    colors = None
    if cloud.colors is not None:
        channels = cloud.colors.astype(np.float64)
        colors = np.column_stack(
            [
                np.bincount(group, weights=channels[:, i], minlength=n_groups) / counts
                for i in range(3)
            ]
        )
        colors = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
    labels = None if cloud.labels is None else _majority(group, n_groups, cloud.labels)
    return PointCloud(means, colors, labels, cloud.viewpoint), representative


def _statistical_inliers(points: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """Mask of points whose mean distance to their ``k`` nearest is ≤ mean + std_ratio·std."""
    if len(points) < 2:
        return np.ones(len(points), dtype=bool)
    mean_distance = knn(points, k).distance.mean(axis=1)
    threshold = mean_distance.mean() + std_ratio * mean_distance.std()
    return mean_distance <= threshold


def clean(
    cloud: PointCloud,
    *,
    voxel_size: float | None = None,
    outlier_neighbors: int | None = None,
    outlier_std_ratio: float = 2.0,
) -> tuple[PointCloud, np.ndarray]:
    """Drop non-finite and duplicate points, then optionally voxel-downsample and drop outliers.

    Duplicates keep their first occurrence. A voxel becomes the mean of its points (colours
    averaged, labels by majority). Statistical outlier removal drops points whose mean distance to
    their ``outlier_neighbors`` nearest exceeds the cloud's mean of that by ``outlier_std_ratio``
    standard deviations. Returns the cleaned cloud and, for each of its points, the index of the
    input point it comes from (for a voxel: the input point nearest to the voxel's mean).
    """
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise CloudError(f"clean: voxel_size must be a positive number, got {voxel_size}")
    if outlier_neighbors is not None and outlier_neighbors < 1:
        raise CloudError(f"clean: outlier_neighbors must be at least 1, got {outlier_neighbors}")
    n = len(cloud)
    if n == 0:
        raise CloudError("cloud: no points")
    finite = np.flatnonzero(np.isfinite(cloud.points).all(axis=1))
    if len(finite) == 0:
        raise CloudError(f"cloud: all {n} points are non-finite")
    index = finite[_unique_rows_first(cloud.points[finite])]
    result = cloud.subset(index)
    if voxel_size is not None:
        result, representative = _voxel_downsample(result, float(voxel_size))
        index = index[representative]
    if outlier_neighbors is not None:
        keep = _statistical_inliers(result.points, int(outlier_neighbors), outlier_std_ratio)
        result = result.subset(keep)
        index = index[keep]
    return result, index


# ----------------------------------------------------------------------------------------------
# Geometry on the kNN graph


def surface_rank_check(points: np.ndarray, *, name: str = "cloud") -> None:
    """Refuse clouds that cannot carry a surface: fewer than 4 points, or all on one line.

    Non-finite rows are ignored. Exactly planar clouds pass.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 4:
        raise CloudError(f"{name}: {len(points)} finite points, fewer than 4 points: no surface")
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if singular[0] == 0:
        raise CloudError(f"{name}: all {len(points)} points coincide: no surface")
    if singular[1] < 1e-9 * singular[0]:
        raise CloudError(f"{name}: points lie on a line: no surface")


def local_spacing(neighbors: Neighbors, k: int = 6) -> np.ndarray:
    """Per point, the mean distance to its ``k`` nearest neighbours (N,)."""
    return neighbors.first(k).distance.mean(axis=1)


def mean_spacing(neighbors: Neighbors, k: int = 6) -> float:
    """h: the mean distance between neighbouring points (over each point's ``k`` nearest).

    This is the h of the diffusion time t_D = h² recommended for the heat method.
    """
    return float(neighbors.first(k).distance.mean())


def connected_components(
    neighbors: Neighbors, n: int, *, max_edge_factor: float | None = 3.0
) -> tuple[int, np.ndarray]:
    """Components of the symmetric kNN graph, numbered by decreasing size (0 is the largest;
    equal sizes by their lowest-numbered point), by a compiled union-find over the edges.

    An edge longer than ``max_edge_factor`` times the larger local spacing (mean distance to the 6
    nearest) of its two endpoints is cut, so pieces of a scan that kNN bridges stay apart.
    """
    if neighbors.index.shape[0] != n:
        raise CloudError(
            f"connected_components: {neighbors.index.shape[0]} neighbour rows, not {n}"
        )
    spacing = local_spacing(neighbors, min(6, neighbors.k))
    factor = np.inf if max_edge_factor is None else float(max_edge_factor)
    labels, count = _union_components(
        np.ascontiguousarray(neighbors.index, dtype=np.int64),
        np.ascontiguousarray(neighbors.distance, dtype=np.float64),
        spacing,
        factor,
    )
    sizes = np.bincount(labels, minlength=count)
    rank = np.empty(count, dtype=np.int64)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(count)
    return int(count), rank[labels]


@numba.njit(cache=True)
def _union_components(index, distance, spacing, factor):  # pragma: no cover - compiled
    """Union-find (by size, with path halving) over the kNN edges no longer than ``factor``
    times the larger spacing of their ends; labels in the order of each set's lowest node."""
    n, k = index.shape
    parent = np.arange(n)
    size = np.ones(n, np.int64)
    for i in range(n):
        for j in range(k):
            q = index[i, j]
            if not distance[i, j] <= factor * max(spacing[i], spacing[q]):
                continue
            a = i
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            b = q
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a == b:
                continue
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
    labels = np.empty(n, np.int64)
    label = np.full(n, -1, np.int64)
    count = 0
    for x in range(n):
        r = x
        while parent[r] != r:
            r = parent[r]
        if label[r] < 0:
            label[r] = count
            count += 1
        labels[x] = label[r]
    return labels, count


#: Neighbours whose edges the orientation's spanning tree may use.
ORIENT_NEIGHBORS = 8


def _pca_normals(points: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Unit normals: smallest-eigenvalue eigenvector of each point's neighbourhood covariance."""
    return _pca_kernel(
        np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(index, dtype=np.int64)
    )


@numba.njit(cache=True)
def _jacobi_smallest(a: np.ndarray, v: np.ndarray) -> int:  # pragma: no cover - compiled
    """Cyclic Jacobi rotations on the symmetric 3×3 ``a`` (overwritten by its eigenvalues on
    the diagonal) accumulating the eigenvectors in ``v``; returns the column of the smallest
    eigenvalue (Golub & Van Loan, "Matrix Computations", §8.5)."""
    for r in range(3):
        for c in range(3):
            v[r, c] = 1.0 if r == c else 0.0
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        scale = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-36 * scale or off == 0.0:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            if abs(theta) > 1e150:
                t = 0.5 / theta
            else:
                t = np.sign(theta) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta == 0.0:
                    t = 1.0
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # columns p, q of a·P
                akp = a[k, p]
                akq = a[k, q]
                a[k, p] = c * akp - s * akq
                a[k, q] = s * akp + c * akq
            for k in range(3):  # rows p, q of Pᵀ·a
                apk = a[p, k]
                aqk = a[q, k]
                a[p, k] = c * apk - s * aqk
                a[q, k] = s * apk + c * aqk
            a[p, q] = 0.0
            a[q, p] = 0.0
            for k in range(3):
                vkp = v[k, p]
                vkq = v[k, q]
                v[k, p] = c * vkp - s * vkq
                v[k, q] = s * vkp + c * vkq
    best = 0
    for r in range(1, 3):
        if a[r, r] < a[best, best]:
            best = r
    return best


@numba.njit(cache=True, parallel=True)
def _pca_kernel(points: np.ndarray, index: np.ndarray) -> np.ndarray:  # pragma: no cover
    """Per point, the covariance of the point and its neighbours and its smallest eigenvector
    (PCA normals, Hoppe et al. 1992), in chunks with their own 3×3 scratch matrices."""
    n, k = index.shape
    normals = np.empty((n, 3))
    chunk = 256
    for start in numba.prange((n + chunk - 1) // chunk):
        a = np.empty((3, 3))
        v = np.empty((3, 3))
        for i in range(start * chunk, min(n, (start + 1) * chunk)):
            mx = points[i, 0]
            my = points[i, 1]
            mz = points[i, 2]
            for j in range(k):
                q = index[i, j]
                mx += points[q, 0]
                my += points[q, 1]
                mz += points[q, 2]
            mx /= k + 1
            my /= k + 1
            mz /= k + 1
            for r in range(3):
                for c in range(3):
                    a[r, c] = 0.0
            for j in range(-1, k):
                q = i if j < 0 else index[i, j]
                dx = points[q, 0] - mx
                dy = points[q, 1] - my
                dz = points[q, 2] - mz
                a[0, 0] += dx * dx
                a[0, 1] += dx * dy
                a[0, 2] += dx * dz
                a[1, 1] += dy * dy
                a[1, 2] += dy * dz
                a[2, 2] += dz * dz
            a[1, 0] = a[0, 1]
            a[2, 0] = a[0, 2]
            a[2, 1] = a[1, 2]
            best = _jacobi_smallest(a, v)
            norm = np.sqrt(v[0, best] ** 2 + v[1, best] ** 2 + v[2, best] ** 2)
            for c in range(3):
                normals[i, c] = v[c, best] / norm
    return normals


def _orient_by_propagation(
    points: np.ndarray, normals: np.ndarray, neighbors: Neighbors
) -> np.ndarray:
    """Signs propagated along the minimum spanning forest of the symmetric kNN graph, by
    Kruskal's algorithm with a parity union-find (each node keeps whether it is flipped relative
    to its set's root, so no tree is walked afterwards); then one global sign per component."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    index = np.ascontiguousarray(neighbors.index, dtype=np.int64)
    weight, flip = _edge_weights(points, normals, index)
    sign, component, count = _kruskal_signs(index, flip, _bucket_order(weight.ravel(), 1 << 16))
    normals = normals * sign[:, None]
    # Per component, the global sign that makes most normals point away from its centroid.
    sizes = np.bincount(component, minlength=count).astype(np.float64)
    centroid = (
        np.column_stack(
            [np.bincount(component, weights=points[:, i], minlength=count) for i in range(3)]
        )
        / sizes[:, None]
    )
    outward = np.sign(np.einsum("ij,ij->i", normals, points - centroid[component]))
    votes = np.bincount(component, weights=outward, minlength=count)
    flip_component = np.where(votes < 0, -1.0, 1.0)
    return normals * flip_component[component][:, None]


@numba.njit(cache=True, parallel=True)
def _edge_weights(points, normals, index):  # pragma: no cover - compiled
    """Per kNN edge: Hoppe's 1 − |n_i·n_j|, plus how far the edge leaves the tangent planes (an
    edge across a thin part, such as the two sides of the bunny's ear, has parallel normals but
    runs along them), and whether the two normals disagree in sign."""
    n, k = index.shape
    weight = np.empty((n, k))
    flip = np.empty((n, k), np.bool_)
    tiny = np.finfo(np.float64).tiny
    for i in numba.prange(n):
        for j in range(k):
            q = index[i, j]
            dot = (
                normals[i, 0] * normals[q, 0]
                + normals[i, 1] * normals[q, 1]
                + normals[i, 2] * normals[q, 2]
            )
            dx = points[q, 0] - points[i, 0]
            dy = points[q, 1] - points[i, 1]
            dz = points[q, 2] - points[i, 2]
            norm = max(np.sqrt(dx * dx + dy * dy + dz * dz), tiny)
            dx /= norm
            dy /= norm
            dz /= norm
            leaving = 0.5 * (
                abs(normals[i, 0] * dx + normals[i, 1] * dy + normals[i, 2] * dz)
                + abs(normals[q, 0] * dx + normals[q, 1] * dy + normals[q, 2] * dz)
            )
            weight[i, j] = 1.0 - min(abs(dot), 1.0) + leaving + 1e-6
            flip[i, j] = dot < 0
    return weight, flip


@numba.njit(cache=True)
def _bucket_order(weight, buckets):  # pragma: no cover - compiled
    """Indices of ``weight`` (finite, ≥ 0) in increasing order to within 1/``buckets`` of its
    range: a counting sort, linear where an exact sort is N log N — Kruskal's forest needs no
    finer order to propagate signs along the smoothest edges."""
    n = len(weight)
    hi = 0.0
    for e in range(n):
        hi = max(hi, weight[e])
    scale = (buckets - 1) / hi if hi > 0 else 0.0
    key = np.empty(n, np.int64)
    start = np.zeros(buckets + 1, np.int64)
    for e in range(n):
        b = int(weight[e] * scale)
        key[e] = b
        start[b + 1] += 1
    for b in range(buckets):
        start[b + 1] += start[b]
    order = np.empty(n, np.int64)
    for e in range(n):
        b = key[e]
        order[start[b]] = e
        start[b] += 1
    return order


@numba.njit(cache=True)
def _find(parent, parity, x):  # pragma: no cover - compiled
    """Root of x and x's parity relative to it, compressing the path (parities composed)."""
    root = x
    p = 0
    while parent[root] != root:
        p ^= parity[root]
        root = parent[root]
    # Second pass: point every node on the path at the root, with its parity to the root.
    while parent[x] != root and x != root:
        nxt = parent[x]
        px = parity[x]
        parent[x] = root
        parity[x] = p
        p ^= px
        x = nxt
    return root


@numba.njit(cache=True)
def _kruskal_signs(index, flip, order):  # pragma: no cover - compiled
    """Kruskal's minimum spanning forest over the kNN edges in ``order`` (by weight), each edge
    joining two sets with the parity that makes its endpoints agree. Returns the sign per node
    (the lowest-numbered node of each component keeps its own), the component labels (by their
    lowest-numbered node) and their count."""
    n, k = index.shape
    parent = np.arange(n)
    parity = np.zeros(n, np.int64)
    size = np.ones(n, np.int64)
    for e in order:
        i = e // k
        q = index[i, e % k]
        ri = _find(parent, parity, i)
        rq = _find(parent, parity, q)
        if ri == rq:
            continue
        # After _find, parity[i] is i's parity to its root (or 0 at the root itself).
        pi = parity[i] if i != ri else 0
        pq = parity[q] if q != rq else 0
        rel = pi ^ pq ^ (1 if flip[i, e % k] else 0)
        if size[ri] < size[rq]:
            ri, rq = rq, ri
        parent[rq] = ri
        parity[rq] = rel
        size[ri] += size[rq]
    sign = np.empty(n)
    component = np.empty(n, np.int64)
    label = np.full(n, -1, np.int64)
    reference = np.zeros(n)
    count = 0
    for x in range(n):
        r = _find(parent, parity, x)
        s = -1.0 if (x != r and parity[x] == 1) else 1.0
        if label[r] < 0:
            label[r] = count
            reference[r] = s
            count += 1
        sign[x] = s * reference[r]
        component[x] = label[r]
    return sign, component, count


def estimate_normals(
    points: np.ndarray, neighbors: Neighbors, *, viewpoint: np.ndarray | None = None
) -> np.ndarray:
    """Unit normals (N, 3) by PCA over each point and its neighbours, consistently oriented.

    With a ``viewpoint`` (camera position) each normal faces it. Without, signs are propagated
    along a minimum spanning tree of the symmetric kNN graph weighted by 1 − |n_i·n_j| plus the
    mean |n·e| of the edge direction e (so the tree avoids edges that cross thin parts), and each
    connected component is then turned so that most of its normals point away from its centroid.
    """
    points = np.asarray(points, dtype=np.float64)
    if neighbors.index.shape[0] != len(points):
        raise CloudError(
            f"estimate_normals: {len(points)} points but {neighbors.index.shape[0]} neighbour rows"
        )
    if neighbors.k < 2:
        raise CloudError("estimate_normals: needs at least 2 neighbours per point")
    normals = _pca_normals(points, neighbors.index)
    if viewpoint is not None:
        viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(3)
        facing = np.einsum("ij,ij->i", normals, viewpoint - points)
        return normals * np.where(facing < 0, -1.0, 1.0)[:, None]
    # The tree needs only short edges; eight neighbours keep it connected at half the edges.
    return _orient_by_propagation(
        points, normals, neighbors.first(min(ORIENT_NEIGHBORS, neighbors.k))
    )
