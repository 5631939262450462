"""Point-cloud files: PLY (any encoding, colours, labels), PCD, XYZ and NPZ in; PLY out.

:func:`read_cloud` drops nothing and checks everything a file can get wrong, raising
:class:`~teleop_vf.field.cloud.CloudError` with one line that names the file and the problem.
"""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np

from teleop_vf.errors import first_line
from teleop_vf.field.cloud import CloudError, PointCloud

SUPPORTED_FORMATS = (".ply", ".pcd", ".xyz", ".npz")


# Property names accepted for colours and labels, in order of preference.
_COLOR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)


_LABEL_NAMES = ("label", "labels", "class", "scalar_label")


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
        raise CloudError(f"{name}: not a readable PLY file ({first_line(error)})") from None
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
        raise CloudError(f"{name}: not a readable PCD file ({first_line(error)})") from None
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
        reason = first_line(error).split("; use `usecols`")[0]  # numpy's hint does not apply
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
        raise CloudError(f"{name}: not a readable NPZ file ({first_line(error)})") from None
    with archive:
        try:
            arrays = {key: archive[key] for key in archive.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise CloudError(f"{name}: corrupt NPZ archive ({first_line(error)})") from None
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
        raise CloudError(f"{name}: cannot read ({first_line(error)})") from None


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
    comments: tuple[str, ...] = (),
    **vertex_properties: np.ndarray | None,
) -> None:
    """Write a binary little-endian PLY with per-vertex properties, for MeshLab or CloudCompare.

    Each property is (N,) — float, int, uint8 or bool (stored as uchar) — or (N, 3), split into
    ``<name>_x/_y/_z``; ``colors`` becomes ``red/green/blue`` uchar. ``None`` values are skipped.
    Coordinates and floats are float32 unless ``double``. ``viewpoint`` is kept as a
    ``comment viewpoint x y z`` line, which :func:`read_cloud` understands; ``comments`` are
    further comment lines.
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
    comments = [str(c).replace("\n", " ") for c in comments]
    if viewpoint is not None:
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
        if vp.shape != (3,) or not np.isfinite(vp).all():
            raise CloudError("write_cloud_ply: viewpoint must be 3 finite numbers")
        comments.append("viewpoint " + " ".join(repr(float(v)) for v in vp))
    element = PlyElement.describe(table, "vertex")
    PlyData([element], text=False, byte_order="<", comments=comments).write(str(path))
