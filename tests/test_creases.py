"""Creases a spherical tool tip cannot follow (teleop_vf.field.creases), their spec selector, the
fixture's forbidden region, and the station's crease guard on the bunny.

The analytic shapes: a plane and a convex sphere have no crease at any tip radius; the inside
of a cylinder of radius R is all crease for a tip of radius r > R (the resting sphere reaches
2(r − R) through the far wall) and none for r ≤ R; a V-groove of opening angle θ is crease
within r / tan(θ/2) of its apex.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.creases import crease_mask, smooth_along_normals, tip_penetration
from teleop_vf.field.regions import CreaseSelector, RegionError, SphereSelector, segment
from teleop_vf.field.spec import RegionSpec, SpecError, parse_spec, with_region

R_TIP = 0.01


def _plane(n: int = 40, spacing: float = 0.002, seed: int = 0):
    rng = np.random.default_rng(seed)
    g = (np.arange(n) - n / 2) * spacing
    x, y = np.meshgrid(g, g)
    p = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    p[:, :2] += rng.uniform(-0.2, 0.2, (len(p), 2)) * spacing
    return p, np.tile([0.0, 0.0, 1.0], (len(p), 1))


def _sphere(radius: float, n: int = 3000):
    """Fibonacci points on a sphere and their outward normals."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5**0.5) * k
    u = np.column_stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z])
    return radius * u, u


def _cylinder_inside(radius: float, length: float = 0.06, spacing: float = 0.0015):
    """Points on the inside of a cylinder along z, normals toward its axis (the free side)."""
    m = max(8, round(2 * math.pi * radius / spacing))
    a = np.linspace(0, 2 * math.pi, m, endpoint=False)
    z = np.arange(-length / 2, length / 2, spacing)
    aa, zz = np.meshgrid(a, z)
    aa = aa.ravel() + 0.3 * (zz.ravel() / spacing % 2)  # staggered rows
    p = np.column_stack([radius * np.cos(aa), radius * np.sin(aa), zz.ravel()])
    n = -np.column_stack([np.cos(aa), np.sin(aa), np.zeros(len(aa))])
    return p, n


def _v_groove(opening_deg: float, half_width: float = 0.04, spacing: float = 0.0015):
    """Two half-planes meeting at the y axis with the given opening angle, open toward +z;
    returns points, normals and each point's distance from the apex along its plane."""
    half = math.radians(opening_deg) / 2
    s = np.arange(spacing / 2, half_width, spacing)
    y = np.arange(-half_width, half_width, spacing)
    ss, yy = np.meshgrid(s, y)
    ss, yy = ss.ravel(), yy.ravel()
    parts = []
    for side in (1.0, -1.0):
        d = np.array([side * math.sin(half), 0.0, math.cos(half)])  # along the plane, away
        n = np.array([-side * math.cos(half), 0.0, math.sin(half)])  # toward the groove
        p = ss[:, None] * d + yy[:, None] * np.array([0.0, 1.0, 0.0])
        parts.append((p, np.tile(n, (len(p), 1)), ss))
    p, n, s = (np.concatenate(x) for x in zip(*parts))
    return p, n, s


# ------------------------------------------------------------------------------------------
# The mask on analytic shapes


def test_a_plane_has_no_crease():
    p, n = _plane()
    assert tip_penetration(p, n, R_TIP).max() < 1e-12
    assert not crease_mask(p, n, R_TIP, tolerance=1e-6, margin=0.005).any()


@pytest.mark.parametrize("radius", [0.003, 0.01, 0.05])
def test_a_convex_sphere_has_no_crease_whatever_its_size(radius):
    p, n = _sphere(radius)
    assert tip_penetration(p, n, R_TIP).max() < 1e-4 * radius
    assert not crease_mask(p, n, R_TIP, tolerance=1e-5).any()


