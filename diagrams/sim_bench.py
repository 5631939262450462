"""``teleop-vf bench-sim``: the whole teleoperation loop, timed stage by stage.

Each scenario (``configs/bunny_force.yaml``, ``bunny_speed.yaml``, ``bunny_guidance.yaml`` by
default) runs at its own rates (plant step, ``control_period``, ``fixture_period``) with the
camera capturing at 1 Hz (:data:`BENCH_OVERRIDES`; a capture starts a new field in the worker
process when none is pending, so a loop faster than the worker skips captures) and Meshcat on
and recording, as fast as it can. It reports the real-time factor
of the whole run (the first field is computed on the loop, as in ``teleop-vf sim``) and after
``warm_up`` seconds, the tracking metrics, and the wall time per simulated millisecond spent in
each stage: the Python systems' callbacks, and the camera's render (Drake's VTK engine, C++,
asked for by the cloud acquisition) and the plant's output ports the controller reads (with
unsampled output ports the contact solve happens there, and the plant's step reuses it); what is
left is Drake's own: the plant's step (SAP and the
hydroelastic contact), SceneGraph, Meshcat's publishing, the logger and the events. The plant
alone is timed too: the same plant, contact and PD, its setpoint replaying the run's path over
the bunny (:func:`plant_alone_step`), and nothing else; the Python share is the Python stages'
time over the plant alone's.

The stages are timed by wrapping the systems' Python callbacks (each calc or event method of
:data:`STAGES`) while the diagram is built and run; a wrapper costs well under a microsecond per
call.
"""

from __future__ import annotations

import contextlib
import dataclasses as dc
import functools
import math
import os
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from teleop_vf.experiments.metrics import RunLog, teleop_metrics
from teleop_vf.paths import config_path
from teleop_vf.systems import camera, controller, fields, fixture, safety, visualization

from .station import add_station_plant, bunny_normal_lookup, solve_tool_ik
from .teleop import TeleopScenario, build_teleop, read_run_log

__all__ = [
    "BENCH_OVERRIDES",
    "SCENARIOS",
    "STAGES",
    "SimBenchReport",
    "SimBenchRow",
    "plant_alone_step",
    "run_sim_bench",
]

#: The scenarios benchmarked by default (in ``configs/``).
SCENARIOS = ("bunny_force.yaml", "bunny_speed.yaml", "bunny_guidance.yaml")

#: What every benchmarked scenario is run with: the camera at 1 Hz (twice the scenarios' rate,
#: so that the run sees several fields); everything else is the scenario's.
BENCH_OVERRIDES = "cloud: {period: 1.0}\n"

#: The stages that are not Python: the plant's measured state and contact torques (its contact
#: solve, which its step then reuses) that the controller reads, and the camera's render, C++
#: evaluated inside the controller's and the cloud acquisition's events.
NATIVE_STAGES = ("plant ports", "camera render")

#: Stage name → the (class, method names) whose Python time it counts.
STAGES: dict[str, tuple[tuple[type, tuple[str, ...]], ...]] = {
    "controller": (
        (
            controller.HybridForceMotionController,
            (
                "_update",
                "_compiled_update",
                "CalcToolPose",
                "CalcToolPosition",
                "CalcToolVelocity",
                "CalcNormalForce",
                "CalcInContact",
            ),
        ),
    ),
    "contact sensor": ((controller.ContactForceSensor, ("CalcContactForce",)),),
    "fixture": (
        (
            fixture.FixtureFilter,
            ("_update",),
        ),
    ),
    "safety monitor": (
        (safety.SafetyMonitor, ("_update", "CalcProtectiveStop", "CalcSafetyStatus")),
    ),
    "plant ports": ((controller.HybridForceMotionController, ("_measure",)),),
    "camera render": ((camera.CloudAcquisition, ("images",)),),
    "camera & fields": (
        (camera.CloudAcquisition, ("_take", "CalcPointCloud", "CalcCloudStamp")),
        (fields.FieldComputation, ("_check", "_initialize", "CalcFixtureField")),
    ),
    "Meshcat views": (
        (visualization.FixtureVisualizer, ("_draw",)),
        (visualization.MeshcatFixtureControls, ("_poll", "CalcFixtureOverrides")),
    ),
}


