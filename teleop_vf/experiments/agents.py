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


#: Neighbours whose flow and normals a :func:`follow_flow` step averages.
FOLLOW_NEIGHBORS = 4


@dataclass(frozen=True)
class FlowWalk:
    """Outcomes of m agents that followed a per-point flow (:func:`follow_flow`): ``reached`` a
    target without entering an obstacle, ``entered`` an obstacle (some step's nearest point is an
    obstacle point), ``lost`` (neither: zero flow or out of steps); the path length until then."""

    reached: np.ndarray  # (m,) bool
    entered: np.ndarray  # (m,) bool
    lost: np.ndarray  # (m,) bool
    length: np.ndarray  # (m,) m
    steps: np.ndarray  # (m,) int

    def __post_init__(self) -> None:
        freeze_fields(self)


def follow_flow(
    points: np.ndarray,
    normals: np.ndarray,
    flow: np.ndarray,
    obstacle: np.ndarray,
    target: np.ndarray,
    starts: np.ndarray,
    *,
    step: float,
    max_steps: int,
) -> FlowWalk:
    """Agents along a per-point flow as a planner reading only ``flow`` would: each step moves
    by ``step`` along the mean flow of the :data:`FOLLOW_NEIGHBORS` nearest points, then onto
    the local tangent plane (through the nearest point, with their mean normal). Each agent
    starts at the free point nearest to its start."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    free = ~obstacle & ~target
    _, at = cKDTree(points[free]).query(np.asarray(starts, dtype=np.float64))
    k = min(FOLLOW_NEIGHBORS, len(points))

    def project(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, idx = tree.query(x, k=k, workers=-1)
        idx = idx.reshape(len(x), k)
        n = normals[idx].mean(axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        r = x - points[idx[:, 0]]
        return x - np.einsum("ij,ij->i", r, n)[:, None] * n, idx

    x, idx = project(points[free][at])
    m = len(x)
    entered = obstacle[idx[:, 0]].copy()
    reached = target[idx[:, 0]] & ~entered
    active = ~reached & ~entered
    steps = np.zeros(m, dtype=np.int64)
    length = np.zeros(m)
    for _ in range(max_steps):
        a = np.flatnonzero(active)
        if not len(a):
            break
        f = flow[idx[a]].mean(axis=1)
        norm = np.linalg.norm(f, axis=1)
        moving = norm > 1e-9
        active[a[~moving]] = False
        a, f, norm = a[moving], f[moving], norm[moving]
        xn, idn = project(x[a] + step * f / norm[:, None])
        length[a] += np.linalg.norm(xn - x[a], axis=1)
        x[a], idx[a] = xn, idn
        steps[a] += 1
        hit_obstacle = obstacle[idn[:, 0]]
        hit_target = target[idn[:, 0]] & ~hit_obstacle
        entered[a[hit_obstacle]] = True
        reached[a[hit_target]] = True
        active[a[hit_obstacle | hit_target]] = False
    lost = ~reached & ~entered
    return FlowWalk(reached, entered, lost, length, steps)
