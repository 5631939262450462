"""The virtual-fixture control law on real fields: a plane and a hemisphere made with numpy, with
sphere-selected regions (an obstacle disc, a target disc and two force/speed regions), computed by
the pipeline. No mocks: every sample comes from FixtureField.sample and every step is re-projected
with the guidance field's own FieldQuery, whose region is what "inside the obstacle" means.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import hemisphere, jittered_grid
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from teleop_vf.control.fixture import (
    LIMIT_REASONS,
    RISE_ONSET,
    SCAN_EDGE,
    FilteredCommand,
    FixtureConfig,
    FixtureField,
    FixtureSample,
    approach_limited,
    filter_command,
    scan_edge,
)
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.pipeline import FieldResult, compute_field
from teleop_vf.field.query import FieldQuery
from teleop_vf.field.regions import SphereSelector
from teleop_vf.field.spec import CleaningSpec, FieldSpec, RegionSpec

FORCES = {"soft": 5.0, "firm": 20.0}
SPEEDS = {"soft": 0.02, "firm": 0.08}


@dataclasses.dataclass(frozen=True)
class Scene:
    """A surface with its fields, the fixture built from them and the guidance query."""

    name: str
    cloud: PointCloud
    h: float
    obstacle_centre: np.ndarray
    obstacle_radius: float
    target_centre: np.ndarray
    force: FieldResult
    speed: FieldResult
    guidance: FieldResult
    fixture: FixtureField
    query: FieldQuery  # of the guidance result: region 1 is the obstacle, 2 the target

    def region(self, x: np.ndarray) -> int:
        return self.query.at(x).region


def _disc(centre, radius) -> SphereSelector:
    return SphereSelector(tuple(float(c) for c in centre), float(radius))


def _scene(name, points, h, obstacle, obstacle_r, target, target_r, soft, firm, r) -> Scene:
    cloud = PointCloud(points)
    guidance = compute_field(
        cloud,
        FieldSpec(
            regions=(
                RegionSpec("hole", _disc(obstacle, obstacle_r), role="obstacle"),
                RegionSpec("goal", _disc(target, target_r), role="target"),
            ),
            field="guidance",
        ),
    )

    def behaviour(values):
        regions = tuple(
            RegionSpec(k, _disc(c, r), value=values[k]) for k, c in (("soft", soft), ("firm", firm))
        )
        return compute_field(cloud, FieldSpec(regions=regions))

    force, speed = behaviour(FORCES), behaviour(SPEEDS)
    return Scene(
        name=name,
        cloud=cloud,
        h=h,
        obstacle_centre=np.asarray(obstacle, float),
        obstacle_radius=obstacle_r,
        target_centre=np.asarray(target, float),
        force=force,
        speed=speed,
        guidance=guidance,
        fixture=FixtureField.from_results(force=force, speed=speed, guidance=guidance),
        query=FieldQuery.from_result(guidance),
    )


def _on_sphere(theta_deg: float, phi_deg: float, radius: float = 0.1) -> np.ndarray:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return radius * np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


@pytest.fixture(scope="module")
def plane() -> Scene:
    """20 cm × 20 cm, h = 4 mm, jittered: obstacle r = 3 cm in the middle, target to its right."""
    g = jittered_grid(50, 50, spacing=0.004, jitter=0.25, seed=3)
    return _scene(
        "plane",
        g.points,
        g.h,
        (0.1, 0.1, 0.0),
        0.03,
        (0.17, 0.1, 0.0),
        0.015,
        (0.04, 0.04, 0.0),
        (0.04, 0.16, 0.0),
        0.02,
    )


@pytest.fixture(scope="module")
def dome() -> Scene:
    """A hemisphere of radius 10 cm (h ≈ 4.6 mm), partial: its rim is the scan's edge. The
    obstacle caps the pole (θ ≤ 17°), across every great circle from θ = 60°, φ = 180° to the
    target at θ = 60°, φ = 0."""
    c = hemisphere(6000, radius=0.1)
    return _scene(
        "dome",
        c.points,
        c.h,
        _on_sphere(0, 0),
        0.03,
        _on_sphere(60, 0),
        0.018,
        _on_sphere(50, 90),
        _on_sphere(50, 270),
        0.02,
    )


@pytest.fixture(scope="module", params=["plane", "dome"])
def scene(request) -> Scene:
    return request.getfixturevalue(request.param)


CONFIG = FixtureConfig()


def _step(scene: Scene, x: np.ndarray, cmd: np.ndarray, config: FixtureConfig, **kw):
    """One control step: sample at x, filter, move along the velocity for one period."""
    s = scene.fixture.sample(x)
    out = filter_command(cmd, s, config, **kw)
    return s, out, s.point + out.velocity * config.control_period


def _starts(scene: Scene, count: int, seed: int, near: float) -> np.ndarray:
    """Cloud points outside the obstacle within ``near`` of its border (along the cloud)."""
    p = scene.fixture.points
    d = np.linalg.norm(p - scene.obstacle_centre, axis=1)
    ok = (d > scene.obstacle_radius + scene.h) & (d < scene.obstacle_radius + near)
    idx = np.random.default_rng(seed).choice(np.flatnonzero(ok), count, replace=False)
    return p[idx]


def _toward(scene: Scene, x: np.ndarray, centre: np.ndarray, speed: float) -> np.ndarray:
    d = centre - x
    return speed * d / np.linalg.norm(d)


# ------------------------------------------------------------------------------------------------
# Invariants for any command at any surface point


_component = st.one_of(
    st.floats(-0.2, 0.2),
    st.floats(-1e300, 1e300),
    st.sampled_from([0.0, math.nan, math.inf, -math.inf, 1e-300, 5e-324]),
)


_CONFIGS = (
    CONFIG,
    FixtureConfig(obstacle_margin=0.0002),  # two periods of travel at full speed
    FixtureConfig(speed_regulation=False, max_speed=0.3, obstacle_margin=0.001),
    FixtureConfig(guidance=False, force_regulation=False, control_period=0.005),
)


@st.composite
def _situations(draw):
    scene = draw(st.sampled_from(["plane", "dome"]))
    near = draw(st.booleans())  # half of the points close to the obstacle's border
    index = draw(st.integers(0, 10**9))
    offset = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3))
    cmd = draw(st.tuples(_component, _component, _component))
    assist = draw(st.one_of(st.none(), st.floats(0.0, 1.0)))
    config = draw(st.sampled_from(_CONFIGS))
    return scene, near, index, np.array(offset), np.array(cmd), assist, config


@settings(max_examples=400, deadline=None)
@given(_situations())
def test_invariants_for_any_command_and_point(plane, dome, situation):
    """Finite, tangent, within the speed and force caps; never toward an obstacle within the
    margin, nor faster toward it than a stop at ``wall_deceleration`` before the margin (and
    the backstop's) allows; one period's displacement never ends inside the obstacle;
    non-finite → hold."""
    name, near, index, offset, cmd, assist, config = situation
    scene = plane if name == "plane" else dome
    points = scene.fixture.points
    if near:
        r = np.linalg.norm(points - scene.obstacle_centre, axis=1) - scene.obstacle_radius
        points = points[np.abs(r) < 3 * scene.h]
    x = points[index % len(points)] + offset * scene.h
    s = scene.fixture.sample(x)
    out = filter_command(cmd, s, config, assist=assist)
    v = out.velocity
    assert v.shape == (3,) and np.all(np.isfinite(v)) and np.all(np.isfinite(out.guidance))
    assert math.isfinite(out.force_setpoint) and 0.0 <= out.force_setpoint <= config.max_force
    assert np.linalg.norm(v) <= config.max_speed * (1 + 1e-12)
    assert abs(v @ s.normal) <= 1e-12 * config.max_speed
    assert out.reason in LIMIT_REASONS
    if not np.all(np.isfinite(cmd)):
        assert out.hold and out.reason == "non_finite" and not v.any()
        return
    assert not out.hold
    if s.in_obstacle:
        assert out.reason == "escape" and v @ s.obstacle_direction > 0
        return
    d, nu = s.obstacle_distance, s.obstacle_direction
    period, margin = config.control_period, config.obstacle_margin
    room = max(0.0, d - margin)
    assert v @ nu <= room / period + 1e-12
    assert v @ nu <= math.sqrt(2.0 * config.wall_deceleration * room) + 1e-12  # a stop fits
    backstop = max(config.max_speed * period, config.backstop_margin)
    for b, *u in s.obstacle_facets:  # the backstop's rows brake too
        assert (
            v @ np.array(u)
            <= math.sqrt(2.0 * config.wall_deceleration * max(0.0, b - backstop)) + 1e-9
        )
    if d <= margin:
        assert v @ nu <= 1e-12
    # Along a wall: no faster than a stop at wall_deceleration within the least room, unless
    # moving away from that wall.
    rows = [(room, nu - (nu @ s.normal) * s.normal)]
    for b, *u in s.obstacle_facets:
        u = np.array(u)
        rows.append((max(0.0, b - backstop), u - (u @ s.normal) * s.normal))
    least, away = min(rows, key=lambda r: r[0])
    if v @ away >= 1e-12 * config.max_speed:
        cap = max(config.wall_slide_speed, math.sqrt(2.0 * config.wall_deceleration * least))
        assert np.linalg.norm(v) <= cap * (1 + 1e-9) + 1e-12
    after = s.point + v * period
    assert scene.region(after) != 1
    assert scene.region(scene.query.at(after).point) != 1


def test_many_random_starts_and_commands_never_enter_the_obstacle(scene):
    """60 starts within 2 cm of the obstacle, 250 steps each of a random operator: a stick
    that wanders, pushes at the obstacle and jumps, at random guidance weights. Tight margin
    (three periods of travel at full speed), so the fixture works close to the border."""
    config = FixtureConfig(obstacle_margin=3 * 0.1 * 0.001)
    rng = np.random.default_rng(11)
    entered, limited, closest = 0, 0, np.inf
    for x in _starts(scene, 60, seed=12, near=0.02):
        cmd = rng.normal(scale=0.05, size=3)
        alpha = float(rng.uniform(0, 1))
        for _ in range(250):
            if rng.uniform() < 0.05:
                cmd = _toward(scene, x, scene.obstacle_centre, float(rng.uniform(0.02, 0.5)))
            cmd = cmd + rng.normal(scale=0.01, size=3)
            s, out, x = _step(scene, x, cmd, config, assist=alpha)
            assert not s.in_obstacle
            closest = min(closest, s.obstacle_distance)
            limited += out.reason == "obstacle"
            entered += scene.region(x) == 1
    assert entered == 0
    # the constraint did act, and often (the flow barrier keeps guided commands off the border,
    # so less often than the commands alone would)
    assert limited > 150
    # and the tool came close to the margin (braking at wall_deceleration, a stop from 2 cm
    # takes about as long as a start's 250 steps; on the dome the closest is 3.06 margins)
    assert closest < 4 * config.obstacle_margin


@pytest.mark.parametrize("assist", [0.0, 0.5])
def test_pushing_straight_at_the_obstacle_never_enters(scene, assist):
    """The operator pushes at the obstacle's centre at full stick for 0.6 s from 16 starts; with
    α = 0.5 the flow pulls toward the target meanwhile. The tool stops at the margin (or where
    it started, if that was already within it)."""
    config = FixtureConfig(obstacle_margin=0.002)
    for x in _starts(scene, 16, seed=21, near=0.015):
        start = scene.fixture.sample(x).obstacle_distance
        for _ in range(600):
            cmd = _toward(scene, x, scene.obstacle_centre, 0.2)
            s, _, x = _step(scene, x, cmd, config, assist=assist)
            assert not s.in_obstacle
            assert scene.region(x) != 1
        assert s.obstacle_distance >= 0.95 * min(start, config.obstacle_margin)


# ------------------------------------------------------------------------------------------------
# Clearance: the facets hold every obstacle point's cell


def test_facets_and_free_radius_hold_the_whole_obstacle_territory(plane):
    """Dense probes classified by the guidance query: every probe inside the obstacle lies in one
    of the sample's facet half-spaces or beyond its free radius (the backstop's guarantee), and
    the smooth obstacle_distance is within a spacing of the distance to the nearest such probe."""
    scene = plane
    g = np.arange(0.04, 0.16, 0.0005)
    probes = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    inside = probes[scene.query.many(probes)["region"] == 1]
    rng = np.random.default_rng(5)
    for x in _starts(scene, 80, seed=6, near=0.02) + rng.uniform(-1, 1, (80, 3)) * [1, 1, 0] * 1e-3:
        s = scene.fixture.sample(x)
        if s.in_obstacle:
            continue
        delta = inside - s.point
        held = np.linalg.norm(delta, axis=1) >= s.obstacle_free_radius
        for b, *u in s.obstacle_facets:
            held |= delta @ np.asarray(u) >= b
        assert held.all()
        true = np.min(np.linalg.norm(delta, axis=1))
        assert abs(s.obstacle_distance - true) <= scene.h
        assert s.obstacle_facets[0, 0] <= true  # the nearest facet is a lower bound


@pytest.mark.parametrize("name", ["plane", "dome"])
def test_facets_found_cell_by_cell_are_those_of_every_obstacle_point(name, request):
    """The facet search visits the obstacle points in shells of grid cells around the point
    and stops where pruning allows: the same facets as visiting every point (one cell)."""
    from teleop_vf.control.fixture import _facet_kernel
    from teleop_vf.field.query import query_grid

    scene = request.getfixturevalue(name)
    f = scene.fixture
    assert np.count_nonzero(np.diff(f.obstacle_grid.start)) > 1  # more than one cell
    one = query_grid(f.obstacle_points, 1e3)
    assert np.count_nonzero(np.diff(one.start)) == 1 and np.array_equal(
        one.order, np.arange(len(one.order))
    )
    rng = np.random.default_rng(3)
    starts = _starts(scene, 60, seed=9, near=0.03)
    for x in starts + rng.normal(0.0, 0.002, starts.shape):
        i = f.query.at(x).index
        if f.obstacle[i]:
            continue
        p = f.query.points[i]
        a, b = np.empty((7, 4)), np.empty((7, 4))
        args = (f.obstacle_points, f.obstacle_free_points)
        g = f.obstacle_grid
        _facet_kernel(x, p, *args, g.origin, g.cell, g.dims, g.start, a)
        _facet_kernel(x, p, *args, one.origin, one.cell, one.dims, one.start, b)
        np.testing.assert_array_equal(a[:, 0], b[:, 0])


def test_far_from_the_obstacle_the_backstop_is_coarse_but_a_lower_bound(plane):
    scene = plane
    x = np.array([0.02, 0.02, 0.0])
    s = scene.fixture.sample(x)
    true = np.linalg.norm(x - scene.obstacle_centre) - scene.obstacle_radius
    assert s.obstacle_facets.shape == (1, 4)
    assert scene.fixture.reach <= s.obstacle_free_radius == s.obstacle_facets[0, 0] <= true
    assert abs(s.obstacle_distance - true) <= scene.h
    assert s.obstacle_direction @ (scene.obstacle_centre - x) > 0


# ------------------------------------------------------------------------------------------------
# Guidance


def _autonomous(scene: Scene, x: np.ndarray, config: FixtureConfig, steps: int):
    """α = 1 and zero operator input: (reached the target, steps, steps inside the obstacle)."""
    entries = 0
    for k in range(steps):
        x = _step(scene, x, np.zeros(3), config, assist=1.0)[2]
        x = scene.query.at(x).point
        region = scene.region(x)
        entries += region == 1
        if region == 2:
            return True, k, entries
    return False, steps, entries


def _crosses(a: np.ndarray, b: np.ndarray, centre: np.ndarray, radius: float) -> bool:
    t = np.linspace(0, 1, 200)[:, None]
    return bool(np.any(np.linalg.norm(a + t * (b - a) - centre, axis=1) < radius))


def test_autonomous_guidance_reaches_the_target_around_the_obstacle_on_the_plane(plane):
    """From six starts, two of them behind the obstacle (the straight line to the target
    crosses it), at 5 ms per step."""
    scene = plane
    config = FixtureConfig(control_period=0.005)
    starts = [(0.02, 0.1), (0.03, 0.095), (0.02, 0.02), (0.1, 0.18), (0.18, 0.18), (0.06, 0.04)]
    behind = 0
    for sx, sy in starts:
        x = np.array([sx, sy, 0.0])
        behind += _crosses(x, scene.target_centre, scene.obstacle_centre, scene.obstacle_radius)
        reached, k, entries = _autonomous(scene, x, config, 3000)
        assert reached and entries == 0, (sx, sy, k, entries)
    assert behind >= 2


def test_autonomous_guidance_reaches_the_target_around_the_pole_on_the_dome(dome):
    scene = dome
    config = FixtureConfig(control_period=0.005)
    for phi in (180.0, 175.0, 150.0, 220.0, 100.0):
        x = _on_sphere(60, phi)
        reached, k, entries = _autonomous(scene, x, config, 4000)
        assert reached and entries == 0, (phi, k, entries)


def test_full_assist_without_input_moves_along_the_flow_at_the_speed_setpoint(plane):
    s = plane.fixture.sample(np.array([0.05, 0.1, 0.0]))
    assert s.obstacle_distance > 2 * CONFIG.obstacle_margin and np.linalg.norm(s.flow) > 0.99
    out = filter_command(np.zeros(3), s, CONFIG, assist=1.0)
    np.testing.assert_allclose(out.velocity, s.speed * s.flow, atol=1e-15)
    assert out.assist == 1.0 and out.reason == "free"
    half = filter_command(np.zeros(3), s, CONFIG, assist=0.5)
    np.testing.assert_allclose(half.velocity, 0.5 * s.speed * s.flow, atol=1e-15)
    none = filter_command(np.zeros(3), s, CONFIG, assist=0.0)
    assert not none.velocity.any()


def test_no_guidance_inside_the_target(plane):
    """The target does not act inside: the operator alone, even at α = 1."""
    s = plane.fixture.sample(plane.target_centre)
    assert s.region == "goal" and not s.flow.any()
    assert not filter_command(np.zeros(3), s, CONFIG, assist=1.0).velocity.any()
    cmd = np.array([0.0, 0.05, 0.0])
    out = filter_command(cmd, s, CONFIG, assist=1.0)
    assert out.assist == 0.0 and out.velocity[1] > 0


def test_inside_the_obstacle_the_tool_is_pushed_out(scene):
    """Started deep inside, the operator pushing at the centre the whole time: out within the
    time the escape speed needs, and never back in."""
    config = FixtureConfig(control_period=0.005)
    inner = scene.fixture.points[
        np.linalg.norm(scene.fixture.points - scene.obstacle_centre, axis=1)
        < 0.5 * scene.obstacle_radius
    ]
    for x in inner[:: max(1, len(inner) // 6)]:
        out_at = None
        for k in range(400):
            s, out, x = _step(scene, x, _toward(scene, x, scene.obstacle_centre, 0.2), config)
            if s.in_obstacle:
                assert out.reason == "escape"
                assert out.velocity @ s.obstacle_direction >= config.escape_speed * (1 - 1e-9)
                assert out_at is None  # never back in
            elif out_at is None:
                out_at = k
        assert out_at is not None and out_at * 0.005 * config.escape_speed < 0.03


# ------------------------------------------------------------------------------------------------
# Force and speed regulation


def test_force_setpoint_is_the_diffused_force_at_the_point(scene):
    """The sample's force is the force field's own query at the point, and the setpoint is it
    (the field stays between its region values, 5 and 20 N, below the cap)."""
    force_query = FieldQuery.from_result(scene.force)
    rng = np.random.default_rng(9)
    points = scene.fixture.points
    for x in points[rng.integers(0, len(points), 60)] + rng.normal(scale=scene.h, size=(60, 3)):
        s = scene.fixture.sample(x)
        expected = force_query.at(x).value
        assert s.force == pytest.approx(expected, rel=1e-12)
        out = filter_command(np.array([0.01, 0.0, 0.0]), s, CONFIG)
        assert 5.0 - 1e-9 <= expected <= 20.0 + 1e-9
        assert out.force_setpoint == pytest.approx(expected, rel=1e-12)


def test_force_is_capped_and_defaults_without_regulation(plane):
    s = plane.fixture.sample(np.array([0.04, 0.16, 0.0]))  # the 20 N region
    assert s.region == "firm" and s.force == pytest.approx(20.0)
    cmd = np.zeros(3)
    assert filter_command(cmd, s, FixtureConfig(max_force=12.0)).force_setpoint == 12.0
    off = FixtureConfig(force_regulation=False, default_force=7.0)
    assert filter_command(cmd, s, off).force_setpoint == 7.0


def test_speed_regulation_keeps_the_direction_and_scales_with_the_stick(plane):
    """α = 0 away from obstacles: a full stick moves at the diffused speed in the operator's
    (tangential) direction, half a stick at half of it, a released stick stops."""
    for x, region, speed in (((0.04, 0.04, 0.0), "soft", 0.02), ((0.04, 0.16, 0.0), "firm", 0.08)):
        s = plane.fixture.sample(np.array(x))
        assert s.region == region and s.speed == pytest.approx(speed)
        direction = np.array([0.6, -0.8, 0.0])
        for stick, expected in ((1.0, speed), (3.0, speed), (0.5, 0.5 * speed), (0.0, 0.0)):
            cmd = stick * CONFIG.default_speed * direction + np.array([0, 0, 0.3])  # + normal
            out = filter_command(cmd, s, CONFIG, assist=0.0)
            np.testing.assert_allclose(out.velocity, expected * direction, atol=1e-15)
            assert out.speed_setpoint == pytest.approx(speed)
    off = filter_command(
        np.array([0.07, 0.0, 0.0]), s, FixtureConfig(speed_regulation=False), assist=0.0
    )
    np.testing.assert_allclose(off.velocity, [0.07, 0.0, 0.0], atol=1e-15)


def test_speed_is_capped_by_norm_keeping_the_direction(plane):
    s = plane.fixture.sample(np.array([0.04, 0.16, 0.0]))
    config = FixtureConfig(speed_regulation=False, max_speed=0.05)
    out = filter_command(np.array([3.0, 4.0, 0.0]), s, config, assist=0.0)
    np.testing.assert_allclose(out.velocity, [0.03, 0.04, 0.0], atol=1e-15)
    huge = filter_command(np.array([1e300, -1e300, 1e300]), s, config, assist=0.0)
    np.testing.assert_allclose(huge.velocity, 0.05 * np.array([1, -1, 0]) / np.sqrt(2))


# ------------------------------------------------------------------------------------------------
# Holds and bad input


def test_disabled_holds_with_the_last_safe_force(plane):
    s = plane.fixture.sample(np.array([0.05, 0.1, 0.0]))
    out = filter_command(np.array([0.05, 0.0, 0.0]), s, CONFIG, assist=1.0, enabled=False)
    assert isinstance(out, FilteredCommand)
    assert out.hold and out.reason == "disabled" and not out.velocity.any()
    assert out.force_setpoint == CONFIG.default_force
    kept = filter_command(np.zeros(3), s, CONFIG, enabled=False, last_force=13.5)
    assert kept.force_setpoint == 13.5
    assert filter_command(np.zeros(3), s, CONFIG, enabled=False, last_force=99).force_setpoint == 30
    nan = filter_command(np.zeros(3), s, CONFIG, enabled=False, last_force=math.nan)
    assert nan.force_setpoint == CONFIG.default_force


RETREAT = FixtureConfig(on_hold="retreat", retreat_distance=0.01, retreat_speed=0.02)


def test_a_retreat_hold_lifts_off_along_the_normal_then_stands_still(dome):
    x = _on_sphere(40, 30)
    s = dome.fixture.sample(x)
    lift, path, outs = 0.0, np.zeros(3), []
    for _ in range(700):  # 0.7 s; the lift takes 0.5 s
        out = filter_command(np.array([0.05, 0.0, -0.1]), s, RETREAT, enabled=False, lift=lift)
        outs.append(out)
        path += out.velocity * RETREAT.control_period
        lift = out.lift
    assert all(o.hold and o.retreat and o.reason == "disabled" for o in outs)
    assert all(o.force_setpoint == 0.0 and not o.guidance.any() for o in outs)
    # Straight out along the normal, at the retreat speed, by exactly the distance; then still.
    np.testing.assert_allclose(path, 0.01 * s.normal, atol=1e-15)
    np.testing.assert_allclose(outs[0].velocity, 0.02 * s.normal, atol=1e-15)
    assert lift == pytest.approx(0.01, abs=1e-12) and not outs[-1].velocity.any()
    assert sum(o.velocity.any() for o in outs) == 500
    # The hold ends: the fixture's own command again, and the next hold starts afresh.
    back = filter_command(np.array([0.01, 0.0, 0.0]), s, RETREAT, lift=lift)
    assert not back.hold and not back.retreat and back.lift == 0.0
    assert back.force_setpoint == pytest.approx(s.force)
    # A hold that is not a retreat keeps the force and never moves (the default).
    kept = filter_command(np.zeros(3), s, CONFIG, enabled=False, last_force=7.0, lift=0.004)
    assert not kept.retreat and kept.force_setpoint == 7.0 and not kept.velocity.any()


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.booleans(),  # enabled
            st.tuples(*[st.floats(-0.2, 0.2)] * 3),
            st.integers(0, 10**9),
        ),
        min_size=1,
        max_size=200,
    ),
    st.one_of(st.floats(-1.0, 1.0), st.sampled_from([math.nan, math.inf, -math.inf])),
    st.floats(0.0, 0.05),
    st.floats(1e-3, 0.1),
)
def test_a_retreat_never_points_into_the_surface_nor_lifts_beyond_the_distance(
    dome, steps, first_lift, distance, speed
):
    """Any run of commands and deadman changes, from any (even corrupt) carried-over lift:
    held steps move only outward, no faster than retreat_speed, and one hold's lift adds up
    to at most retreat_distance."""
    config = FixtureConfig(on_hold="retreat", retreat_distance=distance, retreat_speed=speed)
    points = dome.fixture.points
    lift, total = first_lift, 0.0
    for enabled, cmd, index in steps:
        s = dome.fixture.sample(points[index % len(points)])
        out = filter_command(np.array(cmd), s, config, enabled=enabled, lift=lift)
        assert out.retreat == (not enabled) and 0.0 <= out.lift <= distance
        if enabled:
            total = 0.0
        else:
            v = out.velocity
            outward = v @ s.normal
            assert outward >= 0.0 and np.linalg.norm(v) <= speed * (1 + 1e-12)
            np.testing.assert_allclose(v, outward * s.normal, atol=1e-15)
            total += outward * config.control_period
            assert total <= distance * (1 + 1e-12) + 1e-18
        lift = out.lift


@pytest.mark.parametrize(
    "change",
    [
        {"point": np.array([np.nan, 0.0, 0.0])},
        {"normal": np.array([0.0, np.inf, 1.0])},
        {"normal": np.zeros(3)},
        {"flow": np.array([np.nan, 0.0, 0.0])},
        {"force": math.nan},
        {"speed": -math.inf},
        {"obstacle_distance": math.nan},
        {"obstacle_direction": np.array([0.0, np.nan, 0.0])},
        {"obstacle_facets": np.array([[np.nan, 1.0, 0.0, 0.0]])},
        {"obstacle_free_radius": math.nan},
    ],
)
def test_a_corrupt_sample_holds(plane, change):
    s = dataclasses.replace(plane.fixture.sample(np.array([0.06, 0.1, 0.0])), **change)
    out = filter_command(np.array([0.01, 0.0, 0.0]), s, CONFIG, last_force=8.0)
    assert out.hold and out.reason == "non_finite" and not out.velocity.any()
    assert out.force_setpoint == 8.0
    # A retreat lifts along a usable normal and otherwise stands still, pressing nothing.
    up = filter_command(np.array([0.01, 0.0, 0.0]), s, RETREAT, last_force=8.0)
    assert up.hold and up.retreat and up.reason == "non_finite" and up.force_setpoint == 0.0
    if "normal" in change:
        assert not up.velocity.any() and up.lift == 0.0
    else:
        np.testing.assert_allclose(up.velocity, [0.0, 0.0, RETREAT.retreat_speed], atol=1e-15)


@pytest.mark.parametrize("assist", [math.nan, math.inf])
def test_a_non_finite_assist_holds(plane, assist):
    s = plane.fixture.sample(np.array([0.05, 0.1, 0.0]))
    out = filter_command(np.zeros(3), s, CONFIG, assist=assist)
    assert out.hold and out.reason == "non_finite"


def test_the_filter_is_a_pure_function(plane):
    s = plane.fixture.sample(np.array([0.06, 0.1, 0.0]))
    cmd = np.array([0.1, 0.0, 0.0])
    first = filter_command(cmd, s, CONFIG, assist=0.3)
    for _ in range(3):
        filter_command(np.array([np.nan, 0, 0]), s, CONFIG)
        filter_command(-cmd, s, CONFIG, enabled=False)
    again = filter_command(cmd, s, CONFIG, assist=0.3)
    for name in ("velocity", "guidance"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    for name in ("force_setpoint", "speed_setpoint", "assist", "region", "hold", "reason"):
        assert getattr(first, name) == getattr(again, name)
    np.testing.assert_array_equal(cmd, [0.1, 0.0, 0.0])  # the input is untouched
    with pytest.raises(ValueError):
        first.velocity[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.hold = True  # type: ignore[misc]


# ------------------------------------------------------------------------------------------------
# Construction


def test_fields_that_are_absent_fall_back_to_the_config(plane):
    only_force = FixtureField.from_results(force=plane.force)
    s = only_force.sample(np.array([0.1, 0.1, 0.0]))  # the guidance obstacle: not known here
    assert s.speed is None and not s.guided and not s.in_obstacle
    assert s.obstacle_distance == math.inf and s.region == "free"
    out = filter_command(np.array([0.2, 0.0, 0.0]), s, CONFIG, assist=1.0)
    np.testing.assert_allclose(out.velocity, [CONFIG.default_speed, 0.0, 0.0], atol=1e-15)
    assert out.assist == 0.0 and out.speed_setpoint == CONFIG.default_speed

    only_guidance = FixtureField.from_results(guidance=plane.guidance)
    g = only_guidance.sample(np.array([0.1, 0.1, 0.0]))
    assert g.force is None and g.in_obstacle and g.region == "hole"
    assert filter_command(np.zeros(3), g, CONFIG).force_setpoint == CONFIG.default_force


def test_a_field_on_another_cleaning_is_interpolated_onto_the_base_cloud(plane):
    spec = dataclasses.replace(plane.force.spec, cleaning=CleaningSpec(voxel_size=0.006))
    coarse = compute_field(plane.cloud, spec)
    assert len(coarse.surface.points) < len(plane.guidance.surface.points)
    fixture = FixtureField.from_results(force=coarse, guidance=plane.guidance)
    q = FieldQuery.from_result(coarse)
    slope = float(np.max(np.linalg.norm(coarse.gradient, axis=1)))
    for x in _starts(plane, 20, seed=2, near=0.06):
        assert fixture.sample(x).force == pytest.approx(q.at(x).value, abs=3 * slope * 0.006)


def test_bad_bundles_and_configs_are_rejected(plane):
    with pytest.raises(ValueError, match="at least one"):
        FixtureField.from_results()
    with pytest.raises(ValueError, match="no behaviour"):
        FixtureField.from_results(force=plane.guidance)
    with pytest.raises(ValueError, match="no guidance"):
        FixtureField.from_results(guidance=plane.force)
    for bad in (
        {"max_speed": -1.0},
        {"max_force": math.nan},
        {"default_force": 50.0},
        {"assist": 1.5},
        {"obstacle_margin": 1e-5},
        {"escape_speed": 1.0},
        {"control_period": 0.0},
        {"default_speed": True},
        {"on_hold": "fly"},
        {"retreat_distance": -0.01},
        {"retreat_speed": 0.0},
        {"retreat_speed": 0.5},
        {"retreat_distance": math.inf},
        {"stroke_damping": 1.5},
        {"stroke_damping": -0.1},
        {"stroke_confidence": 0.0},
        {"stroke_confidence": 2.0},
        {"axis_rate_deg": 0.0},
        {"max_tilt_deg": 90.0},
        {"max_tilt_deg": math.nan},
    ):
        with pytest.raises(ValueError):
            FixtureConfig(**bad)
    with pytest.raises(ValueError, match="no direction"):
        FixtureField.from_results(direction=plane.force)
    with pytest.raises(ValueError, match="no orientation"):
        FixtureField.from_results(orientation=plane.guidance)


def test_sample_layout(plane):
    s = plane.fixture.sample(np.array([0.06, 0.1, 0.001]))
    assert isinstance(s, FixtureSample)
    assert abs(s.point[2]) < 1e-12  # projected onto the plane
    assert abs(np.linalg.norm(s.normal) - 1) < 1e-12
    assert abs(np.linalg.norm(s.flow) - 1) < 1e-9 and abs(s.flow @ s.normal) < 1e-9
    assert abs(s.obstacle_direction @ s.normal) < 1e-9
    assert s.obstacle_facets.shape[1] == 4 and s.obstacle_free_radius >= s.obstacle_distance
    assert s.obstacle_direction @ (plane.obstacle_centre - s.point) > 0
    assert not s.point.flags.writeable


# ------------------------------------------------------------------------------------------------
# The FixtureFilter LeafSystem with Meshcat's controls


@pytest.mark.drake
def test_meshcat_sliders_override_the_filters_assist_and_switches(plane):
    from pydrake.common.value import AbstractValue
    from pydrake.geometry import Meshcat, MeshcatParams
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from teleop_vf.systems.fixture import STATUS_FIELDS, FixtureFilter, no_overrides
    from teleop_vf.systems.visualization import MeshcatFixtureControls

    meshcat = Meshcat(MeshcatParams(port=0))
    builder = DiagramBuilder()
    fixture = builder.AddSystem(FixtureFilter(CONFIG))
    controls = builder.AddSystem(MeshcatFixtureControls(meshcat, CONFIG, period=0.05))
    builder.Connect(controls.get_output_port(), fixture.GetInputPort("fixture_overrides"))
    for name in ("operator_command", "tool_position", "fixture_field"):
        builder.ExportInput(fixture.GetInputPort(name), name)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    root = simulator.get_mutable_context()
    # Pushing straight at the obstacle from within the margin of its border, asking for α = 0.
    x = np.array([0.066, 0.1, 0.0])
    cmd = np.array([0.05, 0.0, 0.0])
    command = np.r_[cmd, np.zeros(3), 1.0, 0.0]
    diagram.GetInputPort("operator_command").FixValue(root, command)
    diagram.GetInputPort("tool_position").FixValue(root, x)
    diagram.GetInputPort("fixture_field").FixValue(root, AbstractValue.Make(plane.fixture))
    context = fixture.GetMyContextFromRoot(root)
    s = plane.fixture.sample(x)

    def advance(t):
        simulator.AdvanceTo(t)
        status = dict(zip(STATUS_FIELDS, fixture.GetOutputPort("fixture_status").Eval(context)))
        return fixture.GetOutputPort("tool_velocity_command").Eval(context), status

    v, status = advance(0.02)  # the sliders start at the scenario's: as without Meshcat
    expected = filter_command(cmd, s, CONFIG, assist=0.0)
    assert expected.reason == "obstacle"
    np.testing.assert_allclose(v, expected.velocity, atol=1e-15)
    assert LIMIT_REASONS[int(status["reason"])] == "obstacle" and status["assist"] == 0.0
    assert fixture.GetOutputPort("force_setpoint").Eval(context)[0] == pytest.approx(s.force)

    meshcat.SetSliderValue(MeshcatFixtureControls.SWITCHES["forbidden"], 0.0)
    meshcat.SetSliderValue(MeshcatFixtureControls.ASSIST, 1.0)
    v, status = advance(0.1)  # polled at 20 Hz
    free = filter_command(cmd, s, dataclasses.replace(CONFIG, forbidden=False), assist=1.0)
    assert free.reason == "free" and status["assist"] == 1.0
    assert LIMIT_REASONS[int(status["reason"])] == "free"
    np.testing.assert_allclose(v, free.velocity, atol=1e-15)

    meshcat.SetSliderValue(MeshcatFixtureControls.SWITCHES["guidance"], 0.0)
    meshcat.SetSliderValue(MeshcatFixtureControls.ASSIST, -1.0)  # the left end: the operator's
    meshcat.SetSliderValue(MeshcatFixtureControls.SWITCHES["force_regulation"], 0.0)
    _, status = advance(0.2)
    assert status["assist"] == 0.0
    force = fixture.GetOutputPort("force_setpoint").Eval(context)[0]
    assert force == CONFIG.default_force != pytest.approx(s.force)

    # Without the controls (the port unconnected) or with nothing overridden: the config's.
    alone = FixtureFilter(CONFIG)
    ctx = alone.CreateDefaultContext()
    alone.GetInputPort("operator_command").FixValue(ctx, command)
    alone.GetInputPort("tool_position").FixValue(ctx, x)
    alone.GetInputPort("fixture_field").FixValue(ctx, AbstractValue.Make(plane.fixture))
    for overrides in (None, no_overrides()):
        if overrides is not None:
            alone.GetInputPort("fixture_overrides").FixValue(ctx, overrides)
        update = alone.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().get_value()
        np.testing.assert_allclose(update[0:3], expected.velocity, atol=1e-15)


@pytest.mark.drake
@settings(max_examples=400, deadline=None)
@given(
    name=st.sampled_from(["plane", "dome", "walled", "stroked", "valley"]),
    where=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(-0.012, 0.012)),
    cmd=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    enable=st.sampled_from([1.0, 1.0, 1.0, 0.0]),
    assist=st.sampled_from([math.nan, 0.0, 0.4, 1.0]),
    tilt=st.floats(0.0, 0.5),
    config=st.sampled_from([CONFIG, *_CONFIGS, dataclasses.replace(CONFIG, on_hold="retreat")]),
    steps=st.integers(1, 3),
)
def test_the_compiled_step_gives_the_python_steps_values(
    request, name, where, cmd, enable, assist, tilt, config, steps
):
    """The filter's compiled step (:class:`FixtureStep`) and its Python path give the same
    state from the same inputs and state, over fields with obstacles, a scan edge, a stroke
    and a tool axis, and a rising surface; anywhere from on the surface to off the scan, and
    for several steps in a row (the normal's filter, the axis, the counters carried on)."""
    from pydrake.common.value import AbstractValue

    from teleop_vf.systems.fixture import FixtureFilter

    scenes = {"walled": "plane", "stroked": "plane", "valley": None}
    scene = request.getfixturevalue(scenes.get(name, name) or name)
    field = {
        "walled": lambda: request.getfixturevalue("walled"),
        "stroked": lambda: request.getfixturevalue("stroked").fixture,
        "valley": lambda: scene,
    }.get(name, lambda: scene.fixture)()
    config = dataclasses.replace(config, orientation=True)
    points, normals = field.points, field.query.normals
    i = int(where[0] * (len(points) - 1))
    x = points[i] + where[2] * normals[i] + 0.004 * where[1] * np.array([1.0, -1.0, 0.0])
    command = np.r_[cmd, np.zeros(3), enable, assist]
    axis = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])
    updates = []
    for compiled in (True, False):
        fixture = FixtureFilter(config, compiled=compiled)
        ctx = fixture.CreateDefaultContext()
        fixture.GetInputPort("operator_command").FixValue(ctx, command)
        fixture.GetInputPort("tool_position").FixValue(ctx, x)
        fixture.GetInputPort("fixture_field").FixValue(ctx, AbstractValue.Make(field))
        fixture.GetInputPort("tool_axis").FixValue(ctx, axis)
        values = []
        for _ in range(steps):
            update = fixture.EvalUniquePeriodicDiscreteUpdate(ctx)
            ctx.SetDiscreteState(update)
            values.append(np.concatenate([update.get_vector(g).get_value() for g in range(6)]))
        updates.append(np.array(values))
    np.testing.assert_allclose(updates[0], updates[1], rtol=0, atol=1e-12, equal_nan=True)