class _StageClock:
    """Exclusive wall time per stage: a callback's time less that of the callbacks it calls
    (an input's Eval may run another system's calc)."""

    def __init__(self, now: Callable[[], float] = time.perf_counter) -> None:
        self.now = now
        self.seconds: dict[str, float] = {name: 0.0 for name in STAGES}
        self._inner: list[float] = []

    def reset(self) -> None:
        self.seconds = {name: 0.0 for name in STAGES}

    def wrap(self, stage: str, method: Callable) -> Callable:
        inner, now = self._inner, self.now

        @functools.wraps(method)
        def timed(*args, **kwargs):
            inner.append(0.0)
            start = now()
            try:
                return method(*args, **kwargs)
            finally:
                spent = now() - start
                self.seconds[stage] += spent - inner.pop()
                if inner:
                    inner[-1] += spent

        return timed

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Wrap the stages' methods while systems are built (they bind their callbacks then)
        and run (a callback calls the others by name)."""
        saved = []
        for stage, targets in STAGES.items():
            for cls, names in targets:
                for name in names:
                    original = cls.__dict__[name]
                    saved.append((cls, name, original))
                    setattr(cls, name, self.wrap(stage, original))
        try:
            yield
        finally:
            for cls, name, original in saved:
                setattr(cls, name, original)


@dc.dataclass(frozen=True)
class SimBenchRow:
    """One scenario's run: metrics (see :func:`teleop_vf.experiments.metrics.teleop_metrics`), the
    wall time per simulated millisecond (µs) after the warm-up, in total and per stage of
    :data:`STAGES`, and the plant alone's (:func:`plant_alone_step`; NaN without contact)."""

    scenario: str
    realtime_factor: float
    steady_realtime_factor: float
    contact_fraction: float
    force_rms_error_n: float
    force_max_n: float
    speed_rms_error_mps: float
    obstacle_entries: int
    ms_us: float
    stage_us: dict[str, float]
    plant_alone_us: float = math.nan

    @property
    def drake_us(self) -> float:
        """What the stages leave of a simulated millisecond: Drake's own work."""
        return self.ms_us - sum(self.stage_us.values())

    @property
    def python_us(self) -> float:
        """The Python stages' time per simulated millisecond (the render is C++)."""
        return sum(v for k, v in self.stage_us.items() if k not in NATIVE_STAGES)

    @property
    def python_share(self) -> float:
        """The Python stages' time over the plant alone's."""
        return self.python_us / self.plant_alone_us


