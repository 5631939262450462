"""The full teleoperation diagram: station, cloud, fixture fields, fixture filter and an operator.

:func:`build_teleop` wires the station (:func:`teleop_vf.diagrams.station.build_station`) with
:class:`FieldComputation` on the camera's clouds, :class:`FixtureFilter` between the operator
and the controller, and an operator source on the filter's ``operator_command`` port: the
scenario's script (:class:`ScriptedOperator`) or a zenoh link (:class:`ZenohCommandSource`).
:func:`run` simulates it, logs at 100 Hz and writes ``metrics.json`` and plots.

A :class:`TeleopScenario` is a station :class:`Scenario` with the fixture's fields by role
(``fixture_fields: {force: {spec: ..., frame: scan}, speed: ..., guidance: ..., direction: ...,
orientation: ...}``), the fixture's constants (``fixture``) and period (``fixture_period``, by
default the controller's) and the script's assistance timeline (``assist``); see
``configs/bunny_force.yaml``. The camera's cloud
carries colours only when a field selects regions by colour (else no colour image is rendered).
"""

import dataclasses as dc
import json
import math
import sys
import time
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Multiplexer, VectorLogSink

from teleop_vf.control.fixture import FixtureConfig
from teleop_vf.control.safety import SafetyConfig
from teleop_vf.control.schedule import SetpointSchedule
from teleop_vf.experiments.metrics import RunLog, json_ready, teleop_metrics, write_plots
from teleop_vf.field.creases import check_crease_parameters
from teleop_vf.field.regions import ColorSelector, CreaseSelector
from teleop_vf.systems.fields import CREASE_REGION, FIXTURE_ROLES, ROLE_KINDS, FieldComputation
from teleop_vf.systems.fixture import (
    OPERATOR_COMMAND,
    OPERATOR_COMMAND_SIZE,
    STATUS_FIELDS,
    STATUS_INDEX,
    FixtureFilter,
)
from teleop_vf.systems.safety import SafetyMonitor
from teleop_vf.systems.scripted_operator import ScriptedOperator

from .models import TOOL_TIP_RADIUS
from .scenario import FieldSource, Scenario
from .station import StationHandles, build_station

__all__ = [
    "AssistKnot",
    "FixtureParams",
    "SafetyParams",
    "TeleopHandles",
    "TeleopScenario",
    "build_teleop",
    "read_run_log",
    "run",
    "script_timeline",
]


#: The crease guard's defaults (see FixtureParams), measured on the camera's view of the bunny
#: (1 mm depth noise, 3.6 mm spacing). A probe twice the tip: the tip's compliant contact
#: spreads over a concavity whose radius is near its own (on the back of the bunny's head, where
#: a 1 cm sphere fits within 0.4 mm, the surface's normal turns 44–65° within the contact), and
#: that contact bounced at 0–205 N; a probe 1.5× the tip still let it bounce to 138 N.
CREASE_PROBE_FACTOR = 2.0
CREASE_TOLERANCE = 0.0005
CREASE_MARGIN = 0.005
#: Free room the guard leaves around the specs' regions: the tool tip's radius, so that a tool
#: resting at a region's edge (guidance stops it just inside its target) keeps a region or free
#: points as its nearest from one noisy cloud to the next. Without it, a guidance run that saw a
#: fourth cloud counted 18–21 control steps "in the crease" while resting in the target.
CREASE_CLEARANCE = TOOL_TIP_RADIUS
#: The band along the scan's edge kept free of the tool: the tip's radius, so the contact point
#: stays a tip radius inside what the camera saw.
SCAN_EDGE_BAND = TOOL_TIP_RADIUS
#: How far a forbidden band (the scan's edge, a crease) may come nearer per cloud, as a fraction
#: of the obstacle margin that the fixture keeps between the tool and it: a tool held at the
#: margin stays out of the next band, and the wall pushes a tool that stands in its way out.
BAND_STEP = 0.5


