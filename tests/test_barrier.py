"""The flow barrier: outside an obstacle, within a band around it, the guidance flow never heads
into it (its straight run keeps the clearance from every obstacle point), on random clouds at
any noise; the flow is finite everywhere and zero where no target is reached."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleop_vf.experiments.agents import follow_flow
from teleop_vf.field.barrier import (
    BAND_SPACINGS,
    CLEARANCE_SPACINGS,
    clearance_shortfall,
    flow_barrier,
)
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.pipeline import compute_field

TOL = 1e-9


def _guidance(obstacle: dict, target: dict) -> dict:
    return {
        "field": "guidance",
        "regions": [
            {"name": "o", "select": {"sphere": obstacle}, "role": "obstacle"},
            {"name": "t", "select": {"sphere": target}, "role": "target"},
        ],
    }


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(800, 3000),
    seed=st.integers(0, 2**31 - 1),
    noise=st.floats(0.0, 1.5),
    along_rays=st.booleans(),
    obstacle_radius=st.floats(0.25, 0.6),
)
def test_on_random_noisy_clouds_the_flow_never_points_into_an_obstacle(
    n, seed, noise, along_rays, obstacle_radius
):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    h = np.sqrt(4 * np.pi / n)
    viewpoint = None
    if along_rays:  # a camera's view: the half facing it, depth noise along the rays
        viewpoint = np.array([0.0, 0.0, 4.0])
        p = p[p[:, 2] > -0.2]
        ray = p - viewpoint
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        p = p + rng.normal(scale=noise * h, size=(len(p), 1)) * ray
    else:
        p = p * (1.0 + rng.normal(scale=noise * h, size=(len(p), 1)))
    unit = p / np.linalg.norm(p, axis=1, keepdims=True)
    centre = unit[rng.choice(np.flatnonzero(unit[:, 2] > 0.2))]
    # The target: a point of the cloud well away from the obstacle.
    away = unit[unit @ centre < np.cos(obstacle_radius + 0.5)]
    target = _unit(away[rng.integers(len(away))])
    spec = _guidance(
        {"center": centre.tolist(), "radius": obstacle_radius},
        {"center": target.tolist(), "radius": 0.3},
    )
    result = compute_field(PointCloud(p, viewpoint=viewpoint), spec)
    g = result.guidance
    s = result.surface
    flow = np.asarray(g.flow)
    assert np.isfinite(flow).all()
    norm = np.linalg.norm(flow, axis=1)
    assert np.all((np.abs(norm - 1) < 1e-9) | (norm == 0))
    np.testing.assert_array_equal(flow[g.unreached | g.target], 0.0)
    b = g.barrier
    assert b is not None and b.band == BAND_SPACINGS * s.spacing
    assert np.isclose(b.clearance, CLEARANCE_SPACINGS * s.spacing)
    free = (result.segmentation.region == 0) & ~b.pocket
    short = clearance_shortfall(s.points, s.normals, flow, g.obstacle, free, b.band, b.clearance)
    assert len(short) and short.max() <= TOL * s.spacing, f"{int((short > 0).sum())} pairs short"


def _shortfall_2d(directions: np.ndarray, offsets: np.ndarray, run: float, rho: float):
    """(*) on a plane, for directions (D, 2) against obstacle offsets (M, 2): (D, M)."""
    t = np.linalg.norm(offsets, axis=1)
    along = directions @ offsets.T
    s = np.clip(along, 0.0, run)  # the run's point nearest each offset (unit directions)
    gap = np.sqrt(np.maximum(t**2 - 2 * s * along + s**2, 0.0))
    return np.where(t > rho, rho - gap, along)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    obstacle_count=st.integers(1, 24),
    clearance=st.floats(0.05, 0.6),
)
def test_the_barrier_keeps_a_clear_flow_and_turns_the_rest_the_least(
    seed, obstacle_count, clearance
):
    """A plane z = 0 (normals +z): free points with random flows, obstacle points around them.
    A flow whose run is clear is kept; outside pockets a turned flow's run is clear and it is
    the clear direction nearest the original (against a dense scan of directions)."""
    rng = np.random.default_rng(seed)
    m = 50
    free_points = np.column_stack([rng.uniform(-1, 1, size=(m, 2)), np.zeros(m)])
    obstacle_points = np.column_stack(
        [
            rng.uniform(-1.5, 1.5, size=(obstacle_count, 2)),
            rng.normal(scale=0.05, size=obstacle_count),
        ]
    )
    points = np.vstack([free_points, obstacle_points])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    angle = rng.uniform(0, 2 * np.pi, size=m)
    flow = np.zeros((len(points), 3))
    flow[:m, 0], flow[:m, 1] = np.cos(angle), np.sin(angle)
    obstacle = np.arange(len(points)) >= m
    free = ~obstacle
    band = 1.0
    out, stats = flow_barrier(points, normals, flow, obstacle, free, band, clearance=clearance)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[m:], flow[m:])
    np.testing.assert_allclose(np.linalg.norm(out[:m], axis=1), 1.0)
    run = band - clearance
    scan = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    dirs = np.column_stack([np.cos(scan), np.sin(scan)])
    for i in range(m):
        v = obstacle_points - free_points[i]
        d = np.linalg.norm(v, axis=1)
        near = (d < band) & (np.abs(v[:, 2]) <= 0.7 * d)
        q = v[near, :2]
        if np.all(_shortfall_2d(flow[i : i + 1, :2], q, run, clearance) <= 0):
            np.testing.assert_array_equal(out[i], flow[i])
            continue
        ok = np.all(_shortfall_2d(dirs, q, run, clearance) <= -1e-9, axis=1)
        if stats.pocket[i]:
            assert not ok.any(), i  # a pocket has no clear direction
            continue
        assert np.all(_shortfall_2d(out[i : i + 1, :2], q, run, clearance) <= 1e-12), i
        if ok.any():
            best = np.max(dirs[ok] @ flow[i, :2])
            assert out[i, :2] @ flow[i, :2] >= best - 1e-3, i


def test_agents_run_through_a_passage_three_spacings_wide():
    """A jittered grid (h = 1) with two walls of obstacle points 3 h apart and a flow along the
    passage, slanted by 17–40° toward one wall (inside the walls it points out, as a guidance
    flow does): behind the barrier the flow is clear, and agents that follow it (a step of h
    along the mean flow of 4 points) run through without entering a wall; without it some
    enter."""
    rng = np.random.default_rng(5)
    x, y = np.meshgrid(np.arange(-10.0, 31.0), np.arange(-8.0, 9.0))
    p = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    p[:, :2] += rng.uniform(-0.15, 0.15, size=(len(p), 2))
    wall = (np.abs(p[:, 1]) > 1.5) & (p[:, 0] > 0) & (p[:, 0] < 20)
    target = p[:, 0] > 26
    normals = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    slant = rng.uniform(0.3, 0.7, size=len(p))
    flow = np.column_stack([np.cos(slant), np.sin(slant), np.zeros(len(p))])
    flow[target] = 0.0
    flow[wall] = np.column_stack([np.zeros(wall.sum()), -np.sign(p[wall, 1]), np.zeros(wall.sum())])
    free = ~wall & ~target
    band = BAND_SPACINGS
    out, stats = flow_barrier(p, normals, flow, wall, free, band)
    assert not stats.pocket.any() and stats.turned > 0
    short = clearance_shortfall(p, normals, out, wall, free, band, stats.clearance)
    assert short.max() <= 1e-12
    starts = np.column_stack([np.ones(5), [-1.0, -0.5, 0.0, 0.5, 1.0], np.zeros(5)])
    walks = [
        follow_flow(p, normals, f, wall, target, starts, step=1.0, max_steps=80)
        for f in (flow, out)
    ]
    assert walks[0].entered.any()
    assert walks[1].reached.all() and not walks[1].entered.any()


def test_a_pocket_points_out_of_it():
    """A free point inside a ring of obstacle points has no clear direction: it is counted as a
    pocket and its flow is the direction whose largest component toward them (weighted by
    closeness) is the least: through a gap of the ring."""
    ring = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    obstacle_points = np.column_stack([0.5 * np.cos(ring), 0.5 * np.sin(ring), np.zeros(8)])
    obstacle_points[0] *= 0.5  # nearer on +x
    points = np.vstack([[0.0, 0.0, 0.0], obstacle_points])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    flow = np.zeros_like(points)
    flow[0] = [1.0, 0.0, 0.0]
    obstacle = np.arange(len(points)) > 0
    out, stats = flow_barrier(points, normals, flow, obstacle, ~obstacle, 1.0)
    assert stats.pocket[0] and stats.in_band == 1
    u = obstacle_points[:, :2] / np.linalg.norm(obstacle_points[:, :2], axis=1, keepdims=True)
    w = 1.0 - np.linalg.norm(obstacle_points, axis=1)
    scan = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    dirs = np.column_stack([np.cos(scan), np.sin(scan)])
    least = np.min(np.max((dirs @ u.T) * w, axis=1))
    assert np.max((out[0, :2] @ u.T) * w) <= least + 0.01  # the kernel scans every 2°


def test_zero_flow_stays_zero_and_no_obstacle_changes_nothing():
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    flow = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
    obstacle = np.array([False, False, True])
    out, _ = flow_barrier(points, normals, flow, obstacle, ~obstacle, 1.0)
    np.testing.assert_array_equal(out[0], 0.0)
    assert out[1, 0] <= 1e-12  # it pointed at the obstacle point, within the clearance
    same, stats = flow_barrier(points, normals, flow, np.zeros(3, bool), np.ones(3, bool), 1.0)
    np.testing.assert_array_equal(same, flow)
    assert stats.in_band == 0
