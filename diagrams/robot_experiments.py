"""The paper's experiments on the simulated station, commanded over zenoh on loopback.

:class:`LoopbackStation` opens the station's zenoh session (listening on a free loopback port)
and a :class:`teleop_vf.link.remote_operator.RemoteOperator` process connected to it: every run
builds the teleoperation diagram with a fresh :class:`teleop_vf.link.station_link.StationLink`, starts one
operator job (a script or a closed-loop push) and simulates until its time is up or a stop
condition holds — the real link, with its watchdog, gate and state stream, end to end.

- Experiment 1 (``configs/bunny_force.yaml``, ``configs/bunny_speed.yaml``): the operator
  sweeps across Ω1, Ω0 and Ω2 (:func:`sweep_script`, played by :meth:`LoopbackStation.run`).
- Experiment 2 (``configs/bunny_guidance.yaml``) from many starts (:func:`guidance_starts`),
  autonomous (α = 1, the operator only holds the deadman) and shared (α = 0.5 while the
  operator pushes toward the obstacle), each until the tool reaches the target
  (:func:`reached_target`, :func:`guidance_outcome`).
"""

from __future__ import annotations

import contextlib
import dataclasses as dc
import math
import time
from collections.abc import Callable, Sequence

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from scipy.spatial import cKDTree

from teleop_vf.control.fixture import SCAN_EDGE, FixtureField
from teleop_vf.experiments.agents import farthest_point_sample, integrate_flow
from teleop_vf.experiments.metrics import RunLog, teleop_metrics
from teleop_vf.link.protocol import Keys
from teleop_vf.link.remote_operator import JobReport, PushJob, RemoteOperator, ScriptJob
from teleop_vf.link.script import OperatorScript, ScriptStep
from teleop_vf.link.session import SessionOptions, free_port, open_session
from teleop_vf.link.station_link import StationLink
from teleop_vf.systems.fields import CREASE_REGION
from teleop_vf.systems.fixture import STATUS_INDEX

from .models import TOOL_TIP_RADIUS, add_iiwa_with_tool
from .station import bunny_normal_lookup, solve_tool_ik
from .teleop import TeleopScenario, build_teleop, read_run_log

__all__ = [
    "GuidanceOutcome",
    "LoopbackStation",
    "SessionRun",
    "choose_guidance_starts",
    "guidance_outcome",
    "guidance_starts",
    "reachable",
    "reached_target",
    "smooth_way",
    "straight_line_crosses",
    "sweep_script",
    "tool_clearance",
]

#: How often (simulated seconds) a run checks its stop condition.
CHECK_PERIOD = 0.05


@dc.dataclass(frozen=True)
class SessionRun:
    """One simulated session: its log, the usual metrics (:func:`teleop_metrics`), the field's
    region names (the log's region codes index them), the operator's report, the station link's
    statistics, the wall-clock seconds of the simulation and, with a recording, Meshcat's HTML."""

    log: RunLog
    metrics: dict
    region_names: tuple[str, ...]
    report: JobReport
    link: dict
    wall: float
    field: FixtureField | None
    html: str | None = None