@dc.dataclass
class FixtureParams:
    """The constants of :class:`teleop_vf.control.fixture.FixtureConfig`, with its defaults (its
    control period is the scenario's ``control_period``), as a scenario's YAML sets them. ``on_hold``: "hold" (stand still in contact) or "retreat"
    (lift off ``retreat_distance`` m along the normal at ``retreat_speed`` m/s, then stay).

    ``crease_guard`` (default on) forbids the creases the tool's tip cannot follow, found on
    every cloud (:class:`teleop_vf.field.regions.CreaseSelector`): the points where a probe sphere of
    ``crease_radius`` (m; twice the tip's radius) resting on the surface holds another point
    deeper than ``crease_tolerance``, and those within ``crease_margin`` of them, but none
    within ``crease_clearance`` of a region of the scenario's specs. With a
    guidance field they are an obstacle region of it, named ``crease``, so the flow goes
    around; otherwise they are forbidden in the fixture. A region of the scenario's specs keeps
    its points. Within 2 cm of the tool a forbidden crease moves at most half
    ``obstacle_margin`` per cloud (:func:`teleop_vf.systems.fields.fixture_field_from_cloud`).

    ``scan_edge_band`` (m; 0: none) makes the points within that distance of the scan's open
    boundary the forbidden region ``scan_edge``: the tool slides along the edge of what the
    camera saw or stops there. Pieces of the boundary smaller than the tip are left out, and the
    band moves at most half ``obstacle_margin`` per cloud
    (:func:`teleop_vf.control.fixture.scan_edge`). ``off_scan_distance`` (m): farther than that
    from the scanned surface the fixture holds (reason ``off_scan``).

    A direction field (``fixture_fields: {direction: ...}``) makes a stroke: the command's part
    across the field's line is damped by ``stroke_damping`` at full weight (α times the field's
    confidence over ``stroke_confidence``). An orientation field (``fixture_fields:
    {orientation: ...}``) gives the tool axis, turned at most ``axis_rate_deg`` (°/s) and leaning
    at most ``max_tilt_deg`` off −n; ``stroke`` and ``orientation`` switch them off."""

    default_force: float = FixtureConfig.default_force
    max_force: float = FixtureConfig.max_force
    default_speed: float = FixtureConfig.default_speed
    max_speed: float = FixtureConfig.max_speed
    assist: float = FixtureConfig.assist
    obstacle_margin: float = FixtureConfig.obstacle_margin
    escape_speed: float = FixtureConfig.escape_speed
    force_regulation: bool = FixtureConfig.force_regulation
    speed_regulation: bool = FixtureConfig.speed_regulation
    guidance: bool = FixtureConfig.guidance
    forbidden: bool = FixtureConfig.forbidden
    on_hold: str = FixtureConfig.on_hold  # an OnHold
    retreat_distance: float = FixtureConfig.retreat_distance
    retreat_speed: float = FixtureConfig.retreat_speed
    off_scan_distance: float = FixtureConfig.off_scan_distance
    backstop_margin: float = FixtureConfig.backstop_margin
    wall_deceleration: float = FixtureConfig.wall_deceleration
    stroke: bool = FixtureConfig.stroke
    stroke_damping: float = FixtureConfig.stroke_damping
    stroke_confidence: float = FixtureConfig.stroke_confidence
    climb_speed: float = FixtureConfig.climb_speed
    wall_slide_speed: float = FixtureConfig.wall_slide_speed
    orientation: bool = FixtureConfig.orientation
    axis_rate_deg: float = FixtureConfig.axis_rate_deg
    max_tilt_deg: float = FixtureConfig.max_tilt_deg
    scan_edge_band: float = SCAN_EDGE_BAND
    crease_guard: bool = True
    crease_radius: float = CREASE_PROBE_FACTOR * TOOL_TIP_RADIUS
    crease_tolerance: float = CREASE_TOLERANCE
    crease_margin: float = CREASE_MARGIN
    crease_clearance: float = CREASE_CLEARANCE

    def config(self, control_period: float) -> FixtureConfig:
        law = {
            k: v
            for k, v in dc.asdict(self).items()
            if not k.startswith("crease_") and k != "scan_edge_band"
        }
        return FixtureConfig(control_period=control_period, **law)

    def crease(self) -> CreaseSelector | None:
        """The crease guard's selector (world metres), or None when it is off."""
        if not self.crease_guard:
            return None
        values = (self.crease_radius, self.crease_tolerance, self.crease_margin)
        values += (self.crease_clearance,)
        names = ("crease_radius", "crease_tolerance", "crease_margin", "crease_clearance")
        check_crease_parameters(*values, names=tuple(f"fixture.{n}" for n in names))
        return CreaseSelector(*values)