@pytest.mark.drake
def test_the_filter_holds_a_tool_far_from_the_scanned_surface(plane):
    """The LeafSystem passes the tool's distance from its contact point on: beyond
    off_scan_distance it holds (reason off_scan); back near the surface it moves again."""
    from pydrake.common.value import AbstractValue

    from teleop_vf.systems.fixture import STATUS_FIELDS, FixtureFilter

    fixture = FixtureFilter(CONFIG)
    ctx = fixture.CreateDefaultContext()
    fixture.GetInputPort("operator_command").FixValue(ctx, np.r_[0.02, 0.0, 0.0, 0, 0, 0, 1, 0])
    fixture.GetInputPort("fixture_field").FixValue(ctx, AbstractValue.Make(plane.fixture))
    for height, held in (
        (0.5 * CONFIG.off_scan_distance, False),
        (1.5 * CONFIG.off_scan_distance, True),
    ):
        fixture.GetInputPort("tool_position").FixValue(ctx, np.array([0.1, 0.1, height]))
        update = fixture.EvalUniquePeriodicDiscreteUpdate(ctx)
        status = dict(zip(STATUS_FIELDS, update.get_vector(3).get_value()))
        assert bool(status["hold"]) == held
        assert (LIMIT_REASONS[int(status["reason"])] == "off_scan") == held
        assert (np.linalg.norm(update.get_vector(0).get_value()) == 0.0) == held