class LoopbackStation:
    """A station's zenoh session on ``tcp/127.0.0.1:<free port>`` and an operator process
    connected to it (a context manager; :meth:`close` ends both)."""

    def __init__(self, station: str = "demo", port: int | None = None) -> None:
        self.keys = Keys(station)
        self.endpoint = f"tcp/127.0.0.1:{port or free_port()}"
        self._stack = contextlib.ExitStack()
        try:
            self.session = self._stack.enter_context(
                open_session(SessionOptions(listen=(self.endpoint,)))
            )
            self.operator = self._stack.enter_context(
                RemoteOperator(
                    SessionOptions(connect=(self.endpoint,), lease_ms=1000), station, "demo"
                )
            )
        except BaseException:
            self._stack.close()
            raise

    def run(
        self,
        scenario: TeleopScenario,
        job: ScriptJob | PushJob,
        duration: float,
        *,
        until: Callable[[np.ndarray, tuple[str, ...]], bool] | None = None,
        realtime_rate: float = 0.0,
        meshcat: Meshcat | None = None,
        record: bool = False,
    ) -> SessionRun:
        """Simulate ``scenario`` with the operator playing ``job`` for at most ``duration``
        simulated seconds: until ``until(fixture_status, region_names)`` is true or the
        operator's job has ended (checked every :data:`CHECK_PERIOD`). With ``record`` (and
        ``meshcat``) the run is recorded and its self-contained HTML returned."""
        link = StationLink(self.session, self.keys, config={"scenario": "demo"})
        if meshcat is not None:
            meshcat.Delete()
            meshcat.DeleteAddedControls()
        try:
            diagram, handles = build_teleop(scenario, "zenoh", meshcat, link=link)
        except BaseException:
            link.close()
            raise
        html = None
        try:
            simulator = Simulator(diagram)
            simulator.set_target_realtime_rate(realtime_rate)
            context = simulator.get_mutable_context()
            status_port = diagram.GetOutputPort("fixture_status")
            if record and meshcat is not None:
                meshcat.StartRecording(frames_per_second=24.0)
            simulator.Initialize()
            self.operator.start(job)
            wall0 = time.perf_counter()
            t = 0.0
            names: tuple[str, ...] = ()
            while t < duration:
                t = min(duration, t + CHECK_PERIOD)
                simulator.AdvanceTo(t)
                if self.operator.done():
                    simulator.AdvanceTo(t + 0.3)  # the final disabled command arrives
                    break
                if until is not None:
                    field = handles.fields.latest
                    names = field.region_names if field is not None else ()
                    if until(status_port.Eval(context), names):
                        # A little longer, so the log (100 Hz) shows what the check saw.
                        simulator.AdvanceTo(t + 2 * CHECK_PERIOD)
                        break
            wall = time.perf_counter() - wall0
            self.operator.stop()
            report = self.operator.finish()
            field = handles.fields.latest
            stats = link.stats()
            if record and meshcat is not None:
                meshcat.StopRecording()
                meshcat.PublishRecording()
                html = meshcat.StaticHtml()
        except BaseException:
            if self.operator.busy:  # end the job, so the operator can take the next one
                self.operator.stop()
                with contextlib.suppress(RuntimeError):
                    self.operator.finish(timeout=10.0)
            raise
        finally:
            handles.close()
        log = read_run_log(handles, context)
        metrics = teleop_metrics(log, wall)
        names = field.region_names if field is not None else ()
        return SessionRun(log, metrics, names, report, stats, wall, field, html)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> LoopbackStation:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def sweep_script(scenario: TeleopScenario) -> OperatorScript:
    """The scenario's own operator timeline (its timed twists and assist knots) as an operator
    script played over the link: a 50 Hz stream with the deadman held."""
    twists = sorted(scenario.operator.twists, key=lambda w: w.t)
    knots = sorted(scenario.assist, key=lambda k: k.t)
    times = sorted({0.0, *(w.t for w in twists), *(k.t for k in knots)})
    end = max(times[-1], scenario.simulation_duration)
    steps = []
    for a, b in zip(times, [*times[1:], end]):
        if b <= a:
            continue
        v = next((w.v for w in reversed(twists) if w.t <= a), [0.0, 0.0, 0.0])
        k = next((k for k in reversed(knots) if k.t <= a), None)
        assist = None if k is None or k.assist < 0 else float(k.assist)
        enable = True if k is None else bool(k.enable)
        steps.append(ScriptStep(b - a, tuple(float(x) for x in v), enable=enable, assist=assist))
    return OperatorScript(tuple(steps), 50.0)


# ------------------------------------------------------------------------------------------
# Experiment 2 on the robot


def _codes(names: Sequence[str], wanted: Sequence[str]) -> np.ndarray:
    return np.array([i for i, name in enumerate(names) if name in set(wanted)], dtype=int)


def scenario_obstacle_points(field: FixtureField) -> np.ndarray:
    """The obstacle points of the scenario's own regions, without the crease guard's and the
    scan's edge band: what "behind the obstacle" and "toward the obstacle" refer to in
    experiment 2."""
    code = field.query.region
    added = _codes(field.region_names, [CREASE_REGION, SCAN_EDGE])
    own = field.obstacle & ~np.isin(code, added)
    return field.query.points[own]