@dc.dataclass
class SafetyParams:
    """The safety monitor's own limits (:class:`teleop_vf.control.safety.SafetyConfig`, with
    its defaults), as a scenario's ``safety:`` block sets them; ``enabled`` false leaves the
    monitor out of the diagram."""

    enabled: bool = True
    max_speed: float = SafetyConfig.max_speed
    max_force: float = SafetyConfig.max_force
    joint_margin: float = SafetyConfig.joint_margin
    joint_velocity_fraction: float = SafetyConfig.joint_velocity_fraction
    forbidden: bool = SafetyConfig.forbidden
    off_scan: bool = SafetyConfig.off_scan
    off_scan_distance: float = SafetyConfig.off_scan_distance
    region_tolerance: float = SafetyConfig.region_tolerance
    on_stop: str = SafetyConfig.on_stop  # an OnStop
    brake_time: float = SafetyConfig.brake_time
    period: float = SafetyConfig.period

    def config(self) -> SafetyConfig:
        return SafetyConfig(**{k: v for k, v in dc.asdict(self).items() if k != "enabled"})


@dc.dataclass
class AssistKnot:
    """From time ``t`` (s) on, the scripted operator asks for guidance weight ``assist``
    (negative: the fixture's default) with the deadman ``enable``d or not."""

    t: float = 0.0
    assist: float = -1.0
    enable: bool = True


@dc.dataclass
class TeleopScenario(Scenario):
    """A station scenario with a fixture (see the module docstring)."""

    fixture_fields: typing.Mapping[str, FieldSource] = dc.field(default_factory=dict)
    fixture: FixtureParams = dc.field(default_factory=FixtureParams)
    safety: SafetyParams = dc.field(default_factory=SafetyParams)
    assist: list[AssistKnot] = dc.field(default_factory=list)
    #: How often the field computation looks for a finished field or a new cloud, s.
    field_check_period: float = 0.05
    #: The fixture filter's period, s (0: the controller's ``control_period``). The operator's
    #: commands arrive at 200 Hz at most (the zenoh poll) and the contact point moves a tenth
    #: of a millimetre per millisecond, so the fixture may sample its field less often than the
    #: 1 kHz force loop runs; its obstacle bounds are for its own period (the controller holds
    #: each command until the next).
    fixture_period: float = 0.0

    def fixture_config(self) -> FixtureConfig:
        """The fixture's constants at its period (:attr:`fixture_period`)."""
        period = self.fixture_period or self.control_period
        if not period > 0:
            raise ValueError(f"fixture_period must not be negative, got {self.fixture_period}")
        return self.fixture.config(period)

    def fixture_specs(self) -> dict:
        unknown = set(self.fixture_fields) - set(FIXTURE_ROLES)
        if unknown:
            raise ValueError(
                f"fixture_fields: unknown role(s) {sorted(unknown)} (use {', '.join(FIXTURE_ROLES)})"
            )
        if not self.fixture_fields:
            raise ValueError("fixture_fields: the scenario names no field")
        specs = {role: source.load(self.bunny) for role, source in self.fixture_fields.items()}
        for role, spec in specs.items():
            if spec.field not in ROLE_KINDS[role]:
                kinds = " or ".join(f"'{k}'" for k in ROLE_KINDS[role])
                raise ValueError(
                    f"fixture_fields.{role}: {self.fixture_fields[role].spec} is a "
                    f"'{spec.field}' field; the {role} role takes field: {kinds}"
                )
        if self.fixture.crease_guard:
            for role, spec in specs.items():
                if CREASE_REGION in {r.name for r in spec.regions}:
                    raise ValueError(
                        f"fixture_fields.{role}: region name '{CREASE_REGION}' is the crease "
                        "guard's (rename it, or set fixture.crease_guard: false)"
                    )
        return specs


