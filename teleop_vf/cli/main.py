"""The ``teleop-vf`` command line.

Each subcommand imports what it needs when it runs, so ``field`` and ``bench`` never pay for
(or depend on) pydrake. Bad input exits with status 2 and one line naming the problem.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from teleop_vf.errors import TeleopVFError, first_line

if TYPE_CHECKING:
    from teleop_vf.field.pipeline import FieldResult


class UsageError(TeleopVFError):
    """A command-line problem reported as one line with exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, status 2
        raise UsageError(f"{self.prog}: {message}")


def _cmd_field(args: argparse.Namespace) -> int:
    import time

    from teleop_vf.field.cloud_io import read_cloud
    from teleop_vf.field.pipeline import compute_field, write_result
    from teleop_vf.field.spec import load_spec

    out = Path(args.out)
    if out.suffix.lower() not in (".npz", ".ply"):
        raise UsageError(f"--out {out}: unsupported output format (use .npz or .ply)")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: the folder {out.parent} does not exist")
    spec = load_spec(args.spec)
    cloud = read_cloud(args.cloud)
    t0 = time.perf_counter()
    result = compute_field(cloud, spec, name=Path(args.cloud).name)
    elapsed = time.perf_counter() - t0
    write_result(result, out)
    seg = result.segmentation
    counts = ", ".join(
        f"{seg.name_of(r)} {int((seg.region == r).sum())}" for r in range(seg.count + 1)
    )
    print(
        f"{out}: {len(result.cloud)} points (h = {result.surface.spacing:.4g}), "
        f"{_kind(result)}, regions: {counts}; denoising: {result.denoising.describe()}; "
        f"computed in {elapsed:.2f} s"
    )
    if result.behaviour is not None and result.behaviour.unconstrained.any():
        print(
            f"warning: {int(result.behaviour.unconstrained.sum())} points lie in components "
            f"no region touches; they hold the fallback value {result.behaviour.fallback:g}",
            file=sys.stderr,
        )
    if result.guidance is not None and result.guidance.unreached.any():
        print(
            f"warning: {int(result.guidance.unreached.sum())} free points cannot reach a target "
            "along the surface; their flow is zero",
            file=sys.stderr,
        )
    if result.direction is not None and result.direction.unreached.any():
        print(
            f"warning: {int(result.direction.unreached.sum())} free points are reached by no "
            "region's direction; their direction and confidence are zero",
            file=sys.stderr,
        )
    if result.orientation is not None and result.orientation.unconstrained.any():
        print(
            f"warning: {int(result.orientation.unconstrained.sum())} points lie in components "
            "no region touches; they hold the smallest region tilt",
            file=sys.stderr,
        )
    return 0


