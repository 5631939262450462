"""The demo's building blocks: start selection, the Euclidean baseline, the report's targets,
the operator process over a real zenoh link, and one recorded guidance run on the station."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleop_vf.experiments.agents import farthest_point_sample
from teleop_vf.experiments.baseline import euclidean_behaviour, euclidean_flow, off_surface_share
from teleop_vf.experiments.report import metric, summary_table, targets
from teleop_vf.link.protocol import Keys
from teleop_vf.link.remote_operator import RemoteOperator, push_toward
from teleop_vf.link.session import SessionOptions, free_port, open_session
from teleop_vf.link.station_link import StationLink

# ---------------------------------------------------------------------------- pure parts


@given(st.integers(0, 2**31 - 1), st.integers(2, 12))
def test_farthest_point_sample_spreads_distinct_points(seed: int, count: int) -> None:
    pts = np.random.default_rng(seed).uniform(-1, 1, (300, 3))
    idx = farthest_point_sample(pts, count)
    assert len(set(idx.tolist())) == count
    chosen = pts[idx]
    # Gonzalez: every point lies within the covering radius r of the chosen ones, and the
    # chosen ones are pairwise at least r apart (so no two are close together).
    r = np.min(np.linalg.norm(pts[:, None] - chosen[None], axis=2), axis=1).max()
    pair = np.linalg.norm(chosen[:, None] - chosen[None], axis=2)[np.triu_indices(count, 1)]
    assert pair.min() >= r - 1e-12


def test_farthest_point_sample_starts_away_from_initial_points() -> None:
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
    assert farthest_point_sample(pts, 1, initial=np.array([[5.0, 0, 0]]))[0] == 0
    assert len(farthest_point_sample(pts, 0)) == 0


def test_straight_lines_and_tool_clearance() -> None:
    from teleop_vf.diagrams.robot_experiments import straight_line_crosses, tool_clearance

    obstacle = np.array([[0.5, 0.0, 0.0]])
    a = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    assert straight_line_crosses(a, b, obstacle, 0.05).tolist() == [True, False]
    assert not straight_line_crosses(a, b, np.zeros((0, 3)), 0.05).any()
    # A flat patch, and an overhang 5 cm above the point at x = 0.
    g = np.linspace(-0.1, 0.1, 21)
    flat = np.column_stack([*(m.ravel() for m in np.meshgrid(g, g)), np.zeros(21 * 21)])
    roof = np.array([[0.0, 0.0, 0.05], [0.01, 0.0, 0.05]])
    cloud = np.vstack([flat, roof])
    pts = np.array([[0.0, 0.0, 0.0], [0.09, 0.09, 0.0]])
    up = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    assert tool_clearance(cloud, pts, up).tolist() == [False, True]


def test_euclidean_baseline_keeps_region_values_and_interpolates_between() -> None:
    x = np.linspace(0.0, 1.0, 101)
    pts = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    region = np.zeros(101, dtype=int)
    region[:10], region[-10:] = 1, 2
    u = euclidean_behaviour(pts, region, np.array([5.0, 20.0]))
    assert np.all(u[:10] == 5.0) and np.all(u[-10:] == 20.0)
    assert np.all((u >= 5.0) & (u <= 20.0))
    assert u[50] == pytest.approx(12.5)  # equidistant from both
    assert np.all(np.diff(u) >= -1e-12)
    flow = euclidean_flow(pts, region, np.array([2]))
    assert np.allclose(flow[:90], [1.0, 0.0, 0.0]) and np.all(flow[-10:] == 0.0)
    normals = np.tile([0.0, 0.0, 1.0], (101, 1))
    assert off_surface_share(flow, normals) == 0.0
    assert off_surface_share(np.tile([0.0, 0.6, 0.8], (101, 1)), normals) == pytest.approx(0.8)


def _metrics(**over) -> dict:
    m = {
        "exp1": {"force_rms_error_n": 0.2, "force_range_n": 15.0, "contact_fraction": 1.0},
        "exp2": {
            "robot": {"success_rate": 1.0, "obstacle_entries": 0, "contact_fraction": 0.995},
            "field": {
                "success_rate": {f"sigma_{s}mm": 1.0 for s in (0, 1, 2)},
                "obstacle_entries": {f"sigma_{s}mm": 0 for s in (0, 1, 2)},
            },
        },
        "realtime_factor": 1.2,
        "seconds": 50.0,
    }
    m["exp1"]["speed_contact_fraction"] = 1.0
    for key, value in over.items():
        node = m
        *path, last = key.split(".")
        for part in path:
            node = node[part]
        node[last] = value
    return m


def test_targets_pass_and_each_miss_is_named() -> None:
    assert all(t.met for t in targets(_metrics()))
    for key, bad in (
        ("exp1.force_rms_error_n", 1.6),
        ("exp2.robot.contact_fraction", 0.98),
        ("exp2.robot.obstacle_entries", 1),
        ("exp2.field.success_rate.sigma_2mm", 0.995),
        ("exp1.contact_fraction", math.nan),
    ):
        missed = [t.key for t in targets(_metrics(**{key: bad})) if not t.met]
        assert missed == [key]
    assert "MISSED" in summary_table(_metrics(**{"exp2.robot.obstacle_entries": 3}))
    with pytest.raises(KeyError, match="exp9"):
        metric(_metrics(), "exp9.x")


def test_experiment_3s_force_bound_is_looser_only_in_a_quick_run() -> None:
    from teleop_vf.experiments.report import FORCE_TARGET_N, QUICK_FORCE_TARGET_N

    e3 = {
        run: {"force_rms_error_n": 0.4, "contact_fraction": 1.0}
        for run in ("stroke", "orientation")
    }
    e3["stroke"]["stroke_rms_error_deg"] = 3.0
    e3["orientation"]["tool_axis_rms_error_deg"] = 3.0
    assert FORCE_TARGET_N < 0.4 < QUICK_FORCE_TARGET_N
    full = [t.key for t in targets({**_metrics(), "exp3": e3}) if not t.met]
    assert full == ["exp3.stroke.force_rms_error_n", "exp3.orientation.force_rms_error_n"]
    assert all(t.met for t in targets({**_metrics(), "exp3": e3, "quick": True}))


# ---------------------------------------------------------------------------- zenoh


def station_state(t: float, *, contact: bool) -> dict:
    """A valid station ``state`` message at station time ``t``, the tool at the origin."""
    return {
        "t": t,
        "seq_applied": -1,
        "tool_position": [0.0, 0.0, 0.0],
        "tool_velocity": [0.0, 0.0, 0.0],
        "contact": contact,
        "normal_force": 5.0,
        "force_setpoint": 5.0,
        "speed_setpoint": 0.0,
        "region": "free",
        "guidance": [0.0, 0.0, 0.0],
        "hold": False,
        "hold_reason": None,
    }


def test_remote_operator_pushes_toward_a_point_over_zenoh() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("exptest")
    with open_session(SessionOptions(listen=(endpoint,))) as session:
        link = StationLink(session, keys)
        with RemoteOperator(SessionOptions(connect=(endpoint,), lease_ms=1000), "exptest") as op:
            op.start(push_toward((1.0, 0.0, 0.0), 0.02, 0.5, duration=30.0))
            commands, deadline = [], time.monotonic() + 20.0
            t = 0.0
            while len(commands) < 10 and time.monotonic() < deadline:
                t += 0.01
                link.publish_state(station_state(t, contact=True))
                command, _ = link.poll(time.monotonic())
                if command is not None and command.seq not in {c.seq for c in commands}:
                    commands.append(command)
                time.sleep(0.01)
            op.stop()
            report = op.finish()
            assert report.error is None and report.sent >= 10
            moving = [c for c in commands if any(c.linear)]
            assert moving, commands
            for c in moving:
                assert c.enable and c.assist == 0.5
                assert c.linear[0] == pytest.approx(0.02) and abs(c.linear[1]) < 1e-12
            assert op.alive
        link.close()
    with pytest.raises(ValueError, match="assist"):
        push_toward((0, 0, 0), 0.01, 1.5, 1.0)


# ---------------------------------------------------------------------------- the station


def test_recorded_guidance_run_over_zenoh_reaches_the_target() -> None:
    """One Experiment 2 run as the demo makes it: the scenario's own start (behind the
    obstacle), α = 1, the operator in its own process, Meshcat recording."""
    from pydrake.geometry import Meshcat

    from teleop_vf.diagrams.robot_experiments import (
        LoopbackStation,
        guidance_outcome,
        reached_target,
        scenario_obstacle_points,
    )
    from teleop_vf.diagrams.teleop import TeleopScenario
    from teleop_vf.paths import config_path

    scenario = TeleopScenario.load(config_path("bunny_guidance.yaml"))
    meshcat = Meshcat()
    with LoopbackStation("exprun") as station:
        run = station.run(
            scenario,
            push_toward((0.0, 0.0, 0.0), 0.0, 1.0, duration=30.0),
            12.0,
            until=reached_target(["goal"]),
            meshcat=meshcat,
            record=True,
        )
    outcome = guidance_outcome(run, ["goal"])
    # The link carried the job: every command but the last in flight when the run stopped was
    # accepted, at least half a second of them at 50 Hz (a fast station reaches the goal in
    # about a second).
    report, link = run.report, run.link
    assert report.error is None and report.sent >= 25, (report, link)
    assert link["rejected"] == 0 and link["accepted"] >= report.sent - 2, (report, link)
    assert outcome.reached and outcome.obstacle_entries == 0, (outcome, run.metrics)
    assert outcome.contact_fraction >= 0.99
    assert run.metrics["sim_time_s"] < 12.0  # stopped at the target, not at the time limit
    assert run.html is not None and "<html" in run.html[:2000].lower()
    # The scenario's obstacle, not the crease guard's regions, is what the experiment's
    # "behind the obstacle" and the operator's push refer to.
    field = run.field
    own = scenario_obstacle_points(field)
    hole = field.query.points[field.query.region == field.region_names.index("hole")]
    assert "crease" in field.region_names and len(own) < len(field.obstacle_points)
    assert {tuple(p) for p in own} == {tuple(p) for p in hole}


def test_a_script_waits_for_steady_contact_on_the_station_clock() -> None:
    """The sweep starts only after the station has been in contact for ``steady`` seconds of
    its own clock: a slow station (here 0.1× real time) settles in more wall time."""
    from teleop_vf.link.remote_operator import ScriptJob
    from teleop_vf.link.script import OperatorScript, ScriptStep

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("settletest")
    sweep = OperatorScript((ScriptStep(5.0, (0.02, 0.0, 0.0)),), 50.0)
    with open_session(SessionOptions(listen=(endpoint,))) as session:
        link = StationLink(session, keys)
        with RemoteOperator(SessionOptions(connect=(endpoint,), lease_ms=1000), "settletest") as op:
            op.start(ScriptJob(sweep, steady=0.5))
            wall0 = time.monotonic()
            first_move = None  # station time of the first sweeping command
            while first_move is None and time.monotonic() - wall0 < 20.0:
                wall = time.monotonic() - wall0
                t = 0.1 * wall  # the station's clock, at 0.1× real time
                contact = wall > 1.0  # touches after 1 s of wall time (0.1 s of its own)
                link.publish_state(station_state(t, contact=contact))
                command, _ = link.poll(time.monotonic())
                if command is not None and any(command.linear):
                    first_move = t
                time.sleep(0.02)
            op.stop()
            op.finish()
        link.close()
    assert first_move is not None
    # Contact from t = 0.1 s; steady for 0.5 s of station time: not before t = 0.6 s (6 s wall).
    assert first_move >= 0.6 - 0.01


def test_a_job_runs_on_the_station_clock() -> None:
    """A station at 0.25× real time gets a script's whole second (4 s of wall time) and a push's
    whole duration, both on its own clock; a job asked to stop ends at once."""
    from teleop_vf.link.remote_operator import ScriptJob
    from teleop_vf.link.script import OperatorScript, ScriptStep

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("clocktest")
    script = OperatorScript((ScriptStep(1.0, (0.02, 0.0, 0.0)),), 50.0)
    push = push_toward((1.0, 0.0, 0.0), 0.02, 0.0, duration=1.0)
    with open_session(SessionOptions(listen=(endpoint,))) as session:
        link = StationLink(session, keys)
        with RemoteOperator(SessionOptions(connect=(endpoint,), lease_ms=1000), "clocktest") as op:
            for job in (ScriptJob(script, steady=0.0), push):
                op.start(job)
                wall0 = time.monotonic()
                moving = []  # station times of moving commands
                while not op.done() and time.monotonic() - wall0 < 30.0:
                    t = 0.25 * (time.monotonic() - wall0)
                    link.publish_state(station_state(t, contact=True))
                    command, _ = link.poll(time.monotonic())
                    if command is not None and any(command.linear):
                        moving.append(t)
                    time.sleep(0.01)
                assert op.finish().error is None
                assert moving and max(moving) - min(moving) >= 0.9, (job, moving[:3], moving[-3:])
                assert time.monotonic() - wall0 >= 3.5
            long = push_toward((1.0, 0.0, 0.0), 0.02, 0.0, duration=600.0)
            op.start(long)
            for i in range(20):
                link.publish_state(station_state(0.01 * i, contact=True))
                time.sleep(0.01)
            op.stop()
            wall0 = time.monotonic()
            assert op.finish(timeout=5.0).error is None and time.monotonic() - wall0 < 2.0
        link.close()