@dc.dataclass
class TeleopHandles:
    station: StationHandles
    fields: FieldComputation
    fixture: FixtureFilter
    operator: object
    logger: VectorLogSink
    extra: list = dc.field(default_factory=list)  # systems with a close() (zenoh link, ...)
    monitor: SafetyMonitor | None = None

    def close(self) -> None:
        self.fields.close()
        for system in self.extra:
            system.close()


# The logged columns, in order (name, size).
_LOG_COLUMNS = (
    ("normal_force", 1),
    ("force_setpoint", 1),
    ("tool_velocity", 3),
    ("surface_normal", 3),
    ("fixture_status", len(STATUS_FIELDS)),
    ("in_contact", 1),
    ("operator_command", OPERATOR_COMMAND_SIZE),
    ("tool_position", 3),
    ("tool_velocity_command", 3),
    ("tool_axis", 3),
)


def build_teleop(
    scenario: TeleopScenario,
    operator: Literal["script", "zenoh"] = "script",
    meshcat: Meshcat | None = None,
    *,
    link=None,
    script=None,
    asynchronous: bool = True,
    log_period: float = 0.01,
) -> tuple[Diagram, TeleopHandles]:
    """The teleoperation diagram. ``operator`` "script" plays the scenario's twists and assist
    timeline; "zenoh" takes commands from ``link`` (a :class:`teleop_vf.link.station_link.StationLink`,
    polled by a :class:`ZenohCommandSource`) and publishes the station's state on it (a
    :class:`StatePublisher`); the link is closed with the handles. ``script`` (a
    :class:`teleop_vf.link.script.OperatorScript`, world-frame steps) replaces the scenario's
    twists and assist timeline for "script". ``asynchronous`` false
    computes every field on the loop (deterministic; see :class:`FieldComputation`)."""
    if not scenario.camera_enabled:
        raise ValueError("the teleoperation diagram needs the camera (camera_enabled: true)")
    specs = scenario.fixture_specs()
    config = scenario.fixture_config()
    safety = scenario.safety.config() if scenario.safety.enabled else None
    builder = DiagramBuilder()
    # The cloud's colours are rendered only for fields that select regions by colour.
    colors = any(
        isinstance(r.select, ColorSelector) for spec in specs.values() for r in spec.regions
    )
    station_diagram, handles = build_station(scenario, meshcat, cloud_colors=colors)
    station = builder.AddSystem(station_diagram)
    handles.station = station
    fields = builder.AddNamedSystem(
        "field_computation",
        FieldComputation(
            specs,
            check_period=scenario.field_check_period,
            asynchronous=asynchronous,
            crease=scenario.fixture.crease(),
            edge_band=scenario.fixture.scan_edge_band,
            band_step=BAND_STEP * scenario.fixture.obstacle_margin,
        ),
    )
    try:
        builder.Connect(station.GetOutputPort("point_cloud"), fields.GetInputPort("point_cloud"))
        builder.Connect(station.GetOutputPort("cloud_stamp"), fields.GetInputPort("cloud_stamp"))
        start = handles.plant.CalcRelativeTransform(
            handles.plant.CreateDefaultContext(),
            handles.plant.world_frame(),
            handles.plant.GetFrameByName("tool_tip"),
        ).translation()
        fixture = builder.AddNamedSystem(
            "fixture_filter", FixtureFilter(config, initial_normal=handles.normals(start))
        )
        builder.Connect(
            fields.GetOutputPort("fixture_field"), fixture.GetInputPort("fixture_field")
        )
        builder.Connect(
            fields.GetOutputPort("waiting_field"), fixture.GetInputPort("waiting_field")
        )
        builder.Connect(
            station.GetOutputPort("tool_position"), fixture.GetInputPort("tool_position")
        )
        builder.Connect(
            station.GetOutputPort("tool_position"), fields.GetInputPort("tool_position")
        )
        for name in (
            "tool_velocity_command",
            "force_setpoint",
            "surface_normal",
            "hold",
            "tool_axis_command",
        ):
            builder.Connect(fixture.GetOutputPort(name), station.GetInputPort(name))
        builder.Connect(station.GetOutputPort("tool_axis"), fixture.GetInputPort("tool_axis"))

        extra = []
        if operator == "script":
            if script is None:
                schedule = scenario.operator.schedule()
                knots = [(k.t, k.assist, k.enable) for k in scenario.assist]
            else:
                schedule, knots = script_timeline(script)
            source = builder.AddNamedSystem("scripted_operator", ScriptedOperator(schedule, knots))
        elif operator == "zenoh":
            from teleop_vf.systems.zenoh_source import StatePublisher, ZenohCommandSource

            if link is None:
                raise ValueError("operator 'zenoh' needs a StationLink")
            source = builder.AddNamedSystem("zenoh_operator", ZenohCommandSource(link))
            extra.append(source)
            builder.Connect(station.GetOutputPort("tool_pose"), source.GetInputPort("tool_pose"))
            publisher = builder.AddNamedSystem("state_publisher", StatePublisher(link))
            for name in (
                "tool_position",
                "tool_velocity",
                "contact_force",
                "normal_force",
                "in_contact",
            ):
                builder.Connect(station.GetOutputPort(name), publisher.GetInputPort(name))
            for name in ("force_setpoint", "fixture_status"):
                builder.Connect(fixture.GetOutputPort(name), publisher.GetInputPort(name))
            builder.Connect(
                source.GetOutputPort("link_status"), publisher.GetInputPort("link_status")
            )
            builder.Connect(
                fields.GetOutputPort("fixture_field"), publisher.GetInputPort("fixture_field")
            )
        else:
            raise ValueError(f"operator must be 'script' or 'zenoh', got {operator!r}")
        builder.Connect(
            source.GetOutputPort("operator_command"), fixture.GetInputPort("operator_command")
        )
        monitor = None
        if safety is not None:
            monitor = _add_monitor(builder, safety, handles, station, fields, source)
            if operator == "zenoh":
                builder.Connect(
                    monitor.GetOutputPort("safety_status"), publisher.GetInputPort("safety_status")
                )

        if meshcat is not None:
            from teleop_vf.systems.visualization import FixtureVisualizer, MeshcatFixtureControls

            view = builder.AddNamedSystem("fixture_visualizer", FixtureVisualizer(meshcat))
            # Sliders for α and the fixture's switches, read by the filter at every step.
            controls = builder.AddNamedSystem(
                "fixture_controls", MeshcatFixtureControls(meshcat, config)
            )
            builder.Connect(
                controls.GetOutputPort("fixture_overrides"),
                fixture.GetInputPort("fixture_overrides"),
            )
            # Look at the bunny from the camera's side, above the table.
            target = np.array([scenario.bunny.x, scenario.bunny.y, 0.15])
            meshcat.SetCameraPose(target + np.array([0.35, 0.25, 0.3]), target)
            builder.Connect(
                fields.GetOutputPort("fixture_field"), view.GetInputPort("fixture_field")
            )
            for name in ("tool_position", "contact_force", "in_contact", "tool_pose"):
                builder.Connect(station.GetOutputPort(name), view.GetInputPort(name))
            builder.Connect(
                fixture.GetOutputPort("tool_axis_command"), view.GetInputPort("tool_axis_command")
            )

        mux = builder.AddNamedSystem("log_mux", Multiplexer([size for _, size in _LOG_COLUMNS]))
        outputs = {
            "normal_force": station.GetOutputPort("normal_force"),
            "force_setpoint": fixture.GetOutputPort("force_setpoint"),
            "tool_velocity": station.GetOutputPort("tool_velocity"),
            "surface_normal": fixture.GetOutputPort("surface_normal"),
            "fixture_status": fixture.GetOutputPort("fixture_status"),
            "in_contact": station.GetOutputPort("in_contact"),
            "operator_command": source.GetOutputPort("operator_command"),
            "tool_position": station.GetOutputPort("tool_position"),
            "tool_velocity_command": fixture.GetOutputPort("tool_velocity_command"),
            "tool_axis": station.GetOutputPort("tool_axis"),
        }
        for i, (name, _) in enumerate(_LOG_COLUMNS):
            builder.Connect(outputs[name], mux.get_input_port(i))
        logger = builder.AddNamedSystem(
            "logger", VectorLogSink(mux.get_output_port().size(), log_period)
        )
        builder.Connect(mux.get_output_port(), logger.get_input_port())
        for name in ("tool_position", "tool_velocity", "normal_force", "in_contact"):
            builder.ExportOutput(station.GetOutputPort(name), name)
        builder.ExportOutput(fixture.GetOutputPort("fixture_status"), "fixture_status")
        builder.ExportOutput(fixture.GetOutputPort("force_setpoint"), "force_setpoint")
        builder.ExportOutput(fields.GetOutputPort("fixture_field"), "fixture_field")
    except BaseException:
        fields.close()
        raise
    diagram = builder.Build()
    diagram.set_name("teleop")
    return diagram, TeleopHandles(handles, fields, fixture, source, logger, extra, monitor)