def guidance_starts(
    field: FixtureField,
    targets: Sequence[str],
    count: int,
    *,
    crossing: int,
    min_normal_z: float = 0.4,
    target_distance: tuple[float, float] = (0.025, 0.1),
    obstacle_clearance: float = 0.01,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``count`` start points (and their normals) spread over the free surface the tool
    can reach from above (normal z ≥ ``min_normal_z``), between ``target_distance`` (m,
    Euclidean) from the target and ``obstacle_clearance`` away from the obstacle; the first
    ``crossing`` of them are starts whose straight way to the nearest target point crosses the
    obstacle (farthest-point sampling within each group). Returns (points, normals, crossing
    flags)."""
    q = field.query
    p, n, code = q.points, q.normals, q.region
    target = np.isin(code, _codes(field.region_names, targets))
    if not target.any():
        raise ValueError("the field has no target points")
    t_tree = cKDTree(p[target])
    d_target, j = t_tree.query(p)
    d_obst = (
        cKDTree(field.obstacle_points).query(p)[0]
        if len(field.obstacle_points)
        else np.full(len(p), np.inf)
    )
    ok = (
        (code == 0)
        & (n[:, 2] >= min_normal_z)
        & (d_target >= target_distance[0])
        & (d_target <= target_distance[1])
        & (d_obst >= obstacle_clearance)
    )
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        raise ValueError("no free point qualifies as a start")
    cross = straight_line_crosses(
        p[idx], p[target][j[idx]], scenario_obstacle_points(field), 1.5 * q.spacing
    )
    first = farthest_point_sample(p[idx[cross]], min(crossing, int(cross.sum())))
    chosen = list(idx[cross][first])
    rest = farthest_point_sample(p[idx], count, initial=p[chosen] if chosen else None)
    chosen += [i for i in idx[rest] if i not in set(chosen)][: count - len(chosen)]
    chosen = np.array(chosen, dtype=int)
    flags = np.isin(chosen, idx[cross])
    return p[chosen], n[chosen], flags


def choose_guidance_starts(
    scenario: TeleopScenario,
    field: FixtureField,
    targets: Sequence[str],
    count: int,
    crossing: int,
    lift: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Tool starts ``lift`` (m) above :func:`guidance_starts` along the cloud's normal, kept
    where there is room for the tool (:func:`tool_clearance`), the flow's way to the target has
    no crease the tip cannot follow (:func:`smooth_way`) and the arm reaches them
    (:func:`reachable`): ``crossing`` of the crossing ones first, then the rest spread by
    farthest-point sampling among all that qualify. Returns (tool starts, crossing flags)."""
    pool = 8
    p, n, flags = guidance_starts(field, targets, pool * count, crossing=pool * crossing)
    starts = p + lift * n
    ok = tool_clearance(field.points, p, n) & smooth_way(field, p, targets)
    ok[ok] = reachable(scenario, starts[ok])
    first = np.flatnonzero(ok & flags)[:crossing]
    others = np.setdiff1d(np.flatnonzero(ok), first)
    rest = others[farthest_point_sample(p[others], count - len(first), initial=p[first])]
    take = np.concatenate([first, rest]).astype(int)
    return starts[take], flags[take]


def smooth_way(
    field: FixtureField,
    points: np.ndarray,
    targets: Sequence[str],
    *,
    span: float = TOOL_TIP_RADIUS,
    max_turn_deg: float = 30.0,
) -> np.ndarray:
    """Whether the flow's way from each point to the target (agents integrated on the field)
    reaches it and turns the surface normal by at most ``max_turn_deg`` over any ``span`` (m)
    of path. The fixture's crease guard keeps the tool off creases its tip cannot follow (an
    obstacle of the field, which the agents go around); a start it cuts off from the target
    (the bunny's head, behind the head–back crease) has no way there, and a way that turns
    sharply asks the arm to follow the surface where it bends most."""
    q = field.query
    step = 0.5 * q.spacing
    run = integrate_flow(
        q,
        points,
        targets=_codes(field.region_names, targets),
        obstacles=_codes(
            field.region_names, [n for n in field.region_names[1:] if n not in set(targets)]
        ),
        step=step,
        max_steps=int(0.3 / step),
    )
    paths = run.paths  # (steps + 1, M, 3)
    k = max(1, round(span / step))
    normals = q.many(paths.reshape(-1, 3))["normal"].reshape(paths.shape)
    cos = (
        np.einsum("smc,smc->sm", normals[k:], normals[:-k])
        if len(paths) > k
        else np.ones((1, len(points)))
    )
    turn = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max(axis=0)
    return run.reached & (turn <= max_turn_deg)


def tool_clearance(
    cloud: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    *,
    radius: float = 0.03,
    height: tuple[float, float] = (0.02, 0.2),
) -> np.ndarray:
    """Whether the cylinder of ``radius`` along each point's normal, ``height`` above it (m),
    is free of cloud points: room for the tool's shaft (an ear over the point leaves none)."""
    d = cloud[None, :, :] - points[:, None, :]  # (M, N, 3); M is a few dozen candidates
    along = np.einsum("mnc,mc->mn", d, normals)
    across = np.linalg.norm(d - along[..., None] * normals[:, None, :], axis=2)
    blocked = (along > height[0]) & (along < height[1]) & (across < radius)
    return ~blocked.any(axis=1)


def reachable(scenario: TeleopScenario, starts: np.ndarray) -> np.ndarray:
    """Whether the station can start with the tool tip at each point (world, m): the same
    inverse kinematics as :func:`teleop_vf.diagrams.station.build_station` (tool axis along
    the bunny's normal there, joint limits)."""
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    add_iiwa_with_tool(plant)
    plant.Finalize()
    normals = bunny_normal_lookup(scenario)
    q0 = np.asarray(scenario.iiwa_positions, float)
    ok = np.zeros(len(starts), dtype=bool)
    for k, p in enumerate(np.asarray(starts, float)):  # one IK program per candidate
        try:
            solve_tool_ik(plant, p, normals(p), q0)
        except RuntimeError:
            continue
        ok[k] = True
    return ok


def straight_line_crosses(
    a: np.ndarray, b: np.ndarray, obstacle: np.ndarray, radius: float, samples: int = 64
) -> np.ndarray:
    """Whether each segment a→b (M, 3) passes within ``radius`` of an obstacle point."""
    if len(obstacle) == 0:
        return np.zeros(len(a), dtype=bool)
    s = np.linspace(0.0, 1.0, samples)
    pts = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]
    d = cKDTree(obstacle).query(pts.reshape(-1, 3))[0].reshape(len(a), samples)
    return (d < radius).any(axis=1)