@pytest.mark.parametrize("radius", [0.006, 0.008])
def test_inside_a_cylinder_narrower_than_the_tip_everything_is_crease(radius):
    p, n = _cylinder_inside(radius)
    depth = tip_penetration(p, n, R_TIP)
    # The resting sphere reaches 2(r − R) through the far wall (less a sampling error; at the
    # open ends the smoothing sees neighbours on one side only).
    middle = np.abs(p[:, 2]) < 0.02
    np.testing.assert_allclose(depth[middle], 2 * (R_TIP - radius), atol=3e-4)
    assert crease_mask(p, n, R_TIP, tolerance=0.001).all()


@pytest.mark.parametrize("radius", [0.011, 0.015, 0.03])
def test_inside_a_cylinder_wider_than_the_tip_nothing_is_crease(radius):
    p, n = _cylinder_inside(radius)
    assert not crease_mask(p, n, R_TIP, tolerance=0.0005).any()


@pytest.mark.parametrize("opening", [60.0, 90.0, 120.0])
def test_a_v_groove_is_crease_within_r_over_tan_half_the_opening_of_its_apex(opening):
    p, n, s = _v_groove(opening)
    reach = R_TIP / math.tan(math.radians(opening) / 2)
    mask = crease_mask(p, n, R_TIP, tolerance=0.0005)
    assert mask[s < 0.5 * reach].all()
    assert not mask[s > reach + 0.002].any()
    grown = crease_mask(p, n, R_TIP, tolerance=0.0005, margin=0.005)
    assert grown[s < reach].all() and not grown[s > reach + 0.007].any()
    assert (grown & ~mask).any()


def test_a_wide_open_groove_has_no_crease():
    p, n, _ = _v_groove(170.0)
    assert not crease_mask(p, n, R_TIP, tolerance=0.0005).any()


def test_smoothing_removes_depth_noise_that_would_read_as_crease():
    """Depth noise of a millimetre on a plane: without smoothing some resting spheres hold a
    neighbour deeper than the tolerance; after it none do (the tip does not resolve it)."""
    p, n = _plane(60, 0.003)
    p[:, 2] += np.random.default_rng(1).normal(scale=0.001, size=len(p))
    raw = tip_penetration(p, n, R_TIP, smoothing=0)
    assert (raw > 0.001).mean() > 0.05
    assert not crease_mask(p, n, R_TIP, tolerance=0.001).any()
    # A plane without noise is left where it is.
    flat, up = _plane()
    np.testing.assert_allclose(smooth_along_normals(flat, up), flat, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"tip_radius": 0.0}, "tip_radius"),
        ({"tip_radius": -1.0}, "tip_radius"),
        ({"tip_radius": math.nan}, "tip_radius"),
        ({"tip_radius": 0.01, "tolerance": -0.001}, "tolerance"),
        ({"tip_radius": 0.01, "tolerance": 0.01}, "tolerance"),
        ({"tip_radius": 0.01, "margin": -0.001}, "margin"),
    ],
)
def test_bad_parameters_are_errors_that_name_them(kwargs, words):
    p, n = _plane(10)
    radius = kwargs.pop("tip_radius")
    with pytest.raises(ValueError, match=words):
        crease_mask(p, n, radius, **kwargs)


def test_points_and_normals_must_match():
    p, n = _plane(10)
    with pytest.raises(ValueError, match="points and normals"):
        crease_mask(p, n[:-1], R_TIP)
    with pytest.raises(ValueError, match="finite"):
        crease_mask(np.where(np.arange(len(p))[:, None] == 0, np.nan, p), n, R_TIP)


# ------------------------------------------------------------------------------------------
# Invariants