def _add_monitor(builder, config: SafetyConfig, handles, station, fields, source) -> SafetyMonitor:
    """The safety monitor on the station's measured outputs, the field and the operator's
    enable, acting on the controller's ``protective_stop`` input."""
    plant, iiwa = handles.plant, handles.iiwa
    monitor = builder.AddNamedSystem(
        "safety_monitor",
        SafetyMonitor(
            config,
            plant.GetPositionsFromArray(iiwa, plant.GetPositionLowerLimits()),
            plant.GetPositionsFromArray(iiwa, plant.GetPositionUpperLimits()),
            plant.GetVelocitiesFromArray(iiwa, plant.GetVelocityUpperLimits()),
        ),
    )
    for name in ("iiwa_state", "tool_velocity", "tool_position"):
        builder.Connect(station.GetOutputPort(name), monitor.GetInputPort(name))
    # The contact force from the plant's contact results, not the controller's estimate from
    # the joint torques: a sensor of its own.
    builder.Connect(
        station.GetOutputPort("contact_force_sensed"), monitor.GetInputPort("contact_force")
    )
    builder.Connect(fields.GetOutputPort("fixture_field"), monitor.GetInputPort("fixture_field"))
    builder.Connect(
        source.GetOutputPort("operator_command"), monitor.GetInputPort("operator_command")
    )
    builder.Connect(
        monitor.GetOutputPort("protective_stop"), station.GetInputPort("protective_stop")
    )
    builder.ExportOutput(monitor.GetOutputPort("safety_status"), "safety_status")
    return monitor