@dc.dataclass(frozen=True)
class SimBenchReport:
    rows: list[SimBenchRow]
    machine: str
    load: tuple[float, float]  # 1-minute load average before and after
    clock: str = "wall"  # what the times are: "wall" or "thread CPU"

    def to_markdown(self, command: str) -> str:
        stages = list(STAGES)
        head = (
            "| scenario | real time (whole run / after warm-up) | contact | force RMS / max "
            "| speed RMS | obstacle entries | µs per simulated ms | "
            + " | ".join(stages)
            + " | Drake (plant, SceneGraph, Meshcat, logger, events) | plant alone "
            "| Python / plant alone |"
        )
        lines = [
            f"`{command}` on {self.machine}, load average {self.load[0]:.2f} before and "
            f"{self.load[1]:.2f} after (other work on the machine slows the loop).",
            "",
            head,
            "|" + "---|" * (10 + len(stages)),
        ]
        for r in self.rows:
            cells = [
                r.scenario,
                f"{r.realtime_factor:.2f}× / {r.steady_realtime_factor:.2f}×",
                f"{r.contact_fraction:.2f}",
                f"{r.force_rms_error_n:.3f} / {r.force_max_n:.1f} N",
                f"{1000 * r.speed_rms_error_mps:.1f} mm/s",
                str(r.obstacle_entries),
                f"{r.ms_us:.0f}",
                *(f"{r.stage_us[s]:.0f}" for s in stages),
                f"{r.drake_us:.0f}",
                f"{r.plant_alone_us:.0f}",
                f"{100 * r.python_share:.0f} %",
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines += [
            "",
            f"Times are {self.clock} µs per simulated ms after the warm-up (the real-time "
            "factors are wall time). The plant alone: the same "
            "plant, its PD setpoint replaying each run's path 4 mm into the surface. Python: "
            f"the stages but {', '.join(NATIVE_STAGES)} (Drake's C++).",
        ]
        return "\n".join(lines)


def _machine() -> str:
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{os.cpu_count()} cores ({model}), Python {platform.python_version()}"


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return math.nan


def plant_alone_step(
    scenario: TeleopScenario,
    times: np.ndarray,
    path: np.ndarray,
    begin: float,
    press: float = 0.004,
    now: Callable[[], float] = time.perf_counter,
) -> float:
    """Wall µs per simulated millisecond of the scenario's plant alone replaying a tool path (``path`` (K, 3) at
    ``times`` (K,), e.g. a run's log): the PD setpoint follows, by inverse kinematics at each
    knot, the bunny's surface point nearest the path, ``press`` metres in along the normal, with
    the tool along the normal (gravity compensated by the plant). Timed from ``begin`` (s) by
    ``now`` (wall clock; ``time.thread_time``: this thread's CPU)."""
    builder = DiagramBuilder()
    plant, _, iiwa, _, _ = add_station_plant(scenario, builder)
    normals = bunny_normal_lookup(scenario)
    q = np.asarray(scenario.iiwa_positions, float)
    knots = []
    for p in path:
        surface = normals.vertices[np.argmin(np.linalg.norm(normals.vertices - p, axis=1))]
        n = normals(surface)
        q = solve_tool_ik(plant, surface - press * n, n, q)
        knots.append(q)
    plant.SetDefaultPositions(iiwa, knots[0])
    setpoint = builder.AddSystem(
        TrajectorySource(
            PiecewisePolynomial.FirstOrderHold(times, np.column_stack(knots)),
            output_derivative_order=1,
        )
    )
    builder.Connect(setpoint.get_output_port(), plant.get_desired_state_input_port(iiwa))
    torque = builder.AddSystem(ConstantVectorSource(np.zeros(len(q))))
    builder.Connect(torque.get_output_port(), plant.get_actuation_input_port(iiwa))
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    end = float(times[-1])
    simulator.AdvanceTo(begin)
    start = now()
    simulator.AdvanceTo(end)
    return 1e3 * (now() - start) / (end - begin)


def _run_one(
    path: Path,
    duration: float | None,
    warm_up: float,
    meshcat: Meshcat | None,
    overrides: str,
    now: Callable[[], float],
) -> tuple[SimBenchRow, TeleopScenario, RunLog]:
    scenario = TeleopScenario.load(path, data=BENCH_OVERRIDES + overrides)
    clock = _StageClock(now)
    end = scenario.simulation_duration if duration is None else duration
    if not end > warm_up:
        raise ValueError(f"the run ({end} s) must be longer than the warm-up ({warm_up} s)")
    with clock.installed():  # (while built and run: the callbacks call each other by name)
        diagram, handles = build_teleop(scenario, "script", meshcat)
        simulator = Simulator(diagram)
        simulator.set_target_realtime_rate(0.0)
        try:
            if meshcat is not None:
                meshcat.Delete()
                meshcat.StartRecording(
                    frames_per_second=32.0, set_visualizations_while_recording=True
                )
            simulator.Initialize()
            start = time.perf_counter()
            simulator.AdvanceTo(warm_up)  # the first field, numba's first calls
            clock.reset()
            steady, steady_clock = time.perf_counter(), now()
            simulator.AdvanceTo(end)
            stop, stop_clock = time.perf_counter(), now()
        finally:
            handles.close()
            if meshcat is not None:
                meshcat.StopRecording()
    log = read_run_log(handles, simulator.get_context())
    metrics = teleop_metrics(log, stop - start)
    ms = 1e3 * (end - warm_up)
    row = SimBenchRow(
        scenario=path.name,
        realtime_factor=metrics["realtime_factor"],
        steady_realtime_factor=(end - warm_up) / (stop - steady),
        contact_fraction=metrics["contact_fraction"],
        force_rms_error_n=metrics["force_rms_error_n"],
        force_max_n=metrics["force_max_n"],
        speed_rms_error_mps=metrics["speed_rms_error_mps"],
        obstacle_entries=metrics["obstacle_entries"],
        ms_us=1e6 * (stop_clock - steady_clock) / ms,
        stage_us={k: 1e6 * v / ms for k, v in clock.seconds.items()},
    )
    return row, scenario, log


#: s after the run's first contact from which the plant-alone replay is timed (the press settled).
_REPLAY_SETTLE = 0.5


def _replay(
    scenario: TeleopScenario,
    log: RunLog,
    now: Callable[[], float] = time.perf_counter,
    knot_period: float = 0.25,
) -> float:
    """:func:`plant_alone_step` along the run's path in contact, a knot every ``knot_period``
    and one at its last contact, timed from :data:`_REPLAY_SETTLE` after the first contact;
    NaN if the run's contact ends before that."""
    contact = np.flatnonzero(np.asarray(log.in_contact) > 0.5)
    if len(contact) < 2:
        return math.nan
    first, last = contact[0], contact[-1]
    begin = log.time[first] + _REPLAY_SETTLE
    times = np.append(np.arange(0.0, log.time[last], knot_period), log.time[last])
    if not times[-1] > begin:
        return math.nan
    rows = np.clip(np.searchsorted(log.time, times), first, last)
    return plant_alone_step(scenario, times, log.tool_position[rows], begin=begin, now=now)


def run_sim_bench(
    configs: Sequence[str | Path] | None = None,
    *,
    duration: float | None = None,
    warm_up: float = 0.5,
    meshcat: bool = True,
    progress: Callable[[str], None] | None = None,
    overrides: str = "",
    cpu: bool = False,
) -> SimBenchReport:
    """Run each scenario (default: :data:`SCENARIOS` in the repository's ``configs/``) for
    ``duration`` simulated seconds (default: its own) and time it; see the module docstring.
    ``overrides`` (YAML) is applied over each scenario after :data:`BENCH_OVERRIDES`, e.g.
    ``"plant_config: {time_step: 0.001}"`` to time another plant step. With ``cpu`` the times
    (not the real-time factors) are the simulation thread's CPU time (``time.thread_time``):
    on a shared machine they count only what the loop itself ran."""
    now = time.thread_time if cpu else time.perf_counter
    if configs is None:
        configs = [config_path(name) for name in SCENARIOS]
    viewer = Meshcat(MeshcatParams(port=0)) if meshcat else None
    load_before = _load()
    rows = []
    for config in configs:
        row, scenario, log = _run_one(Path(config), duration, warm_up, viewer, overrides, now)
        row = dc.replace(row, plant_alone_us=_replay(scenario, log, now))
        rows.append(row)
        if progress is not None:
            progress(
                f"{row.scenario}: {row.realtime_factor:.2f}× real time, "
                f"{row.ms_us:.0f} µs per simulated ms, plant alone {row.plant_alone_us:.0f}"
            )
    return SimBenchReport(rows, _machine(), (load_before, _load()), "thread CPU" if cpu else "wall")