@dc.dataclass(frozen=True)
class GuidanceOutcome:
    """One guidance run: reached the target, control steps inside the obstacle, contact
    fraction from the operator's first command to the target (or the end), simulated time from
    that command to the target (NaN if not reached), the path in contact (m)."""

    reached: bool
    obstacle_entries: int
    contact_fraction: float
    time_to_target_s: float
    path: np.ndarray


def guidance_outcome(run: SessionRun, targets: Sequence[str]) -> GuidanceOutcome:
    """Read a guidance run's log (see :class:`GuidanceOutcome`)."""
    log = run.log
    t = np.asarray(log.time)
    contact = np.asarray(log.in_contact) > 0.5
    # From the first sample in contact with the operator in charge (the tool settles first).
    touching = (np.asarray(log.hold) < 0.5) & contact
    start = int(np.argmax(touching)) if touching.any() else len(t)
    in_target = np.isin(np.asarray(log.region), _codes(run.region_names, targets))
    in_target[:start] = False
    reached = bool(in_target.any())
    end = int(np.argmax(in_target)) if reached else len(t) - 1
    window = slice(start, end + 1)
    contact = contact[window]
    return GuidanceOutcome(
        reached=reached,
        obstacle_entries=int(log.obstacle_steps[-1]) if len(t) else 0,
        contact_fraction=float(contact.mean()) if contact.size else math.nan,
        time_to_target_s=float(t[end] - t[start]) if reached else math.nan,
        path=np.asarray(log.tool_position)[window],
    )


def reached_target(targets: Sequence[str]) -> Callable[[np.ndarray, tuple[str, ...]], bool]:
    """A stop condition: the fixture's contact point lies in one of ``targets``."""
    wanted = set(targets)

    def until(status: np.ndarray, names: tuple[str, ...]) -> bool:
        code = round(float(status[STATUS_INDEX["region"]]))
        return 0 <= code < len(names) and names[code] in wanted

    return until