def script_timeline(script) -> tuple[SetpointSchedule, list[tuple[float, float, bool]]]:
    """The twists and (t, assist, enable) knots of an operator script's steps
    (:class:`teleop_vf.link.script.OperatorScript`), played from t = 0; after the last step the
    deadman is released."""
    times, twists, knots, t = [], [], [], 0.0
    for step in script.steps:
        if step.frame != "world":
            raise ValueError("a scripted operator in the simulation takes world-frame steps only")
        times.append(t)
        twists.append(step.linear if step.enable else (0.0, 0.0, 0.0))
        knots.append((t, -1.0 if step.assist is None else step.assist, step.enable))
        t += step.duration
    times.append(t)
    twists.append((0.0, 0.0, 0.0))
    knots.append((t, -1.0, False))
    schedule = SetpointSchedule(
        twist_times=times, twists=np.asarray(twists, float), force_times=[0.0], forces=[0.0]
    )
    return schedule, knots


def read_run_log(handles: TeleopHandles, root_context) -> RunLog:
    """The logged signals of a simulation of :func:`build_teleop`'s diagram (its root context)."""
    log = handles.logger.FindLog(root_context)
    return _run_log(log.data(), log.sample_times())


def _run_log(data: np.ndarray, times: np.ndarray) -> RunLog:
    columns, at = {}, 0
    for name, size in _LOG_COLUMNS:
        columns[name] = data[at : at + size].T
        at += size
    status = columns["fixture_status"]
    s = {name: status[:, i] for i, name in enumerate(STATUS_FIELDS)}
    command = columns["operator_command"]
    c = OPERATOR_COMMAND
    commanding = (np.linalg.norm(command[:, c.linear], axis=1) > 1e-9) & (
        command[:, c.enable] > 0.5
    )
    return RunLog(
        time=times,
        normal_force=columns["normal_force"][:, 0],
        force_setpoint=columns["force_setpoint"][:, 0],
        tool_velocity=columns["tool_velocity"],
        surface_normal=columns["surface_normal"],
        speed_setpoint=np.linalg.norm(columns["tool_velocity_command"], axis=1),
        region=s["region"],
        in_contact=columns["in_contact"][:, 0],
        hold=s["hold"],
        commanding=commanding.astype(float),
        tool_position=columns["tool_position"],
        obstacle_steps=s["obstacle_steps"],
        direction=np.column_stack([s[f"direction_{a}"] for a in "xyz"]),
        tool_axis=columns["tool_axis"],
        tool_axis_target=np.column_stack([s[f"target_{a}"] for a in "xyz"]),
        operator_velocity=command[:, c.linear],
    )