def _kind(result: FieldResult) -> str:
    """The field kind for the summary line, with what a direction or orientation field shows:
    how it diffused, and its confidence or tilt range."""
    import numpy as np

    spec = result.spec
    if result.direction is not None:
        free = result.segmentation.region == 0
        c = result.direction.confidence[free]
        low = float(c.min()) if c.size else 1.0
        median = float(np.median(c)) if c.size else 1.0
        return (
            f"direction field ({spec.method}; confidence on the free region median "
            f"{median:.2f}, min {low:.2f})"
        )
    if result.orientation is not None:
        o = result.orientation
        source = (
            "regions" if spec.tilt_direction is None else f"a {spec.tilt_direction.field} field"
        )
        return (
            f"orientation field ({spec.method}; tilt {float(o.tilt.min()):.1f}–"
            f"{float(o.tilt.max()):.1f}°, toward the directions of {source})"
        )
    return f"{spec.field} field"


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.accuracy:
        return _bench_accuracy(args)
    if args.quick or args.sigmas:
        raise UsageError("--quick and --sigmas go with --accuracy")
    sizes = tuple(args.sizes or ((100_000,) if args.whole_process else ()))
    if any(s < 100 for s in sizes):
        raise UsageError("--sizes: each size must be at least 100 points")
    if args.repeats < 1:
        raise UsageError("--repeats must be at least 1")

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    if args.whole_process:
        from teleop_vf.experiments.whole_process import run_whole_process

        report = run_whole_process(sizes, rounds=args.repeats, progress=progress)
    else:
        from teleop_vf.experiments.bench import run_bench

        report = run_bench(
            sizes=sizes or (10_000, 30_000, 100_000), repeats=args.repeats, progress=progress
        )
    text = report.to_markdown()
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _bench_accuracy(args: argparse.Namespace) -> int:
    """``bench --accuracy``: agents along the guidance flow and the force field's error on
    noisy camera views, ours and the reference stack (a report folder: --out, default
    out/accuracy)."""
    if args.sizes or args.whole_process:
        raise UsageError("--accuracy takes neither --sizes nor --whole-process")
    sigmas = tuple(args.sigmas) if args.sigmas else None
    if sigmas is not None and not all(0 <= s <= 20 for s in sigmas):
        raise UsageError("--sigmas: each depth noise must be in 0..20 mm")
    from teleop_vf.experiments.accuracy import quick_shapes, run_accuracy, write_accuracy

    out = Path(args.out or "out/accuracy")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: not a folder (--accuracy writes a report folder)")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: the folder {out.parent} does not exist")

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    if args.quick:
        report = run_accuracy(
            shapes=quick_shapes(), sigmas_mm=sigmas or (0.0, 2.0), agents=20, progress=progress
        )
    elif sigmas is not None:
        report = run_accuracy(sigmas_mm=sigmas, progress=progress)
    else:
        report = run_accuracy(progress=progress)
    paths = write_accuracy(report, out)
    print(report.to_markdown())
    print(f"wrote {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0


def _cmd_bench_link(args: argparse.Namespace) -> int:
    from teleop_vf.experiments.link_bench import run_link_bench

    if not Path(args.config).is_file():
        raise UsageError(f"--config {args.config}: no such file")
    command = f"teleop-vf bench-link --config {args.config} --seconds {args.seconds:g}"
    if args.flood:
        command += f" --flood {args.flood}"
    print(run_link_bench(args.config, args.seconds, args.flood).to_markdown(command))
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0.5:
        raise UsageError("--duration must exceed the 0.5 s warm-up")
    for config in args.config or ():
        if not Path(config).is_file():
            raise UsageError(f"--config {config}: no such file")
    from teleop_vf.diagrams.sim_bench import BENCH_OVERRIDES, SCENARIOS, run_sim_bench
    from teleop_vf.diagrams.teleop import TeleopScenario
    from teleop_vf.paths import config_path

    overrides = "" if args.set is None else args.set + "\n"
    for config in args.config or [config_path(name) for name in SCENARIOS]:
        try:
            TeleopScenario.load(config, data=BENCH_OVERRIDES + overrides).fixture_specs()
        except (RuntimeError, ValueError, TypeError, OSError) as e:
            where = f"--set {args.set!r}" if args.set else f"--config {config}"
            raise UsageError(f"{where}: {first_line(e)}") from None
    command = "teleop-vf bench-sim" + "".join(f" --config {c}" for c in args.config or ())
    if args.duration is not None:
        command += f" --duration {args.duration:g}"
    if args.no_meshcat:
        command += " --no-meshcat"
    if args.set:
        command += f" --set '{args.set}'"
    if args.cpu:
        command += " --cpu"
    report = run_sim_bench(
        args.config,
        duration=args.duration,
        meshcat=not args.no_meshcat,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
        overrides=overrides,
        cpu=args.cpu,
    )
    text = report.to_markdown(command)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: not a folder")
    from teleop_vf.diagrams.demo import run_demo

    meshcat = None
    if not args.no_meshcat:
        from pydrake.geometry import Meshcat, MeshcatParams

        meshcat = Meshcat(MeshcatParams(port=args.meshcat_port or 0))
        print(f"Meshcat: {meshcat.web_url()}", flush=True)

    def log(line: str) -> None:
        print(line, flush=True)

    try:
        return run_demo(out, quick=args.quick, meshcat=meshcat, log=log)
    except RuntimeError as e:  # a run that cannot go on (no field, the operator failed, ...)
        print(f"error: demo stopped: {first_line(e)}", file=sys.stderr)
        return 1


def _cmd_sim(args: argparse.Namespace) -> int:
    import math

    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be positive")
    if not args.realtime >= 0:
        raise UsageError("--realtime must be 0 (as fast as possible) or positive")
    operator = args.operator
    if operator not in ("script", "zenoh") and not operator.startswith("script:"):
        raise UsageError(f"--operator {operator}: use script, script:FILE or zenoh")
    if not Path(args.config).is_file():
        raise UsageError(f"--config {args.config}: no such file")
    from teleop_vf.diagrams.teleop import TeleopScenario, build_teleop, run

    try:
        scenario = TeleopScenario.load(args.config)
        scenario.fixture_specs()
        scenario.fixture_config()
    except (RuntimeError, ValueError, TypeError, OSError) as e:
        raise UsageError(f"--config {args.config}: {first_line(e)}") from None
    meshcat = None
    if not args.no_meshcat:
        from pydrake.geometry import Meshcat, MeshcatParams

        meshcat = Meshcat(MeshcatParams(port=args.meshcat_port or 0))
        print(f"Meshcat: {meshcat.web_url()}", flush=True)
    script = None
    if operator.startswith("script:"):
        from teleop_vf.link.script import load_script

        try:
            script = load_script(operator.split(":", 1)[1])
        except (OSError, ValueError) as e:
            raise UsageError(f"--operator {operator}: {first_line(e)}") from None
        if any(step.frame != "world" for step in script.steps):
            raise UsageError(f"--operator {operator}: only world-frame steps can be played here")
        operator = "script"
    duration = args.duration
    if duration is None:
        duration = math.inf if operator == "zenoh" else scenario.simulation_duration
        if script is not None:
            duration = sum(step.duration for step in script.steps) + 0.5

    built: dict = {}

    def simulate(link=None):
        try:
            diagram, handles = build_teleop(scenario, operator, meshcat, link=link, script=script)
        except (RuntimeError, ValueError, OSError) as e:
            raise UsageError(f"--config {args.config}: {first_line(e)}") from None
        built["handles"] = handles
        return run(diagram, handles, duration, args.realtime, args.report, meshcat=meshcat)

    def field_at(x: float, y: float, z: float) -> dict:
        """The ``field`` queryable: the fixture at a point, from the newest field."""
        import numpy as np

        handles = built.get("handles")
        field = None if handles is None else handles.fields.latest
        if field is None:
            raise LookupError("no field computed yet")
        s = field.sample(np.array([x, y, z], dtype=float))
        return {
            "point": [float(v) for v in s.point],
            "normal": [float(v) for v in s.normal],
            "region": s.region,
            "force_setpoint": s.force,
            "speed_setpoint": s.speed,
            "guidance": [float(v) for v in s.flow],
            "in_obstacle": bool(s.in_obstacle),
            "obstacle_distance": float(s.obstacle_distance),
        }

    if operator == "zenoh":
        from teleop_vf.link.protocol import DEFAULT_ENDPOINT, Keys
        from teleop_vf.link.session import SessionOptions, open_session
        from teleop_vf.link.station_link import StationLink

        try:
            keys = Keys(args.station) if args.station else Keys()
            listen = tuple(args.listen or ())
            if not (listen or args.connect or args.zenoh_config):
                listen = (DEFAULT_ENDPOINT,)  # where the operator tools look by default
            options = SessionOptions(
                listen=listen,
                connect=tuple(args.connect or ()),
                config_file=args.zenoh_config,
            )
        except ValueError as e:
            raise UsageError(first_line(e)) from None
        with open_session(options) as session:
            link = StationLink(session, keys, config={"scenario": str(args.config)}, field=field_at)
            print(f"station {keys.station}: waiting for an operator on {keys.cmd}", flush=True)
            metrics = simulate(link)
    else:
        metrics = simulate()
    print(
        "real-time factor {realtime_factor:.2f}, contact {contact_fraction:.2f}, force RMS "
        "error {force_rms_error_n:.2f} N (max force {force_max_n:.1f} N), speed RMS error "
        "{speed_rms_error_mps:.4f} m/s, obstacle entries {obstacle_entries}, path "
        "{path_length_m:.3f} m".format(**metrics)
    )
    if args.report:
        print(f"report: {args.report}")
    return 0


def _cmd_stress(args: argparse.Namespace) -> int:
    import math

    from teleop_vf.experiments.stress.campaign import DEFAULT_SCENARIOS, Campaign, run_campaign
    from teleop_vf.experiments.stress.operators import parse_operators
    from teleop_vf.experiments.stress.promises import Limits

    if args.runs < 1:
        raise UsageError("--runs must be at least 1")
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError("--seconds must be positive")
    if args.seed < 0:
        raise UsageError("--seed must not be negative")
    try:
        operators = parse_operators(args.operators)
    except ValueError as e:
        raise UsageError(f"--operators {args.operators}: {first_line(e)}") from None
    configs = tuple(args.config or DEFAULT_SCENARIOS)
    for config in configs:
        if not Path(config).is_file():
            raise UsageError(f"--config {config}: no such file")
        try:
            Limits.from_scenario(config)
        except ValueError as e:
            raise UsageError(f"--config {first_line(e)}") from None
    report = Path(args.report)
    if report.exists() and not report.is_dir():
        raise UsageError(f"--report {report}: not a folder")
    campaign = Campaign(configs, operators, args.runs, args.seconds, args.seed, report)
    results, text = run_campaign(
        campaign, progress=lambda line: print(line, file=sys.stderr, flush=True)
    )
    print(text)
    broken = [r for r in results if not r.held]
    if broken:
        print(f"{len(broken)} of {len(results)} runs broke a promise", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="teleop-vf", description="Diffusion-based virtual fixtures on surfaces.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    f = sub.add_parser("field", help="diffuse a spec's behaviours over a cloud")
    f.add_argument("cloud", help="point cloud: .ply, .pcd, .xyz or .npz")
    f.add_argument("--spec", required=True, help="field specification (YAML)")
    f.add_argument("--out", required=True, help="output: .npz or .ply")
    f.set_defaults(run=_cmd_field)

    b = sub.add_parser("bench", help="time the field pipeline against the reference stack")
    b.add_argument(
        "--sizes",
        nargs="+",
        type=int,
        help="cloud sizes (default 10000 30000 100000; --whole-process 100000)",
    )
    b.add_argument("--repeats", type=int, default=3, help="timed runs (rounds) per size")
    b.add_argument(
        "--whole-process",
        action="store_true",
        help="time `teleop-vf field` and the reference as a script, each a process start to exit",
    )
    b.add_argument(
        "--accuracy",
        action="store_true",
        help="agents along the flow and force errors on noisy camera views, ours and the "
        "reference stack (a report folder, default out/accuracy)",
    )
    b.add_argument("--quick", action="store_true", help="with --accuracy: the short setting")
    b.add_argument(
        "--sigmas",
        nargs="+",
        type=float,
        help="with --accuracy: depth noise levels in mm (default 0 0.5 1 2 3)",
    )
    b.add_argument("--out", help="also write the markdown report here (--accuracy: a folder)")
    b.set_defaults(run=_cmd_bench)

    bl = sub.add_parser(
        "bench-link", help="command latency and state rate of a station running at real time"
    )
    bl.add_argument("--config", default="configs/bunny_force.yaml", help="station scenario")
    bl.add_argument("--seconds", type=float, default=10.0, help="how long to send commands")
    bl.add_argument("--flood", type=int, default=0, help="malformed messages per second")
    bl.set_defaults(run=_cmd_bench_link)

    bs = sub.add_parser(
        "bench-sim",
        help="the loop with camera and Meshcat at the scenarios' rates: real time, time per stage",
    )
    bs.add_argument(
        "--config",
        action="append",
        metavar="FILE",
        help="scenario to run (repeatable; default: configs/bunny_{force,speed,guidance}.yaml)",
    )
    bs.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    bs.add_argument("--no-meshcat", action="store_true", help="no Meshcat server")
    bs.add_argument("--out", help="also write the markdown table here")
    bs.add_argument(
        "--set",
        metavar="YAML",
        help="applied over each scenario, e.g. 'plant_config: {time_step: 0.001}'",
    )
    bs.add_argument(
        "--cpu",
        action="store_true",
        help="times in the loop thread's CPU time, not wall (for a shared machine)",
    )
    bs.set_defaults(run=_cmd_bench_sim)

    d = sub.add_parser("demo", help="run the paper's experiments and write a report")
    d.add_argument("--out", default="out/demo", help="report folder (default out/demo)")
    d.add_argument("--quick", action="store_true", help="fewer starts, shorter runs")
    d.add_argument("--no-meshcat", action="store_true", help="no Meshcat server or recording")
    d.add_argument("--meshcat-port", type=int, default=None, help="Meshcat's port (default: free)")
    d.set_defaults(run=_cmd_demo)

    s = sub.add_parser("sim", help="simulate the teleoperation station with its fixtures")
    s.add_argument("--config", required=True, help="teleoperation scenario (YAML)")
    s.add_argument(
        "--duration",
        type=float,
        help="simulated seconds (default: the scenario's; zenoh: until Ctrl-C)",
    )
    s.add_argument(
        "--realtime",
        type=float,
        default=1.0,
        help="target real-time rate (default 1; 0: as fast as possible)",
    )
    view = s.add_mutually_exclusive_group()
    view.add_argument("--meshcat-port", type=int, help="Meshcat port (default: a free one)")
    view.add_argument("--no-meshcat", action="store_true", help="no Meshcat server")
    s.add_argument("--operator", default="script", help="script | script:FILE | zenoh")
    s.add_argument("--station", help="station name on zenoh")
    s.add_argument("--listen", action="append", metavar="EP", help="zenoh endpoint to listen on")
    s.add_argument("--connect", action="append", metavar="EP", help="zenoh endpoint to connect to")
    s.add_argument("--zenoh-config", metavar="FILE", help="json5 zenoh configuration")
    s.add_argument("--report", metavar="DIR", help="write metrics.json, the log and plots here")
    s.set_defaults(run=_cmd_sim)

    st = sub.add_parser(
        "stress",
        help="drive scenarios over zenoh with random and adversarial operators; check promises",
    )
    st.add_argument(
        "--config",
        action="extend",
        nargs="+",
        metavar="FILE",
        help="scenarios (one or more, repeatable; default: configs/bunny_{force,speed,guidance}.yaml)",
    )
    st.add_argument(
        "--operators",
        default="all",
        help="random, adversarial, all (default) or a comma-separated list of operator names",
    )
    st.add_argument("--runs", type=int, default=1, help="runs per scenario and operator")
    st.add_argument("--seconds", type=float, default=30.0, help="station seconds per run")
    st.add_argument("--seed", type=int, default=0, help="base seed of the operators")
    st.add_argument("--report", default="out/stress", help="report folder (default out/stress)")
    st.set_defaults(run=_cmd_stress)

    try:
        from teleop_vf.cli.operator import add_operator_commands
    except ImportError:
        pass
    else:
        add_operator_commands(sub)
    return p


class _Stopped:
    """The signal that stopped the command (0: none)."""

    signum = 0


def _stop_on_signals() -> None:
    """SIGTERM and SIGHUP stop a command as Ctrl-C does: a KeyboardInterrupt in the main thread
    (a run writes its report, the zenoh session is closed, the workers are stopped); the exit
    status is then 128 + the signal's number, so a supervisor can tell them apart. SIGINT gets
    Python's own handler back even when the command was started with it ignored (a background
    job of a non-interactive shell, ``nohup``): a supervisor's SIGINT must stop it all the same."""

    def interrupt(signum: int, _frame) -> None:
        _Stopped.signum = signum
        raise KeyboardInterrupt(signal.Signals(signum).name)

    _Stopped.signum = 0
    if threading.current_thread() is not threading.main_thread():
        return  # (only the main thread may set handlers: a caller's own thread keeps its own)
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``teleop-vf`` console script."""
    _stop_on_signals()
    try:
        args = build_parser().parse_args(argv)
        status = int(args.run(args) or 0)
        return 128 + _Stopped.signum if _Stopped.signum else status
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 128 + (_Stopped.signum or signal.SIGINT)
    except TeleopVFError as e:  # every error of the package: a bad cloud, spec, file, ...
        print(f"error: {first_line(e)}", file=sys.stderr)
        return 2
