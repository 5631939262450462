"""Agents moved along a guidance flow on the surface (the paper's black paths, Fig. 1c).

Each step moves every agent by ``step`` along the interpolated unit flow and projects it back
onto the local surface; all agents advance together (vectorised over agents).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop_vf.arrays import freeze_fields
from teleop_vf.field.query import FieldQuery


@dataclass(frozen=True)
class AgentRun:
    """Paths (steps+1, m, 3) and outcomes of m agents."""

    paths: np.ndarray
    reached: np.ndarray  # (m,) bool: ended inside a target region
    obstacle_entries: np.ndarray  # (m,) int: steps spent inside an obstacle region
    steps: np.ndarray  # (m,) steps taken until the target (or the limit)

    def __post_init__(self) -> None:
        freeze_fields(self)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.reached)) if len(self.reached) else 1.0


def integrate_flow(
    query: FieldQuery,
    starts: np.ndarray,
    *,
    targets: np.ndarray,
    obstacles: np.ndarray,
    step: float,
    max_steps: int,
) -> AgentRun:
    """Follow the flow from each start until it enters a target region or ``max_steps``.

    ``targets`` and ``obstacles`` are region ids (ints) of the query's segmentation.
    """
    s = query.many(starts)
    x = s["point"]
    m = len(x)
    paths = [x.copy()]
    done = np.isin(s["region"], targets)
    entries = np.zeros(m, dtype=np.int64)
    steps = np.zeros(m, dtype=np.int64)
    for _ in range(max_steps):
        if done.all():
            break
        s = query.many(x + step * s["flow"])
        x = np.where(done[:, None], x, s["point"])
        steps += ~done
        entries += (~done) & np.isin(s["region"], obstacles)
        done |= np.isin(s["region"], targets)
        paths.append(x.copy())
    return AgentRun(paths=np.stack(paths), reached=done, obstacle_entries=entries, steps=steps)


def farthest_point_sample(
    points: np.ndarray, count: int, *, initial: np.ndarray | None = None
) -> np.ndarray:
    """Indices of ``count`` points spread over ``points`` (N, 3): each next one is the point
    farthest from those chosen so far (Gonzalez's 2-approximation of the k-centre problem). The
    first is the point farthest from ``initial`` (M, 3) if given, else from the centroid."""
    points = np.asarray(points, float)
    count = min(int(count), len(points))
    if count <= 0:
        return np.zeros(0, dtype=np.int64)
    fresh = initial is None or not len(initial)
    seeds = points.mean(axis=0, keepdims=True) if fresh else np.asarray(initial, float)
    d = np.min(np.linalg.norm(points[:, None, :] - seeds[None, :, :], axis=2), axis=1)
    chosen = np.empty(count, dtype=np.int64)
    for k in range(count):  # one vectorised distance update per chosen point
        chosen[k] = int(np.argmax(d))
        step = np.linalg.norm(points - points[chosen[k]], axis=1)
        d = step if (k == 0 and fresh) else np.minimum(d, step)  # the centroid is no centre
    return chosen