# ------------------------------------------------------------------------------------------------
# The scan's edge is a wall


def test_specks_of_the_scans_edge_throw_no_band_and_holes_wider_than_the_tip_do():
    """A hole of a few missing points flags a boundary point or two; a tip of 1 cm radius
    rests on its rim, so it is no edge. A hole 4 cm across is one."""
    g = jittered_grid(50, 50, spacing=0.004, jitter=0.25, seed=3)
    p = g.points
    speck = np.array([0.06, 0.14, 0.0])
    hole = np.array([0.14, 0.06, 0.0])
    keep = (np.linalg.norm(p - hole, axis=1) > 0.02) & (np.linalg.norm(p - speck, axis=1) > 0.009)
    cloud = PointCloud(p[keep])
    surface = compute_field(
        cloud, FieldSpec(regions=(RegionSpec("a", _disc((0.1, 0.1, 0.0), 0.01), value=1.0),))
    ).surface
    q = surface.points
    edge = np.asarray(surface.edge.mask)
    near = np.linalg.norm(q - speck, axis=1) < 0.015
    assert edge[near].any()  # the speck is on the boundary
    band = scan_edge(surface, 0.01).band
    assert not band[np.linalg.norm(q - speck, axis=1) < 0.012].any()
    ring = np.abs(np.linalg.norm(q - hole, axis=1) - 0.02) < 0.006
    assert band[ring].all()
    every = scan_edge(surface, 0.01, min_extent=0.0).band  # every boundary point counts
    assert every[near & edge].all() and (band <= every).all()