def _wavy(seed: int, amplitude: float, wavelength: float, count: int = 900):
    """Random samples of a height field z = A sin(2πx/λ) cos(2πy/λ) and its upward normals:
    concave troughs tighter than the tip where A (2π/λ)² > 1/r."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.03, 0.03, (count, 2))
    k = 2 * math.pi / wavelength
    z = amplitude * np.sin(k * xy[:, 0]) * np.cos(k * xy[:, 1])
    dzdx = amplitude * k * np.cos(k * xy[:, 0]) * np.cos(k * xy[:, 1])
    dzdy = -amplitude * k * np.sin(k * xy[:, 0]) * np.sin(k * xy[:, 1])
    n = np.column_stack([-dzdx, -dzdy, np.ones(count)])
    return np.column_stack([xy, z]), n / np.linalg.norm(n, axis=1, keepdims=True)


surfaces = st.builds(
    _wavy,
    st.integers(0, 10_000),
    st.floats(0.0005, 0.006),
    st.floats(0.012, 0.05),
)


@given(surfaces, st.floats(0.003, 0.02), st.floats(1.05, 2.0))
def test_a_larger_tip_finds_every_crease_a_smaller_one_finds(surface, r, factor):
    """Two spheres tangent at p with centres along n: the smaller lies inside the larger (also
    shrunk by the same tolerance), so whatever pokes into one pokes into the other."""
    p, n = surface
    small = crease_mask(p, n, r, tolerance=0.0005)
    large = crease_mask(p, n, factor * r, tolerance=0.0005 - 1e-12)
    assert not (small & ~large).any()


@given(surfaces, st.floats(0.0, 0.01), st.floats(0.0, 0.01))
def test_the_margin_only_adds_points(surface, m1, m2):
    p, n = surface
    lo, hi = sorted((m1, m2))
    a = crease_mask(p, n, R_TIP, tolerance=0.0005, margin=lo)
    b = crease_mask(p, n, R_TIP, tolerance=0.0005, margin=hi)
    assert not (a & ~b).any()


@given(surfaces, st.integers(0, 10_000), st.floats(-1.0, 1.0))
def test_depths_do_not_depend_on_where_the_cloud_is(surface, seed, shift):
    p, n = surface
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    moved = p @ q.T + shift
    np.testing.assert_allclose(
        tip_penetration(moved, n @ q.T, R_TIP), tip_penetration(p, n, R_TIP), atol=1e-9
    )


@given(surfaces, st.sampled_from([0.25, 0.5, 2.0, 4.0]))
def test_scaling_the_cloud_and_the_lengths_together_changes_nothing(surface, k):
    p, n = surface
    a = crease_mask(p, n, R_TIP, tolerance=0.0005, margin=0.002)
    b = crease_mask(k * p, n, k * R_TIP, tolerance=k * 0.0005, margin=k * 0.002)
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------------------
# The spec selector and the segmentation


def _guidance(*regions: dict) -> dict:
    return {"field": "guidance", "regions": list(regions)}


def test_the_spec_reads_a_crease_selector():
    spec = parse_spec(
        _guidance(
            {"name": "c", "select": {"crease": {"tip_radius": 0.01}}, "role": "obstacle"},
            {"name": "t", "select": {"indices": [0]}, "role": "target"},
        )
    )
    assert spec.regions[0].select == CreaseSelector(0.01, 0.001, 0.0)
    spec = parse_spec(
        _guidance(
            {
                "name": "c",
                "select": {
                    "crease": {
                        "tip_radius": 0.01,
                        "tolerance": 0.0005,
                        "margin": 0.004,
                        "clearance": 0.006,
                    }
                },
                "role": "obstacle",
            },
            {"name": "t", "select": {"indices": [0]}, "role": "target"},
        )
    )
    assert spec.regions[0].select == CreaseSelector(0.01, 0.0005, 0.004, 0.006)


@pytest.mark.parametrize(
    "crease, words",
    [
        ({}, ["crease", "tip_radius"]),
        (0.01, ["crease", "tip_radius"]),
        ({"tip_radius": -0.01}, ["tip_radius", "positive"]),
        ({"tip_radius": "big"}, ["tip_radius", "number"]),
        ({"tip_radius": 0.01, "tolerance": 0.02}, ["tolerance", "tip_radius"]),
        ({"tip_radius": 0.01, "tolerance": -0.001}, ["tolerance"]),
        ({"tip_radius": 0.01, "margin": -0.001}, ["margin", "negative"]),
        ({"tip_radius": 0.01, "clearance": -0.001}, ["clearance", "negative"]),
        ({"tip_radius": 0.01, "radius": 0.01}, ["unknown", "radius"]),
    ],
)
def test_a_bad_crease_selector_is_one_line_naming_it(crease, words):
    data = _guidance(
        {"name": "c", "select": {"crease": crease}, "role": "obstacle"},
        {"name": "t", "select": {"indices": [0]}, "role": "target"},
    )
    with pytest.raises(SpecError) as info:
        parse_spec(data)
    message = str(info.value)
    assert "\n" not in message and "region 'c'" in message
    for word in words:
        assert word in message


def test_a_crease_region_yields_to_the_other_regions_and_may_be_empty():
    p, n, s = _v_groove(90.0)
    cloud = PointCloud(p)
    near_apex = SphereSelector((0.0, 0.0, 0.0), 0.004)
    seg = segment(
        cloud, [("crease", CreaseSelector(R_TIP, 0.0005)), ("spot", near_apex)], normals=n
    )
    crease, spot = seg.mask(1), seg.mask(2)
    assert spot.sum() == near_apex.mask(cloud).sum()  # the user's region keeps its points
    assert crease.any() and not (crease & spot).any()
    assert crease[(s < 0.5 * R_TIP) & ~spot].all()
    # With a clearance, no crease point lies within it of the user's region.
    clear = segment(
        cloud,
        [("crease", CreaseSelector(R_TIP, 0.0005, clearance=0.003)), ("spot", near_apex)],
        normals=n,
    )
    assert np.array_equal(clear.mask(2), spot)
    gap = np.linalg.norm(p[clear.mask(1)][:, None] - p[spot][None], axis=2).min(axis=1)
    assert gap.min() > 0.003 and clear.mask(1).sum() < crease.sum()
    kept = crease & (np.linalg.norm(p[:, None] - p[spot][None], axis=2).min(axis=1) > 0.003)
    assert np.array_equal(clear.mask(1), kept)
    flat, up = _plane()
    seg = segment(
        PointCloud(flat),
        [("crease", CreaseSelector(R_TIP, 0.0005)), ("all", SphereSelector((0, 0, 0), 1.0))],
        normals=up,
    )
    assert seg.count == 2 and not seg.mask(1).any()


def test_a_crease_selector_without_normals_estimates_them_toward_the_viewpoint():
    p, n, s = _v_groove(90.0)
    cloud = PointCloud(p, viewpoint=np.array([0.0, 0.0, 1.0]))
    given_normals = CreaseSelector(R_TIP, 0.0005).mask(cloud, n)
    estimated = CreaseSelector(R_TIP, 0.0005).mask(cloud)
    assert estimated[s < 0.5 * R_TIP].all() and not estimated[s > R_TIP + 0.004].any()
    assert (estimated == given_normals).mean() > 0.95


def test_a_bad_selector_in_code_is_a_region_error():
    p, n, _ = _v_groove(90.0)
    with pytest.raises(RegionError, match=r"crease.*tolerance"):
        CreaseSelector(R_TIP, 0.02).mask(PointCloud(p), n)


def test_with_region_appends_and_refuses_a_clash():
    spec = parse_spec(_guidance({"name": "t", "select": {"indices": [0]}, "role": "target"}))
    more = with_region(spec, RegionSpec("crease", CreaseSelector(R_TIP), role="obstacle"))
    assert [r.name for r in more.regions] == ["t", "crease"]
    with pytest.raises(SpecError, match="already"):
        with_region(more, RegionSpec("crease", CreaseSelector(R_TIP), role="obstacle"))
    with pytest.raises(SpecError, match="role"):
        with_region(spec, RegionSpec("c2", CreaseSelector(R_TIP)))


def test_a_guidance_field_goes_around_a_crease_obstacle():
    """A V-groove with the target on one side: the crease is an obstacle of the field, its
    flow never points into it, and the fixture's obstacle holds it."""
    from teleop_vf.control.fixture import FixtureField
    from teleop_vf.field.pipeline import compute_field

    p, _, _ = _v_groove(90.0, half_width=0.05, spacing=0.002)
    cloud = PointCloud(p, viewpoint=np.array([0.0, 0.0, 1.0]))
    target = p[np.argmax(p[:, 0])]
    spec = parse_spec(
        _guidance(
            {
                "name": "goal",
                "select": {"sphere": {"center": target.tolist(), "radius": 0.01}},
                "role": "target",
            },
            {"name": "crease", "select": {"crease": {"tip_radius": R_TIP}}, "role": "obstacle"},
        )
    )
    result = compute_field(cloud, spec)
    region = result.segmentation.region
    crease = region == 2
    s_clean = np.linalg.norm(result.surface.points[:, [0, 2]], axis=1)
    assert crease[s_clean < 0.5 * R_TIP].all() and not crease[s_clean > R_TIP + 0.004].any()
    field = FixtureField.from_results(guidance=result)
    assert np.array_equal(field.obstacle, crease)
    assert field.sample(result.surface.points[np.flatnonzero(crease)[0]]).in_obstacle


