"""FieldComputation in a simulator: a new field never lays a forbidden region under the tool
(the scan's edge moving inward between two clouds): it waits while it would, or at most
``max_waits`` clouds when that is given."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import jittered_grid
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("pydrake")

from pydrake.systems.analysis import Simulator

from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.regions import SphereSelector
from teleop_vf.field.spec import FieldSpec, RegionSpec
from teleop_vf.systems.fields import FieldComputation

BAND = 0.01  # m, the scan-edge band's width
CHECK = 0.05  # s, the check period


@pytest.fixture(scope="module")
def clouds() -> tuple[PointCloud, PointCloud]:
    """One jittered 20 cm square (4 mm spacing), whole and cut back by 12 mm at x = 0: the
    second cloud's edge band covers x up to about 22 mm, the first's up to about 10 mm."""
    g = jittered_grid(50, 50, spacing=0.004, jitter=0.25, seed=5)
    return PointCloud(g.points), PointCloud(g.points[g.points[:, 0] >= 0.012])


def _station(clouds, tool, max_waits=None):
    spec = FieldSpec(regions=(RegionSpec("a", SphereSelector((0.1, 0.1, 0.0), 0.01), value=1.0),))
    system = FieldComputation(
        {"force": spec}, check_period=CHECK, asynchronous=False, edge_band=BAND, max_waits=max_waits
    )
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    system.GetInputPort("point_cloud").FixValue(context, clouds[0])
    system.GetInputPort("cloud_stamp").FixValue(context, [1.0])
    system.GetInputPort("tool_position").FixValue(context, np.asarray(tool, float))
    simulator.Initialize()
    return system, simulator, context


def _next_cloud(system, simulator, context, cloud, stamp):
    system.GetInputPort("point_cloud").FixValue(context, cloud)
    system.GetInputPort("cloud_stamp").FixValue(context, [float(stamp)])
    simulator.AdvanceTo(context.get_time() + CHECK)
    return system.GetOutputPort("fixture_field").Eval(context)


def test_a_new_edge_under_the_tool_waits_while_the_tool_is_inside(clouds):
    tool = np.array([0.016, 0.1, 0.0])  # free in the whole square, in the cut one's band
    system, simulator, context = _station(clouds, tool)
    first = system.GetOutputPort("fixture_field").Eval(context)
    assert not first.forbids(tool)
    for stamp in range(2, 8):
        field = _next_cloud(system, simulator, context, clouds[1], stamp)
        assert field is first and system.waits == stamp - 1
        waiting = system.GetOutputPort("waiting_field").Eval(context)
        assert waiting is not None and waiting.forbids(tool)  # the newest that waits
    # The tool out of the band (where the fixture steers it): the next field is taken.
    clear = np.array([0.05, 0.1, 0.0])
    system.GetInputPort("tool_position").FixValue(context, clear)
    field = _next_cloud(system, simulator, context, clouds[1], 8)
    assert field is not first and not field.forbids(clear) and system.latest is field
    assert system.GetOutputPort("waiting_field").Eval(context) is None
    assert system.waits == 6


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    steps=st.lists(
        st.tuples(
            st.sampled_from((0, 1)),
            st.sampled_from((0.004, 0.014, 0.018, 0.03, 0.06)),
            st.integers(1, 4),
        ),
        min_size=1,
        max_size=4,
    )
)
def test_no_field_is_taken_with_the_tool_inside_a_region_it_lays_under_it(clouds, steps):
    """Clouds (the whole square or the cut one, each some times in a row) with the tool at
    places across the cut one's band: whenever a new field is taken, it forbids the tool's
    place only where the field it replaces did too, and a field that waits forbids it."""
    system, simulator, context = _station(clouds, np.array([0.1, 0.1, 0.0]))
    stamp = 1
    for which, x, times in steps:
        tool = np.array([x, 0.1, 0.0])
        system.GetInputPort("tool_position").FixValue(context, tool)
        for _ in range(times):
            stamp += 1
            before = system.GetOutputPort("fixture_field").Eval(context)
            after = _next_cloud(system, simulator, context, clouds[which], stamp)
            if after is not before:
                assert not after.forbids(tool) or before.forbids(tool)
            waiting = system.GetOutputPort("waiting_field").Eval(context)
            assert waiting is None or (waiting.forbids(tool) and not after.forbids(tool))


def test_a_new_edge_under_the_tool_waits_at_most_max_waits_clouds(clouds):
    tool = np.array([0.016, 0.1, 0.0])  # free in the whole square, in the cut one's band
    system, simulator, context = _station(clouds, tool, max_waits=2)
    first = system.GetOutputPort("fixture_field").Eval(context)
    assert not first.forbids(tool)
    assert system.GetOutputPort("waiting_field").Eval(context) is None
    for stamp, waits in ((2, 1), (3, 2)):
        field = _next_cloud(system, simulator, context, clouds[1], stamp)
        assert field is first and system.waits == waits
        waiting = system.GetOutputPort("waiting_field").Eval(context)
        assert waiting is not None and waiting.forbids(tool)  # the newest that waits
    field = _next_cloud(system, simulator, context, clouds[1], 4)
    assert field is not first and field.forbids(tool)  # the region stayed: taken
    assert system.GetOutputPort("waiting_field").Eval(context) is None
    assert system.waits == 2 and system.latest is field
    # A field that keeps the tool free is taken at once.
    field = _next_cloud(system, simulator, context, clouds[0], 5)
    assert not field.forbids(tool) and system.waits == 2


def test_a_new_field_with_no_region_under_the_tool_is_taken_at_once(clouds):
    tool = np.array([0.1, 0.1, 0.0])  # the middle, free in both
    system, simulator, context = _station(clouds, tool)
    first = system.GetOutputPort("fixture_field").Eval(context)
    field = _next_cloud(system, simulator, context, clouds[1], 2)
    assert field is not first and system.waits == 0
    assert len(field.points) == len(clouds[1].points)


def test_no_waiting_without_max_waits(clouds):
    tool = np.array([0.016, 0.1, 0.0])
    system, simulator, context = _station(clouds, tool, max_waits=0)
    field = _next_cloud(system, simulator, context, clouds[1], 2)
    assert field.forbids(tool) and system.waits == 0
    with pytest.raises(ValueError, match="max_waits"):
        FieldComputation({"force": FieldSpec(regions=())}, max_waits=-1, asynchronous=False)


def _waiting(clouds):
    """The field of the whole square in use and that of the cut one waiting, the tool free in
    the first and inside the second's band."""
    system, simulator, context = _station(clouds, np.array([0.016, 0.1, 0.0]))
    first = system.GetOutputPort("fixture_field").Eval(context)
    _next_cloud(system, simulator, context, clouds[1], 2)
    return first, system.GetOutputPort("waiting_field").Eval(context)