@pytest.fixture(scope="module")
def cropped_planes() -> dict[float, object]:
    """The surfaces of one jittered 20 cm square cut back at one side by 0, 6 and 12 mm: the
    scan's edge there jumps inward from one cloud to the next."""
    g = jittered_grid(50, 50, spacing=0.004, jitter=0.25, seed=5)
    spec = FieldSpec(regions=(RegionSpec("a", _disc((0.1, 0.1, 0.0), 0.01), value=1.0),))
    return {
        cut: compute_field(PointCloud(g.points[g.points[:, 0] >= cut]), spec).surface
        for cut in (0.0, 0.006, 0.012)
    }


@pytest.mark.parametrize("step", [0.001, 0.0025])
def test_the_scans_edge_moves_at_most_one_step_per_cloud(cropped_planes, step):
    w = 0.01
    first = scan_edge(cropped_planes[0.0], w, step=step)
    # The same cloud again: the limit changes nothing.
    again = scan_edge(cropped_planes[0.0], w, previous=first, step=step)
    np.testing.assert_array_equal(again.band, first.band)
    for cut in (0.006, 0.012):
        surface = cropped_planes[cut]
        raw = scan_edge(surface, w)
        edge, clouds = first, 0
        while True:
            new = scan_edge(surface, w, previous=edge, step=step)
            _, j = cKDTree(edge.points).query(new.points)
            assert (new.distance >= np.minimum(edge.distance[j], edge.cap) - step - 1e-12).all()
            assert (new.band <= raw.band).all()  # never more band than the cloud's own
            clouds += 1
            if np.array_equal(new.band, raw.band) or clouds > 20:
                break
            edge = new
        # It does arrive: the jump of `cut` (the band's new inner rim) in about cut/step clouds.
        assert np.array_equal(new.band, raw.band) and clouds <= math.ceil((cut + 0.004) / step) + 1
    # Receding (the cut cloud, then the whole square again and again): at most a step farther
    # per cloud, never less band than the square's own, back to it in about cut/step clouds.
    edge, clouds = scan_edge(cropped_planes[0.012], w), 0
    while clouds < 20:
        clouds += 1
        new = scan_edge(cropped_planes[0.0], w, previous=edge, step=step)
        _, j = cKDTree(edge.points).query(new.points)
        farther = np.minimum(new.distance, new.cap) - np.minimum(edge.distance[j], new.cap)
        assert (farther <= step + 1e-12).all()
        assert (new.band >= first.band).all()
        edge = new
        if np.array_equal(new.band, first.band):
            break
    assert np.array_equal(new.band, first.band) and clouds <= math.ceil(0.016 / step) + 1
    assert clouds > 1  # not at once


