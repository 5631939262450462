"""Figures of fields on a cloud (PNG, matplotlib's Agg backend): the three panels of the paper's
Figure 1 — segmented cloud with boundaries, a diffused behaviour, a flow with agent paths — and
the same three for direction and tool-axis fields.

Clouds are drawn as seen from a viewpoint (an orthographic view along the viewing direction),
far points first so near ones cover them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

REGION_COLORS = ["#bdbdbd", "#00bcd4", "#e91e63", "#ff9800", "#4caf50", "#9c27b0"]


def _view_basis(points: np.ndarray, viewpoint: np.ndarray | None) -> np.ndarray:
    """Rows: image-right, image-up, toward-viewer."""
    c = points.mean(axis=0)
    v = (
        np.asarray(viewpoint, dtype=np.float64)
        if viewpoint is not None
        else c + np.array([0.0, 0.0, 1.0])
    )
    back = (v - c) / np.linalg.norm(v - c)
    up_hint = np.array([0.0, 1.0, 0.0]) if abs(back[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    right = np.cross(up_hint, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return np.stack([right, up, back])


def _project(points: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = points @ basis.T
    return q[:, :2], q[:, 2]


def _axes(ax, title: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def figure_one(
    path: str | Path,
    points: np.ndarray,
    region: np.ndarray,
    boundary: np.ndarray,
    names: list[str],
    value: np.ndarray,
    value_label: str,
    flow: np.ndarray,
    paths: np.ndarray | None,
    viewpoint: np.ndarray | None = None,
    flow_region: np.ndarray | None = None,
) -> Path:
    """The paper's Figure 1: (a) regions and boundaries, (b) a behaviour field, (c) the flow
    with agent paths (steps, m, 3)."""
    plt = _setup()

    basis = _view_basis(points, viewpoint)
    xy, depth = _project(points, basis)
    order = np.argsort(depth)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2), constrained_layout=True)

    ax = axes[0]
    _regions(ax, xy, order, region, alpha=1.0)
    b = order[boundary[order]]
    ax.scatter(xy[b, 0], xy[b, 1], c="#1a237e", s=4, linewidths=0)
    for r, name in enumerate(["Ω0 free", *names]):
        ax.scatter([], [], c=REGION_COLORS[min(r, len(REGION_COLORS) - 1)], label=name)
    ax.scatter([], [], c="#1a237e", label="boundaries ∂Ω")
    ax.legend(loc="lower left", fontsize=8, markerscale=2)
    _axes(ax, "(a) segmented cloud and boundaries")

    ax = axes[1]
    sc = ax.scatter(xy[order, 0], xy[order, 1], c=value[order], s=3, cmap="viridis", linewidths=0)
    fig.colorbar(sc, ax=ax, shrink=0.8, label=value_label)
    _axes(ax, f"(b) diffused {value_label}")

    ax = axes[2]
    _regions(ax, xy, order, region if flow_region is None else flow_region)
    facing = (points @ basis[2]) >= np.median(depth) - 10
    pick = np.flatnonzero(facing)[:: max(1, len(points) // 700)]
    fxy = flow[pick] @ basis[:2].T
    scale = 0.02 * np.ptp(xy[:, 0])
    ax.quiver(
        xy[pick, 0],
        xy[pick, 1],
        fxy[:, 0] * scale,
        fxy[:, 1] * scale,
        angles="xy",
        scale_units="xy",
        scale=1,
        width=0.002,
        color="#37474f",
    )
    if paths is not None and len(paths):
        _paths(ax, list(np.swapaxes(paths, 0, 1)), basis, "black")
    _axes(ax, "(c) guidance flow and agent paths")
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _arrow_points(
    points: np.ndarray,
    normals: np.ndarray,
    xy: np.ndarray,
    depth: np.ndarray,
    viewpoint: np.ndarray,
    cells: int = 38,
) -> np.ndarray:
    """Points to draw arrows at: the nearest point facing the viewer in each cell of a
    ``cells``-wide grid over the image, so the arrows are spread evenly and none is hidden."""
    facing = np.einsum("nc,nc->n", normals, viewpoint - points) > 0
    idx = np.flatnonzero(facing)
    size = np.ptp(xy[:, 0]) / cells
    cell = np.floor((xy[idx] - xy.min(axis=0)) / size).astype(np.int64)
    key = cell[:, 0] * (cells + 1) * 4 + cell[:, 1]
    order = np.lexsort((-depth[idx], key))  # per cell, the nearest to the viewer first
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order][1:] != key[order][:-1]
    return idx[order[first]]


def _quiver(ax, xy, vectors, basis, pick, scale, **style) -> None:
    v = vectors[pick] @ basis[:2].T
    ax.quiver(
        xy[pick, 0],
        xy[pick, 1],
        v[:, 0] * scale,
        v[:, 1] * scale,
        angles="xy",
        scale_units="xy",
        scale=1,
        width=0.003,
        **style,
    )


def direction_figure(
    path: str | Path,
    points: np.ndarray,
    normals: np.ndarray,
    region: np.ndarray,
    boundary: np.ndarray,
    names: list[str],
    region_directions: np.ndarray,
    direction: np.ndarray,
    confidence: np.ndarray,
    tilt_region: np.ndarray,
    tilt_boundary: np.ndarray,
    tilt_labels: list[str],
    tilt: np.ndarray,
    lean: np.ndarray,
    viewpoint: np.ndarray,
) -> Path:
    """Figure 1 for directions and tool axes: (a) the regions, their boundaries and the
    direction each region gives (its projection onto the tangent planes), (b) the direction
    field as arrows coloured by its confidence, (c) a tool-axis field's tilt from −n (colour)
    and the axis's lean sin θ·t (arrows, longest where the tilt is largest), the borders of its
    regions outlined. The two fields are on the same cloud; ``tilt_region``, ``tilt_boundary``
    and ``tilt_labels`` (one per region) are the orientation field's."""
    plt = _setup()
    viewpoint = np.asarray(viewpoint, dtype=np.float64)
    basis = _view_basis(points, viewpoint)
    xy, depth = _project(points, basis)
    order = np.argsort(depth)
    pick = _arrow_points(points, normals, xy, depth, viewpoint)
    scale = 0.026 * np.ptp(xy[:, 0])
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.4), constrained_layout=True)

    ax = axes[0]
    _regions(ax, xy, order, region, alpha=1.0)
    b = order[boundary[order]]
    ax.scatter(xy[b, 0], xy[b, 1], c="#1a237e", s=4, linewidths=0)
    given = np.zeros_like(points)
    inside = region > 0
    given[inside] = region_directions[region[inside] - 1]
    given -= np.einsum("nc,nc->n", given, normals)[:, None] * normals
    given /= np.maximum(np.linalg.norm(given, axis=1, keepdims=True), 1e-300)
    _quiver(ax, xy, given, basis, pick[inside[pick]], scale, color="black")
    for r, name in enumerate(["Ω0 free", *names]):
        ax.scatter([], [], c=REGION_COLORS[min(r, len(REGION_COLORS) - 1)], label=name)
    ax.scatter([], [], c="#1a237e", label="boundaries ∂Ω")
    ax.legend(loc="lower left", fontsize=8, markerscale=2)
    _axes(ax, "(a) regions and the directions they give")

    ax = axes[1]
    ax.scatter(xy[order, 0], xy[order, 1], c="#757575", s=3, linewidths=0, alpha=0.5)
    ax.scatter(xy[b, 0], xy[b, 1], c="#1a237e", s=3, linewidths=0)
    v = direction[pick] @ basis[:2].T
    q = ax.quiver(
        xy[pick, 0],
        xy[pick, 1],
        v[:, 0] * scale,
        v[:, 1] * scale,
        confidence[pick],
        angles="xy",
        scale_units="xy",
        scale=1,
        width=0.003,
        cmap="viridis",
        clim=(0.0, 1.0),
    )
    fig.colorbar(q, ax=ax, shrink=0.8, label="confidence |X|/φ")
    _axes(ax, "(b) the diffused direction field")

    ax = axes[2]
    sc = ax.scatter(xy[order, 0], xy[order, 1], c=tilt[order], s=3, cmap="magma", linewidths=0)
    fig.colorbar(sc, ax=ax, shrink=0.8, label="tilt of the tool axis from −n (°)")
    for r, label in enumerate(tilt_labels, start=1):
        rim = order[(tilt_region[order] == r) & tilt_boundary[order]]
        color = REGION_COLORS[min(r, len(REGION_COLORS) - 1)]
        ax.scatter(xy[rim, 0], xy[rim, 1], c=color, s=5, linewidths=0, label=label)
    _quiver(ax, xy, lean, basis, pick, 2.5 * scale, color="#80deea")
    ax.legend(loc="lower left", fontsize=8, markerscale=2)
    _axes(ax, "(c) tool-axis tilt and its lean sin θ·t")
    p = Path(path)
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _setup():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _regions(ax, xy, order, region, alpha: float = 0.6) -> None:
    colors = np.array(REGION_COLORS)[np.minimum(region, len(REGION_COLORS) - 1)]
    ax.scatter(xy[order, 0], xy[order, 1], c=colors[order], s=3, linewidths=0, alpha=alpha)