class RealTimeWatch:
    """The real-time factor of each stretch between two :meth:`lap` calls, and whether it has
    stayed below 90 % of the ``target`` for ``patience`` laps in a row (:meth:`warn`, once per
    such spell; no target: never)."""

    def __init__(self, target: float, patience: int = 3) -> None:
        self.target = float(target)
        self.patience = patience
        self._last: tuple[float, float] | None = None
        self._below = 0
        self._warned = False
        self.factor = math.nan

    def lap(self, sim_time: float, wall_time: float) -> float:
        """Record the clocks now; the factor since the previous lap (NaN at the first)."""
        if self._last is not None and wall_time > self._last[1]:
            self.factor = (sim_time - self._last[0]) / (wall_time - self._last[1])
            if self.target > 0 and self.factor < 0.9 * self.target:
                self._below += 1
            else:
                self._below, self._warned = 0, False
        self._last = (sim_time, wall_time)
        return self.factor

    def warn(self) -> bool:
        """True once per spell of ``patience`` slow laps."""
        if self._below >= self.patience and not self._warned:
            self._warned = True
            return True
        return False


#: Simulated seconds between the resets of the simulator's real-time pacing (see
#: :func:`_advance_paced`).
PACING_STRETCH = 0.05


def _advance_paced(simulator: Simulator, t_end: float) -> None:
    """Advance to ``t_end`` in stretches of :data:`PACING_STRETCH`, restarting the simulator's
    real-time pacing at each: after a stall (the first field, a slow machine) the simulation
    goes on at its target rate instead of running faster to catch up, which an operator would
    see as the tool speeding up."""
    context = simulator.get_context()
    while context.get_time() < t_end:
        simulator.ResetStatistics()
        simulator.AdvanceTo(min(t_end, context.get_time() + PACING_STRETCH))