# ------------------------------------------------------------------------------------------
# The fixture's forbidden region (a force field without guidance)


def test_a_forbidden_mask_makes_an_obstacle_region_of_its_own():
    from teleop_vf.control.fixture import FixtureConfig, FixtureField, filter_command
    from teleop_vf.field.pipeline import compute_field

    p, _, _ = _v_groove(90.0, half_width=0.05, spacing=0.002)
    cloud = PointCloud(p, viewpoint=np.array([0.0, 0.0, 1.0]))
    spec = parse_spec(
        {
            "field": "laplace",
            "regions": [
                {
                    "name": "soft",
                    "select": {"box": {"min": [0.03, -1, -1], "max": [1, 1, 1]}},
                    "value": 5.0,
                },
                {
                    "name": "firm",
                    "select": {"box": {"min": [-1, -1, -1], "max": [-0.03, 1, 1]}},
                    "value": 20.0,
                },
            ],
        }
    )
    result = compute_field(cloud, spec)
    pts, normals = result.surface.points, result.surface.normals
    forbidden = CreaseSelector(R_TIP, 0.0005).mask(result.cloud, normals)
    assert forbidden.any()
    field = FixtureField.from_results(force=result, forbidden={"crease": forbidden})
    assert field.region_names == ("free", "soft", "firm", "crease")
    assert np.array_equal(field.obstacle, forbidden & (result.segmentation.region == 0))
    # Inside: the filter only lets the tool out. Outside, next to it: no motion toward it.
    inside = pts[np.flatnonzero(field.obstacle)[0]]
    sample = field.sample(inside)
    assert sample.in_obstacle and sample.region == "crease"
    config = FixtureConfig(max_speed=0.1, control_period=0.004, obstacle_margin=0.005)
    s_clean = np.linalg.norm(pts[:, [0, 2]], axis=1)
    near = np.flatnonzero(~field.obstacle & (s_clean < R_TIP + 0.004) & (pts[:, 0] > 0))[0]
    sample = field.sample(pts[near])
    toward_apex = -pts[near] / np.linalg.norm(pts[near])
    cmd = filter_command(0.05 * toward_apex, sample, config, assist=0.0)
    assert cmd.reason == "obstacle"
    assert float(cmd.velocity @ sample.obstacle_direction) <= 1e-12
    with pytest.raises(ValueError, match="forbidden"):
        FixtureField.from_results(force=result, forbidden={"crease": forbidden[:-1]})
    # A clearance keeps the forbidden points that far from the regions of the fields.
    regions = pts[result.segmentation.region > 0]
    gap = np.linalg.norm(pts[:, None] - regions[None], axis=2).min(axis=1)
    clearance = float(np.median(gap[field.obstacle])) + 0.001  # between grid distances
    cleared = FixtureField.from_results(
        force=result, forbidden={"crease": forbidden}, forbidden_clearance={"crease": clearance}
    )
    assert np.array_equal(cleared.obstacle, field.obstacle & (gap > clearance))
    assert 0 < cleared.obstacle.sum() < field.obstacle.sum()