def _paths(ax, paths, basis, color: str) -> None:
    for p in paths:
        if len(p) == 0:
            continue
        pxy, _ = _project(np.asarray(p), basis)
        ax.plot(pxy[:, 0], pxy[:, 1], color=color, lw=1.0)
        ax.plot(pxy[0, 0], pxy[0, 1], "o", color=color, ms=3)


def paths_figure(
    path: str | Path,
    points: np.ndarray,
    region: np.ndarray,
    panels: list[tuple[str, list[np.ndarray]]],
    viewpoint: np.ndarray | None = None,
    names: list[str] | None = None,
) -> Path:
    """One panel per (title, paths): tool or agent paths (each (K, 3)) over the segmented cloud,
    the panels lettered (a), (b), … in order."""
    plt = _setup()
    basis = _view_basis(points, viewpoint)
    xy, depth = _project(points, basis)
    order = np.argsort(depth)
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 5.2), squeeze=False)
    for i, (ax, (title, paths)) in enumerate(zip(axes[0], panels)):
        _regions(ax, xy, order, region)
        _paths(ax, paths, basis, "black")
        _axes(ax, f"({chr(ord('a') + i)}) {title}")
    if names:
        ax = axes[0][0]
        for r, name in enumerate(["Ω0 free", *names]):
            ax.scatter([], [], c=REGION_COLORS[min(r, len(REGION_COLORS) - 1)], label=name)
        ax.legend(loc="lower left", fontsize=8, markerscale=2)
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def baseline_figure(
    path: str | Path,
    force_points: np.ndarray,
    difference: np.ndarray,
    guide_points: np.ndarray,
    guide_region: np.ndarray,
    ours: list[np.ndarray],
    euclidean: list[np.ndarray],
    viewpoint: np.ndarray | None = None,
) -> Path:
    """Surface metric against R³: (a) the force difference |F_R³ − F_ours|, (b) agents on our
    flow, (c) agents on the straight-line (Euclidean) guidance, which cross the obstacle."""
    plt = _setup()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2), constrained_layout=True)
    basis = _view_basis(force_points, viewpoint)
    xy, depth = _project(force_points, basis)
    order = np.argsort(depth)
    ax = axes[0]
    sc = ax.scatter(
        xy[order, 0], xy[order, 1], c=difference[order], s=3, cmap="magma", linewidths=0
    )
    fig.colorbar(sc, ax=ax, shrink=0.8, label="|F(R³) − F(surface)| (N)")
    _axes(ax, "(a) force: Euclidean minus surface metric")
    basis = _view_basis(guide_points, viewpoint)
    xy, depth = _project(guide_points, basis)
    order = np.argsort(depth)
    for ax, paths, title in (
        (axes[1], ours, "(b) guidance on the surface metric"),
        (axes[2], euclidean, "(c) straight-line guidance in R³"),
    ):
        _regions(ax, xy, order, guide_region)
        _paths(ax, paths, basis, "black")
        _axes(ax, title)
    p = Path(path)
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def fixture_runs_figure(
    path: str | Path,
    points: np.ndarray,
    normals: np.ndarray,
    direction: np.ndarray,
    tool_path: np.ndarray,
    stroke_time: np.ndarray,
    stroke_error: np.ndarray,
    tilt_time: np.ndarray,
    tilt: np.ndarray,
    field_tilt: np.ndarray,
    viewpoint: np.ndarray | None = None,
) -> Path:
    """The stroke and orientation runs: (a) the direction field (arrows) near the tool's path
    in contact (K, 3), seen from ``viewpoint``; (b) the stroke error (°) while sliding against
    time (NaN elsewhere: gaps); (c) the tool axis' tilt from −n and the field's against time."""
    plt = _setup()
    points, normals = np.asarray(points, float), np.asarray(normals, float)
    tool_path = np.asarray(tool_path, float).reshape(-1, 3)
    near = np.ones(len(points), dtype=bool)
    if len(tool_path):
        from scipy.spatial import cKDTree

        gap, _ = cKDTree(tool_path).query(points, distance_upper_bound=0.04)
        near = np.isfinite(gap)
    p, n, d = points[near], normals[near], np.asarray(direction, float)[near]
    view = np.asarray(viewpoint, float) if viewpoint is not None else p.mean(axis=0) + n.mean(0)
    basis = _view_basis(p, view)
    xy, depth = _project(p, basis)
    order = np.argsort(depth)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), constrained_layout=True)
    ax = axes[0]
    ax.scatter(xy[order, 0], xy[order, 1], c="#bdbdbd", s=3, linewidths=0)
    pick = _arrow_points(p, n, xy, depth, view, cells=24)
    pick = pick[np.linalg.norm(d[pick], axis=1) > 0.5]
    _quiver(ax, xy, d, basis, pick, 0.03 * max(np.ptp(xy[:, 0]), 1e-9), color="#2e7d32")
    _paths(ax, [tool_path], basis, "black")
    _axes(ax, "(a) the direction field and the tool's path")
    ax = axes[1]
    ax.plot(stroke_time, stroke_error, color="#2e7d32", lw=1.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("motion against the stroke line (°)")
    ax.set_title("(b) stroke error while sliding", fontsize=10)
    ax = axes[2]
    ax.plot(tilt_time, field_tilt, color="#80deea", lw=2.0, label="field")
    ax.plot(tilt_time, tilt, color="black", lw=1.0, label="tool")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tilt of the tool axis from −n (°)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("(c) tool-axis tilt", fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