@pytest.fixture(scope="module")
def walled(plane) -> FixtureField:
    """The plane's force field with the band along its open boundary (the square's border: the
    scan's edge) forbidden, one tip radius wide."""
    band = scan_edge(plane.force.surface, 0.01).band
    return FixtureField.from_results(force=plane.force, forbidden={SCAN_EDGE: band})


def test_the_band_along_the_scans_edge_is_a_forbidden_region(plane, walled):
    p = walled.points
    border = np.minimum(
        p[:, :2].min(axis=1) - p[:, :2].min(), p[:, :2].max() - p[:, :2].max(axis=1)
    )
    in_band = np.array([walled.region_names[c] == SCAN_EDGE for c in walled.query.region])
    assert in_band.any() and walled.obstacle[in_band].all()
    # The square's border, a band of about 1 cm (jittered grid, 4 mm spacing).
    assert border[in_band].max() < 0.012 and border[~in_band].min() > 0.006
    s = walled.sample(p[np.argmin(border)])
    out = filter_command(np.array([0.05, 0.0, 0.0]), s, CONFIG, assist=0.0)
    assert s.region == SCAN_EDGE and out.region == SCAN_EDGE and out.reason == "scan_edge"
    assert out.velocity @ s.obstacle_direction > 0  # out of the band, inward