def _filter(config, x, field, waiting):
    """A fixture filter and its context: the tool at x pushed at the edge (x = 0) at 5 cm/s,
    ``field`` in use and ``waiting`` waiting."""
    from pydrake.common.value import AbstractValue

    from teleop_vf.systems.fixture import FixtureFilter

    fixture = FixtureFilter(config)
    ctx = fixture.CreateDefaultContext()
    fixture.GetInputPort("operator_command").FixValue(ctx, [-0.05, 0, 0, 0, 0, 0, 1, 0])
    fixture.GetInputPort("tool_position").FixValue(ctx, x)
    fixture.GetInputPort("fixture_field").FixValue(ctx, AbstractValue.Make(field))
    fixture.GetInputPort("waiting_field").FixValue(ctx, AbstractValue.Make(waiting))
    return fixture, ctx


def test_the_fixture_steers_the_tool_out_of_a_waiting_fields_region(clouds):
    """The tool is free in the field in use and inside the waiting field's band, pushed at the
    edge: the fixture's command leads it out of the band at the escape speed, and its status
    reports the field in use's region. Without the waiting field, the field in use's wall
    governs."""
    from pydrake.common.value import AbstractValue

    from teleop_vf.control.fixture import LIMIT_REASONS, FixtureConfig, filter_command
    from teleop_vf.systems.fixture import STATUS_INDEX

    tool = np.array([0.016, 0.1, 0.0])
    first, waiting = _waiting(clouds)
    config = FixtureConfig(control_period=0.004)
    fixture, ctx = _filter(config, tool, first, waiting)
    update = fixture.EvalUniquePeriodicDiscreteUpdate(ctx)
    velocity, status = update.get_vector(0).get_value(), update.get_vector(3).get_value()
    assert np.linalg.norm(velocity) == pytest.approx(config.escape_speed, rel=1e-6)
    assert velocity[0] > 0.8 * config.escape_speed  # away from the edge at x = 0
    assert LIMIT_REASONS[int(status[STATUS_INDEX["reason"]])] == "scan_edge"
    assert first.region_names[int(status[STATUS_INDEX["region"]])] == "free"
    assert status[STATUS_INDEX["in_obstacle"]] == 0.0
    assert status[STATUS_INDEX["steered_steps"]] == 1.0  # counted (diag.fixture_steps)
    fixture.GetInputPort("waiting_field").FixValue(ctx, AbstractValue.Make(None))
    held = fixture.EvalUniquePeriodicDiscreteUpdate(ctx)
    own = filter_command(np.array([-0.05, 0.0, 0.0]), first.sample(tool), config)
    np.testing.assert_allclose(held.get_vector(0).get_value(), own.velocity, atol=1e-12)
    assert own.reason == "scan_edge"  # the field in use's wall governs
    assert held.get_vector(3).get_value()[STATUS_INDEX["steered_steps"]] == 0.0