# ------------------------------------------------------------------------------------------
# The station's crease guard


@pytest.mark.drake
def test_the_guard_parameters_are_checked_and_a_scan_spec_scales_its_crease():
    from teleop_vf.diagrams.scenario import BunnyPlacement, field_spec_in_world, scan_to_world
    from teleop_vf.diagrams.teleop import FixtureParams

    assert FixtureParams().crease() == CreaseSelector(0.02, 0.0005, 0.005, 0.01)
    assert FixtureParams(crease_guard=False).crease() is None
    for bad, word in (
        ({"crease_radius": 0.0}, "crease_radius"),
        ({"crease_tolerance": 0.03}, "crease_tolerance"),
        ({"crease_margin": -1.0}, "crease_margin"),
        ({"crease_clearance": -1.0}, "crease_clearance"),
    ):
        with pytest.raises(ValueError, match=word):
            FixtureParams(**bad).crease()
    spec = parse_spec(
        _guidance(
            {
                "name": "c",
                "select": {"crease": {"tip_radius": 0.01, "tolerance": 0.001, "clearance": 0.003}},
                "role": "obstacle",
            },
            {"name": "t", "select": {"indices": [0]}, "role": "target"},
        )
    )
    world = field_spec_in_world(spec, scan_to_world(BunnyPlacement(scale=2.0)))
    assert world.regions[0].select == CreaseSelector(0.02, 0.002, 0.0, 0.006)