@settings(max_examples=60, deadline=None)
@given(
    start=st.tuples(st.floats(0.03, 0.17), st.floats(0.03, 0.17)),
    heading=st.floats(0.0, 2 * math.pi),
    turns=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=6),
    speed=st.floats(0.01, 0.5),
)
def test_no_command_sequence_crosses_the_scans_edge(walled, start, heading, turns, speed):
    """An operator heading anywhere (towards the edge too), turning now and then, at up to five
    times the cap: the contact point slides along the band's border or stops there, never
    entering it nor leaving the scanned square."""
    config = FixtureConfig(max_speed=0.1, control_period=0.004)
    x = np.array([*start, 0.0])
    for turn in turns:
        heading += turn
        cmd = speed * np.array([math.cos(heading), math.sin(heading), 0.0])
        for _ in range(100):
            s = walled.sample(x)
            out = filter_command(cmd, s, config, assist=0.0)
            assert s.region != SCAN_EDGE
            x = s.point + out.velocity * config.control_period
    assert walled.sample(x).region != SCAN_EDGE
    assert np.all(x[:2] > 0.0) and np.all(x[:2] < 0.2)


def test_a_tool_far_from_the_scanned_surface_holds_off_scan(walled):
    x = walled.points[len(walled.points) // 2]
    s = walled.sample(x + np.array([0.0, 0.0, 0.05]))
    out = filter_command(np.array([0.05, 0.0, 0.0]), s, CONFIG, gap=0.05, last_force=7.0)
    assert out.hold and out.reason == "off_scan" and not out.velocity.any()
    assert out.force_setpoint == 7.0
    inside = filter_command(np.array([0.05, 0.0, 0.0]), s, CONFIG, gap=0.01)
    assert not inside.hold
    nan = filter_command(np.array([0.05, 0.0, 0.0]), s, CONFIG, gap=math.nan)
    assert nan.hold and nan.reason == "off_scan"


# ------------------------------------------------------------------------------------------------
# The stroke (a direction field) and the tool axis (an orientation field)

#: The plane's stroke: along x on the left, 40° off it on the right (the same sense, so the
#: vector heat method turns one into the other between them); the tool axis upright on the left
#: and tilted 30° toward +y on the right.
_SLANT = math.radians(40.0)


@dataclasses.dataclass(frozen=True)
class Stroked:
    fixture: FixtureField  # direction and orientation only
    guided: FixtureField  # with the plane's guidance (its obstacle) and force
    direction: FieldResult
    orientation: FieldResult


@pytest.fixture(scope="module")
def stroked(plane) -> Stroked:
    left, right = (0.04, 0.1, 0.0), (0.16, 0.1, 0.0)
    direction = compute_field(
        plane.cloud,
        FieldSpec(
            regions=(
                RegionSpec("along", _disc(left, 0.02), direction=(1.0, 0.0, 0.0)),
                RegionSpec(
                    "slant", _disc(right, 0.02), direction=(math.cos(_SLANT), math.sin(_SLANT), 0)
                ),
            ),
            field="direction",
        ),
    )
    orientation = compute_field(
        plane.cloud,
        FieldSpec(
            regions=(
                RegionSpec("upright", _disc(left, 0.02), tilt_deg=0.0),
                RegionSpec("lean", _disc(right, 0.02), tilt_deg=30.0, direction=(0.0, 1.0, 0.0)),
            ),
            field="orientation",
        ),
    )
    return Stroked(
        fixture=FixtureField.from_results(direction=direction, orientation=orientation),
        guided=FixtureField.from_results(
            force=plane.force, guidance=plane.guidance, direction=direction
        ),
        direction=direction,
        orientation=orientation,
    )


def _operator_part(cmd: np.ndarray, n: np.ndarray, config: FixtureConfig) -> np.ndarray:
    """Steps 1–2 of filter_command: the operator's tangential, speed-regulated command (no
    speed field)."""
    v = cmd - (cmd @ n) * n
    if not config.speed_regulation:
        return v
    mag = np.linalg.norm(v)
    s = min(config.default_speed, config.max_speed)
    return v * (s * min(1.0, mag / config.default_speed) / mag) if mag > 0 else v


@settings(max_examples=300, deadline=None)
@given(
    index=st.integers(0, 10**9),
    offset=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    cmd=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    assist=st.floats(0.0, 1.0),
    damping=st.floats(0.0, 1.0),
    full=st.floats(0.05, 1.0),
    regulate=st.booleans(),
    max_speed=st.sampled_from([0.02, 0.1, 0.5]),
)
def test_the_stroke_keeps_the_line_and_damps_across_it(
    stroked, plane, index, offset, cmd, assist, damping, full, regulate, max_speed
):
    """Free of obstacles: never faster than the operator's command nor the cap; where the cap
    does not act, the part along the line ±d is the operator's (size and sense), the part
    across it the operator's times 1 − a·damping with a = α·clip(c / stroke_confidence)."""
    config = FixtureConfig(
        stroke_damping=damping,
        stroke_confidence=full,
        speed_regulation=regulate,
        max_speed=max_speed,
        default_speed=min(0.05, max_speed),
        escape_speed=0.01,
        retreat_speed=0.01,
    )
    points = stroked.fixture.points
    s = stroked.fixture.sample(points[index % len(points)] + np.array(offset) * plane.h)
    out = filter_command(np.array(cmd), s, config, assist=assist)
    assert not out.hold and out.reason == "free"
    v, d, n = out.velocity, s.direction, s.normal
    assert abs(np.linalg.norm(d) - 1.0) < 1e-9 and abs(d @ n) < 1e-9
    v_op = _operator_part(np.array(cmd), n, config)
    assert np.linalg.norm(v) <= min(np.linalg.norm(v_op), max_speed) * (1 + 1e-9) + 1e-15
    a = assist * min(s.direction_confidence / full, 1.0)
    assert out.stroke == pytest.approx(a, abs=1e-12)
    np.testing.assert_allclose(out.direction, d, atol=1e-12)
    along, across = (v_op @ d) * d, v_op - (v_op @ d) * d
    stroke = along + (1.0 - a * damping) * across
    if np.linalg.norm(stroke) <= max_speed:
        np.testing.assert_allclose(v, stroke, atol=1e-12)
        assert (v @ d) * (v_op @ d) >= 0.0  # the operator's sense along the line
    else:
        np.testing.assert_allclose(v, stroke * max_speed / np.linalg.norm(stroke), atol=1e-12)


def test_the_stroke_is_a_line_and_has_switches(stroked):
    s = stroked.fixture.sample(np.array([0.15, 0.1, 0.0]))
    cmd = np.array([0.02, -0.03, 0.0])
    out = filter_command(cmd, s, CONFIG, assist=1.0)
    flipped = filter_command(
        cmd, dataclasses.replace(s, direction=-s.direction), CONFIG, assist=1.0
    )
    np.testing.assert_allclose(flipped.velocity, out.velocity, atol=1e-15)
    # Off (the switch, no assistance, no direction): the operator's command as it is.
    plain = filter_command(cmd, dataclasses.replace(s, direction=np.zeros(3)), CONFIG, assist=1.0)
    for other in (
        filter_command(cmd, s, dataclasses.replace(CONFIG, stroke=False), assist=1.0),
        filter_command(cmd, s, CONFIG, assist=0.0),
    ):
        np.testing.assert_array_equal(other.velocity, plain.velocity)
        assert other.stroke == 0.0
    assert out.stroke == 1.0 and plain.stroke == 0.0 and not plain.direction.any()
    # Low confidence, where directions of two regions cancel, weakens the stroke.
    weak = filter_command(cmd, dataclasses.replace(s, direction_confidence=0.1), CONFIG, assist=1.0)
    assert weak.stroke == pytest.approx(0.1 / CONFIG.stroke_confidence)
    bad = filter_command(cmd, dataclasses.replace(s, direction_confidence=math.nan), CONFIG)
    assert bad.hold and bad.reason == "non_finite"
    held = filter_command(cmd, s, CONFIG, enabled=False)
    assert held.hold and held.stroke == 0.0


def test_the_field_stroke_on_the_plane(stroked):
    """Along x on the left, 40° off it on the right: the tool's command follows the line."""
    config = dataclasses.replace(CONFIG, stroke_damping=1.0)
    for x, angle in ((0.04, 0.0), (0.16, _SLANT)):
        s = stroked.fixture.sample(np.array([x, 0.1, 0.0]))
        line = np.array([math.cos(angle), math.sin(angle), 0.0])
        assert abs(s.direction @ line) > math.cos(math.radians(2.0))
        for cmd in ([0.03, 0.01, 0.0], [-0.03, 0.0, 0.0], [0.0, 0.03, 0.0]):
            v = filter_command(np.array(cmd), s, config, assist=1.0).velocity
            assert np.linalg.norm(np.cross(v, s.direction)) <= 1e-12


@settings(max_examples=150, deadline=None)
@given(_situations())
def test_with_a_stroke_obstacles_and_caps_still_win(stroked, plane, situation):
    """The invariants of test_invariants_for_any_command_and_point on the plane with its
    obstacle, guidance and a stroke: within the caps, tangent, never toward the obstacle within
    the margin, and one period never ends inside it."""
    _, near, index, offset, cmd, assist, config = situation
    fixture = stroked.guided
    points = fixture.points
    if near:
        r = np.linalg.norm(points - plane.obstacle_centre, axis=1) - plane.obstacle_radius
        points = points[np.abs(r) < 3 * plane.h]
    s = fixture.sample(points[index % len(points)] + offset * plane.h)
    out = filter_command(cmd, s, config, assist=assist)
    v = out.velocity
    assert np.all(np.isfinite(v)) and np.linalg.norm(v) <= config.max_speed * (1 + 1e-12)
    assert abs(v @ s.normal) <= 1e-12 * config.max_speed
    if out.hold or s.in_obstacle:
        return
    d, nu = s.obstacle_distance, s.obstacle_direction
    assert v @ nu <= max(0.0, d - config.obstacle_margin) / config.control_period + 1e-12
    assert plane.region(s.point + v * config.control_period) != 1


def test_the_samples_tool_axis_is_the_fields_tilt(stroked):
    """Unit, at the field's tilt from −n and leaning toward +y: upright on the left, 30° on
    the right, in between on the way."""
    tilts = []
    for x in np.linspace(0.04, 0.16, 13):
        s = stroked.fixture.sample(np.array([x, 0.1, 0.0]))
        a = s.tool_axis
        assert abs(np.linalg.norm(a) - 1.0) < 1e-12
        assert -a @ s.normal == pytest.approx(math.cos(math.radians(s.tilt)), abs=1e-12)
        if s.tilt > 0:
            assert a[1] > 0 and abs(s.tilt_direction @ s.normal) < 1e-12
        tilts.append(s.tilt)
    assert tilts[0] == pytest.approx(0.0, abs=0.5) and tilts[-1] == pytest.approx(30.0, abs=0.5)
    assert np.all(np.diff(tilts) > -0.5)
    # Without an orientation field: no axis (the controller keeps the tool along −n).
    s = stroked.guided.sample(np.array([0.06, 0.1, 0.0]))
    assert not s.tool_axis.any() and s.tilt == 0.0


@pytest.mark.drake
def test_meshcat_shows_the_stroke_the_tool_axes_and_the_tools_axis(stroked):
    from pydrake.common.value import AbstractValue
    from pydrake.geometry import Meshcat, MeshcatParams
    from pydrake.math import RigidTransform, RotationMatrix

    from teleop_vf.systems.visualization import ARROW_LENGTH, FixtureVisualizer, field_arrows

    points = stroked.fixture.points
    vectors = np.asarray(stroked.fixture.direction_query.flow)
    starts, ends = field_arrows(points, vectors, count=50)
    shafts = (ends - starts)[:, : starts.shape[1] // 3]
    np.testing.assert_allclose(np.linalg.norm(shafts, axis=0), ARROW_LENGTH)
    assert 50 <= shafts.shape[1] <= 100 and starts.shape[1] % 3 == 0

    meshcat = Meshcat(MeshcatParams(port=0))
    view = FixtureVisualizer(meshcat)
    context = view.CreateDefaultContext()
    view.GetInputPort("fixture_field").FixValue(context, AbstractValue.Make(stroked.fixture))
    view.GetInputPort("tool_position").FixValue(context, np.array([0.1, 0.1, 0.0]))
    view.GetInputPort("contact_force").FixValue(context, np.array([0.0, 0.0, 5.0]))
    view.GetInputPort("in_contact").FixValue(context, np.array([1.0]))
    view.ForcedPublish(context)
    assert meshcat.HasPath("/fixture/direction") and meshcat.HasPath("/fixture/tool_axes")
    assert not meshcat.HasPath("/fixture/tool_axis")  # no pose given
    pose = RigidTransform(RotationMatrix.MakeXRotation(math.pi), [0.1, 0.1, 0.0])
    view.GetInputPort("tool_pose").FixValue(context, AbstractValue.Make(pose))
    view.GetInputPort("tool_axis_command").FixValue(context, np.array([0.0, 0.5, -0.866]))
    view.ForcedPublish(context)
    assert meshcat.HasPath("/fixture/tool_axis") and meshcat.HasPath("/fixture/tool_axis_command")


@pytest.mark.drake
def test_the_filter_turns_the_commanded_axis_at_its_rate_and_reports_the_stroke(stroked):
    from pydrake.common.value import AbstractValue
    from pydrake.systems.analysis import Simulator

    from teleop_vf.systems.fixture import STATUS_FIELDS, FixtureFilter

    config = dataclasses.replace(CONFIG, control_period=0.004, axis_rate_deg=60.0)
    fixture = FixtureFilter(config, initial_normal=(0.0, 0.0, 1.0))
    context = fixture.CreateDefaultContext()
    x = np.array([0.16, 0.1, 0.0])  # in the 30° region
    fixture.GetInputPort("operator_command").FixValue(context, [0.02, 0.0, 0, 0, 0, 0, 1, 1.0])
    fixture.GetInputPort("tool_position").FixValue(context, x)
    fixture.GetInputPort("fixture_field").FixValue(context, AbstractValue.Make(stroked.fixture))
    fixture.GetInputPort("tool_axis").FixValue(context, [0.0, 0.0, -1.0])
    simulator = Simulator(fixture, context)
    s = stroked.fixture.sample(x)
    axes = []
    for k in range(1, 200):
        simulator.AdvanceTo(k * config.control_period)
        axes.append(fixture.GetOutputPort("tool_axis_command").Eval(context).copy())
    axes = np.array(axes)
    tilt = np.degrees(np.arccos(np.clip(-axes @ np.array([0.0, 0.0, 1.0]), -1, 1)))
    steps = np.degrees(np.arccos(np.clip(np.einsum("kc,kc->k", axes[1:], axes[:-1]), -1, 1)))
    assert steps.max() <= 60.0 * config.control_period + 1e-6
    assert tilt[60] < 30.0 and tilt[-1] == pytest.approx(30.0, abs=0.1)
    np.testing.assert_allclose(axes[-1], s.tool_axis, atol=2e-3)
    status = dict(zip(STATUS_FIELDS, fixture.GetOutputPort("fixture_status").Eval(context)))
    np.testing.assert_allclose([status[f"direction_{a}"] for a in "xyz"], s.direction, atol=1e-9)
    np.testing.assert_allclose([status[f"target_{a}"] for a in "xyz"], s.tool_axis, atol=2e-3)
    assert status["stroke"] == 1.0 and status["tilt"] == pytest.approx(s.tilt)
    assert status["tool_axis_error_deg"] == pytest.approx(s.tilt, abs=0.1)
    # Switched off: back upright at the rate, and no target.
    fixture.GetInputPort("fixture_overrides").FixValue(
        context, [math.nan, math.nan, math.nan, math.nan, math.nan, 1.0, 0.0]
    )
    simulator.AdvanceTo(simulator.get_context().get_time() + 0.6)
    status = dict(zip(STATUS_FIELDS, fixture.GetOutputPort("fixture_status").Eval(context)))
    np.testing.assert_allclose(
        fixture.GetOutputPort("tool_axis_command").Eval(context), [0, 0, -1.0], atol=1e-9
    )
    assert math.isnan(status["tool_axis_error_deg"]) and status["tilt"] == 0.0


# ------------------------------------------------------------------------------------------------
# The climb limit: into a surface that rises ahead, no faster than climb_speed

_FOLD_X = 0.1
_RAMP_DEG = 50.0
#: The ramp's unit normal: the surface rises along +x beyond the fold.
_RAMP_NORMAL = np.array(
    [-math.sin(math.radians(_RAMP_DEG)), 0.0, math.cos(math.radians(_RAMP_DEG))]
)


@pytest.fixture(scope="module")
def valley() -> FixtureField:
    """A jittered plane (h = 3 mm) folded up at x = 0.1 m into a 50° ramp: a concave corner,
    with a force field (a soft disc on the flat part)."""
    g = jittered_grid(60, 40, spacing=0.003, jitter=0.25, seed=5)
    p = g.points.copy()
    up = p[:, 0] > _FOLD_X
    run = p[up, 0] - _FOLD_X
    c, s = math.cos(math.radians(_RAMP_DEG)), math.sin(math.radians(_RAMP_DEG))
    p[up, 0], p[up, 2] = _FOLD_X + c * run, s * run  # the same length along the ramp
    cloud = PointCloud(p, viewpoint=np.array([0.1, 0.06, 0.5]))  # normals face the tool's side
    force = compute_field(
        cloud, FieldSpec(regions=(RegionSpec("soft", _disc((0.04, 0.06, 0.0), 0.02), value=5.0),))
    )
    return FixtureField.from_results(force=force)


@settings(max_examples=300, deadline=None)
@given(
    x=st.floats(_FOLD_X - 0.02, _FOLD_X - 0.002),
    y=st.floats(0.03, 0.09),
    cmd=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    config=st.sampled_from(_CONFIGS),
)
def test_the_climb_limit_holds_for_any_command_before_a_rising_surface(valley, x, y, cmd, config):
    """On the flat before the fold, any command: e·v ≤ climb_speed/s for every rise row above
    the onset, never faster than before; where the ring sees the ramp, the speed into the ramp
    v·(−m) is at most climb_speed."""
    s = valley.sample(np.array([x, y, 0.0]))
    assert s.surface_rise.shape == (8, 4)
    free = filter_command(np.array(cmd), s, dataclasses.replace(config, climb_speed=1e3))
    out = filter_command(np.array(cmd), s, config)
    v = out.velocity
    assert np.linalg.norm(v) <= np.linalg.norm(free.velocity) + 1e-12
    for rise, *e in s.surface_rise:
        if rise > RISE_ONSET:
            assert v @ np.array(e) <= config.climb_speed / rise + 1e-12
    if _FOLD_X - x < 0.5 * valley.lookahead - 0.003:
        assert max(s.surface_rise[:, 0]) > 0.6  # the ramp is seen
        assert v @ -_RAMP_NORMAL <= config.climb_speed * (1 + 1e-9) + 1e-12
    if out.reason == "climb":
        assert not np.allclose(v, free.velocity)


def test_a_tool_driven_into_a_rising_surface_climbs_it_slowly(valley):
    """Full speed along +x from 4 cm before the fold: within the look-ahead (less a spacing,
    where the ring's normals blend flat and ramp) of the fold the tool moves into the ramp no
    faster than climb_speed, and it goes on up the ramp at speed."""
    config = FixtureConfig(max_speed=0.1, default_speed=0.1, control_period=0.003)
    x = np.array([_FOLD_X - 0.04, 0.06, 0.0])
    into, reasons, xs = [], set(), []
    for _ in range(600):
        s = valley.sample(x)
        out = filter_command(np.array([0.1, 0.0, 0.0]), s, config)
        reasons.add(out.reason)
        if _FOLD_X - valley.lookahead + 0.003 < s.point[0] < _FOLD_X - 0.001:
            into.append(float(out.velocity @ -_RAMP_NORMAL))
        x = s.point + out.velocity * config.control_period
        xs.append(float(x[0]))
    assert "climb" in reasons
    assert max(into) <= config.climb_speed * 1.05  # (the cloud's normals at the fold are flatter)
    assert xs[-1] > _FOLD_X + 0.02  # up the ramp
    speed = (xs[-1] - xs[-51]) / (50 * config.control_period)
    assert speed > 0.5 * 0.1 * math.cos(math.radians(_RAMP_DEG))  # at speed on the ramp


def test_a_tool_below_a_noisy_cloud_keeps_its_contact_points_region():
    """A plane with ±0.8 mm of height noise (h = 4 mm) and an obstacle disc: a tool up to 3 mm
    below the cloud near the disc's border is in the region of its contact point, however deep
    (its own nearest cloud point changed region at 4 of these 579 depths)."""
    g = jittered_grid(50, 50, spacing=0.004, jitter=0.25, seed=3)
    p = g.points.copy()
    p[:, 2] += np.random.default_rng(1).uniform(-0.0008, 0.0008, len(p))
    centre = (0.1, 0.1, 0.0)
    scene = _scene(
        "noisy", p, g.h, centre, 0.03, (0.17, 0.1, 0.0), 0.015,
        (0.04, 0.04, 0.0), (0.04, 0.16, 0.0), 0.02,
    )  # fmt: skip
    rng = np.random.default_rng(2)
    near = p[np.abs(np.linalg.norm(p - np.array(centre), axis=1) - 0.03) < 0.008]
    for x in near:
        x = x + np.r_[rng.uniform(-0.002, 0.002, 2), 0.0]
        s = scene.fixture.sample(x)
        down = -s.normal * np.sign(s.normal[2])
        for depth in (0.001, 0.002, 0.003):
            deeper = scene.fixture.sample(x + depth * down)
            assert deeper.region == s.region
            assert deeper.in_obstacle == s.in_obstacle
            assert scene.fixture.forbids(x + depth * down) == s.in_obstacle


# ------------------------------------------------------------------------------------------------
# A forbidden band that a new cloud brings to the tool


def _grown_disc_run(plane: Scene, step: float) -> tuple[int, list[float]]:
    """A forbidden disc (width-0 band) of radius 2 cm, then 2.8 cm in every later cloud (a
    crease that grew by more than the margin), each cloud 0.5 s; the tool starts at the wall and
    is pushed at the disc's centre at full stick throughout. Returns the steps inside the disc
    and, per cloud, the tool's distance from the centre less the cloud's own radius."""
    config = FixtureConfig(control_period=0.004)
    p, centre = plane.fixture.points, np.array([0.1, 0.1, 0.0])
    r = np.linalg.norm(p - centre, axis=1)
    x = centre + np.array([0.02 + config.obstacle_margin + plane.h, 0.0, 0.0])
    band, inside, clearance = None, 0, []
    for radius in (0.02, 0.028, 0.028, 0.028, 0.028, 0.028):
        band = approach_limited(p, r <= radius, 0.0, previous=band, step=step)
        fixture = FixtureField.from_results(force=plane.force, forbidden={"crease": band})
        for _ in range(125):
            s = fixture.sample(x)
            inside += s.region == "crease"
            out = filter_command(_toward(plane, x, centre, 0.2), s, config, assist=0.0)
            x = s.point + out.velocity * config.control_period
        clearance.append(float(np.linalg.norm(x - centre)) - radius)
    return inside, clearance


def test_a_band_a_new_cloud_brings_to_a_standing_tool_pushes_it_out(plane):
    """Approach-limited by half the margin per cloud, the grown disc reaches the tool's margin
    and its wall pushes the tool back, a step per cloud, while the operator keeps pushing in:
    the tool is never inside. Without the limit the new cloud's disc lies under it at once."""
    step = 0.5 * CONFIG.obstacle_margin
    inside, clearance = _grown_disc_run(plane, step)
    assert inside == 0
    # Led out to the margin of the grown disc within the clouds it took to arrive (8 mm in
    # steps of 2.5 mm), and kept there.
    assert clearance[-1] > 0.7 * CONFIG.obstacle_margin
    inside, _ = _grown_disc_run(plane, 0.0)
    assert inside > 0


def test_within_the_margin_the_wall_pushes_out_from_zero_to_the_escape_speed(plane):
    """A tool at rest (no command) within the obstacle's margin moves straight away from it at
    escape·(1 − d/m)²; at the margin and beyond it does not move."""
    config = FixtureConfig(control_period=0.004)
    centre, m = plane.obstacle_centre, config.obstacle_margin
    for gap in (0.0005, 0.002, 0.004, 0.006, 0.01):
        x = centre + np.array([0.0, plane.obstacle_radius + 0.5 * plane.h + gap, 0.0])
        s = plane.fixture.sample(x)
        assert not s.in_obstacle
        out = filter_command(np.zeros(3), s, config, assist=0.0)
        d = s.obstacle_distance
        push = config.escape_speed * max(0.0, 1.0 - d / m) ** 2
        assert out.velocity @ s.obstacle_direction == pytest.approx(-push, abs=1e-9)
        assert np.linalg.norm(out.velocity) == pytest.approx(push, abs=1e-9)
        assert (out.reason == "obstacle") == (push > 0)


def test_a_band_moves_a_step_per_cloud_only_around_the_tool(plane):
    """A disc band grown from 2 to 3 cm in one cloud, limited to 2.5 mm per cloud within 1 cm
    of a tool at its east side: there it has come one step; on its west side it is the new
    cloud's own."""
    p, centre = plane.fixture.points, np.array([0.1, 0.1, 0.0])
    r = np.linalg.norm(p - centre, axis=1)
    first = approach_limited(p, r <= 0.02, 0.0)
    tool = centre + np.array([0.03, 0.0, 0.0])
    grown = approach_limited(
        p, r <= 0.03, 0.0, previous=first, step=0.0025, around=tool, radius=0.01
    )
    near = np.linalg.norm(p - tool, axis=1) <= 0.01
    east, west = near & (p[:, 0] > 0.1), (~near) & (p[:, 0] < 0.1)
    assert not grown.band[east & (r > 0.02 + 0.0025 + 1e-9)].any()
    np.testing.assert_array_equal(grown.band[west], (r <= 0.03)[west])
    assert (grown.band[east] == (r <= 0.03)[east]).mean() < 1.0  # it did hold some back