def test_the_waiting_fields_walls_keep_the_tool_its_margin_away(clouds):
    """The tool is free in both fields and outside the waiting field's band but within the
    margin of it, pushed at the edge: the waiting field's wall leads it away from the band,
    where the field in use (its band far away) would let it go on toward the edge."""
    from pydrake.common.value import AbstractValue

    from teleop_vf.control.fixture import FixtureConfig
    from teleop_vf.systems.fixture import STATUS_INDEX

    first, waiting = _waiting(clouds)
    config = FixtureConfig(control_period=0.004)
    band = waiting.points[waiting.obstacle]
    edge = band[(band[:, 0] < 0.05) & (np.abs(band[:, 1] - 0.1) < 0.02), 0].max()  # at x = 0
    near = np.array([edge + 0.001, 0.1, 0.0])
    ahead = waiting.sample(near)
    assert not ahead.in_obstacle and ahead.obstacle_distance < 0.8 * config.obstacle_margin
    assert not first.forbids(near) and first.sample(near).obstacle_distance > 0.01
    fixture, ctx = _filter(config, near, first, waiting)
    update = fixture.EvalUniquePeriodicDiscreteUpdate(ctx)
    steered = update.get_vector(0).get_value()
    assert steered @ ahead.obstacle_direction < -1e-3  # away from the band, by the wall's push
    assert update.get_vector(3).get_value()[STATUS_INDEX["steered_steps"]] == 1.0
    fixture.GetInputPort("waiting_field").FixValue(ctx, AbstractValue.Make(None))
    free = fixture.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).get_value()
    assert free @ ahead.obstacle_direction > 0.04  # the field in use lets it go on


def test_under_a_waiting_fields_steering_the_field_in_uses_walls_hold(clouds):
    """The field in use has its band along x = 0 (to x = 10 mm); the waiting field has none
    there but a forbidden disc at x = 16–28 mm. The tool, 2 mm from the band and 1.7 mm from the
    disc (both within the margin), is pushed toward the band: the disc's wall alone lets it go
    on into the band; the band's wall keeps it out, as it does without the waiting field."""
    from teleop_vf.control.fixture import FixtureConfig, FixtureField, filter_command
    from teleop_vf.field.pipeline import compute_field
    from teleop_vf.systems.fixture import STATUS_INDEX

    cloud = clouds[0]
    spec = FieldSpec(regions=(RegionSpec("a", SphereSelector((0.1, 0.1, 0.0), 0.01), value=5.0),))
    result = compute_field(cloud, spec)
    points = result.surface.points
    band = points[:, 0] < 0.010
    disc = np.linalg.norm(points - np.array([0.022, 0.1, 0.0]), axis=1) < 0.006
    in_use = FixtureField.from_results(force=result, forbidden={"scan_edge": band})
    waiting = FixtureField.from_results(force=result, forbidden={"crease": disc})
    tool = np.array([0.0128, 0.1, 0.0])
    config = FixtureConfig(control_period=0.004)
    ahead, here = waiting.sample(tool), in_use.sample(tool)
    assert not ahead.in_obstacle and ahead.obstacle_distance < config.obstacle_margin
    assert not here.in_obstacle and here.obstacle_distance < config.obstacle_margin
    command = np.array([-0.05, 0.0, 0.0])
    unbounded = filter_command(command, ahead, config).velocity
    toward_band = here.obstacle_direction
    assert unbounded @ toward_band > 0.01  # the disc's wall alone would send it into the band
    fixture, ctx = _filter(config, tool, in_use, waiting)
    update = fixture.EvalUniquePeriodicDiscreteUpdate(ctx)
    steered = update.get_vector(0).get_value()
    assert update.get_vector(3).get_value()[STATUS_INDEX["steered_steps"]] == 1.0
    alone = filter_command(command, here, config).velocity
    assert steered @ toward_band <= max(alone @ toward_band, 0.0) + 1e-9
