"""Point clouds as values: :class:`PointCloud` (points, optional colours, labels and viewpoint).

A :class:`PointCloud` is immutable (its arrays are read-only), so it can be handed across
threads. Everything a user can get wrong with a cloud raises :class:`CloudError` with one line
that names the file and the problem. Reading and writing files is :mod:`teleop_vf.field.cloud_io`,
cleaning :mod:`teleop_vf.field.cleaning`, normals :mod:`teleop_vf.field.normals`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop_vf.arrays import readonly_copy
from teleop_vf.errors import TeleopVFError

__all__ = ["CloudError", "PointCloud"]


class CloudError(TeleopVFError, ValueError):
    """A point cloud that cannot be used, with one line naming the file and the problem."""


def _owned(value: object, dtype: type) -> np.ndarray:
    """A read-only array of ``dtype`` that nobody else can write; copies unless it already is."""
    if (
        isinstance(value, np.ndarray)
        and value.dtype == dtype
        and not value.flags.writeable
        and value.flags.owndata  # a read-only view could still change through its base
    ):
        return value
    return readonly_copy(value, dtype)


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


# ----------------------------------------------------------------------------------------------
# Cleaning


# ----------------------------------------------------------------------------------------------
# Geometry on the kNN graph