#: A tool start on the bunny's head (world, m), 15 mm above the camera's cloud along its
#: normal, from which the guidance flow of configs/bunny_guidance.yaml led over the crease
#: between the head and the back: without the guard the tip bounced in the concave back of the
#: head at 0–205 N within the first 1.2 s.
HEAD_START = [0.6109, -0.0703, 0.2473]


@pytest.mark.drake
def test_guided_from_the_head_the_force_stays_under_its_limit():
    import dataclasses as dc
    from pathlib import Path

    from teleop_vf.diagrams import teleop
    from teleop_vf.link.script import OperatorScript, ScriptStep

    configs = Path(__file__).resolve().parents[1] / "configs"
    scenario = teleop.TeleopScenario.load(configs / "bunny_guidance.yaml")
    scenario = dc.replace(scenario, tool_start=HEAD_START, simulation_duration=2.5)
    # α = 1: the operator only holds the deadman, the flow drives.
    script = OperatorScript((ScriptStep(2.5, (0.0, 0.0, 0.0), assist=1.0),))
    diagram, handles = teleop.build_teleop(scenario, script=script, asynchronous=False)
    metrics = teleop.run(diagram, handles, 2.5, 0.0, progress=lambda _: None)
    # It touched (the approach ends above the contact threshold) and never pressed too hard.
    assert metrics["force_max_n"] > scenario.controller.contact_threshold, metrics
    assert metrics["force_max_n"] < scenario.fixture.max_force, metrics


def test_isolated_points_past_the_tolerance_are_noise_not_a_crease():
    """A point or two just past the tolerance is depth noise and is dropped; a band of them
    is a crease and is kept whole (before the margin widens it)."""
    from teleop_vf.field.creases import MIN_CREASE_POINTS, _without_specks

    p, _ = _plane(n=30)
    core = np.zeros(len(p), dtype=bool)
    specks = [5 * 30 + 5, 5 * 30 + 6, 20 * 30 + 22]  # a pair and a single point
    core[specks] = True
    band = np.abs(p[:, 1] - 0.01) < 0.001  # a row of points across the patch
    core |= band
    kept = _without_specks(p, core)
    assert np.array_equal(kept, band)
    assert band.sum() >= MIN_CREASE_POINTS
    assert not _without_specks(p, np.zeros(len(p), dtype=bool)).any()