def run(
    diagram: Diagram,
    handles: TeleopHandles,
    duration: float,
    realtime_rate: float = 1.0,
    report_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    meshcat: Meshcat | None = None,
) -> dict:
    """Simulate for ``duration`` seconds (inf: until Ctrl-C) at ``realtime_rate`` × real time
    (0: as fast as possible), report progress every simulated second, and return the metrics;
    with ``report_dir`` also write ``metrics.json``, ``log.npz``, ``force.png`` and
    ``speed.png`` there (and ``meshcat.html`` with ``meshcat``). Ctrl-C ends the run early,
    with the metrics of what was simulated. The field computation is closed at the end.

    Each progress line gives the real-time factor of the second just simulated; when it stays
    below 90 % of ``realtime_rate`` for three seconds in a row, one warning line says that the
    machine cannot keep up (again only after it has caught up in between)."""
    if progress is None:

        def progress(line: str) -> None:
            print(line, file=sys.stderr, flush=True)

    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(realtime_rate)
    context = simulator.get_mutable_context()
    wall0 = time.perf_counter()
    interrupted = False
    try:
        if meshcat is not None:
            meshcat.StartRecording(frames_per_second=32.0, set_visualizations_while_recording=True)
        simulator.Initialize()
        wall_start = time.perf_counter()
        progress(f"initialised in {wall_start - wall0:.1f} s")
        t = 0.0
        slow = RealTimeWatch(realtime_rate)
        slow.lap(context.get_time(), wall_start)
        # (A signal is a KeyboardInterrupt wherever it lands in the loop, not only inside an
        # advance: the report below is written either way.)
        try:
            while t < duration:
                t = min(duration, math.floor(t + 1.0))
                _advance_paced(simulator, t)
                sub = handles.fixture.GetMyContextFromRoot(context)
                status = handles.fixture.GetOutputPort("fixture_status").Eval(sub)
                speed, region, hold = (
                    status[STATUS_INDEX[k]] for k in ("speed_setpoint", "region", "hold")
                )
                station = handles.station.station
                station_context = station.GetMyContextFromRoot(context)
                force = station.GetOutputPort("normal_force").Eval(station_context)[0]
                now = time.perf_counter()
                factor = slow.lap(context.get_time(), now)
                progress(
                    f"t = {context.get_time():5.1f} s  force {force:5.2f} N  "
                    f"speed setpoint {speed:.3f} m/s  region {int(region)}  "
                    f"hold {int(hold)}  wall {now - wall_start:.1f} s  real time {factor:.2f}x"
                )
                if slow.warn():
                    progress(
                        f"warning: the simulation runs at {factor:.2f}x real time, below the "
                        f"target {realtime_rate:g}x: this machine cannot keep up. Motion is "
                        "slowed; the operator's watchdog still acts on wall-clock time "
                        "(docs/protocol.md)"
                    )
        except KeyboardInterrupt:
            interrupted = True
            progress(f"interrupted at t = {context.get_time():.2f} s")
        wall = time.perf_counter() - wall_start
    finally:
        handles.close()
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    log = handles.logger.FindLog(context)
    run_log = _run_log(log.data(), log.sample_times())
    metrics = teleop_metrics(run_log, wall)
    metrics["interrupted"] = interrupted
    metrics["field_computations"] = handles.fields.computations
    metrics["field_waits"] = handles.fields.waits
    if report_dir is not None:
        folder = Path(report_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "metrics.json").write_text(json.dumps(json_ready(metrics), indent=2) + "\n")
        np.savez_compressed(folder / "log.npz", **dc.asdict(run_log))
        write_plots(run_log, folder)
        if meshcat is not None:
            (folder / "meshcat.html").write_text(meshcat.StaticHtml())
    return metrics
