"""The teleoperation diagram end to end: station, camera cloud, fixture fields, fixture filter and
a scripted operator, on the three shipped scenarios, and `teleop-vf sim`."""

import dataclasses as dc
import json
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from teleop_vf.experiments.metrics import METRIC_KEYS
from teleop_vf.link.session import free_port

pytestmark = pytest.mark.drake

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SCENARIOS = ("bunny_force.yaml", "bunny_speed.yaml", "bunny_guidance.yaml")


def _teleop():
    from teleop_vf.diagrams import teleop

    return teleop


@pytest.mark.parametrize("name", SCENARIOS)
def test_diagram_builds_from_each_scenario(name):
    teleop = _teleop()
    scenario = teleop.TeleopScenario.load(CONFIGS / name)
    diagram, handles = teleop.build_teleop(scenario, asynchronous=False)
    try:
        for port in ("fixture_status", "force_setpoint", "fixture_field", "tool_position"):
            assert diagram.HasOutputPort(port)
    finally:
        handles.close()


def test_fixture_field_pickles_for_the_worker_process():
    from teleop_vf.field.cloud import PointCloud
    from teleop_vf.field.spec import load_spec
    from teleop_vf.systems.fields import fixture_field_from_cloud

    teleop = _teleop()
    scenario = teleop.TeleopScenario.load(CONFIGS / "bunny_force.yaml")
    spec = scenario.fixture_specs()["force"]
    # A synthetic patch of the back: a gently curved sheet through both regions.
    centres = np.array([r.select.center for r in spec.regions])
    u, v = np.meshgrid(np.linspace(-0.04, 0.04, 40), np.linspace(-0.09, 0.09, 90))
    points = np.column_stack(
        [0.63 + u.ravel(), centres[:, 1].mean() + v.ravel(), 0.17 - 2.0 * u.ravel() ** 2]
    )
    field = fixture_field_from_cloud(PointCloud(points), {"force": spec})
    again = pickle.loads(pickle.dumps(field))
    x = np.array([0.63, centres[0, 1], 0.17])
    assert again.sample(x).force == pytest.approx(field.sample(x).force)
    assert field.sample(x).force == pytest.approx(5.0)
    assert load_spec  # the spec module stays importable without pydrake


def _station_missing(sim: subprocess.Popen) -> str:
    """Why a station process was not seen on the link: its exit and the end of its stderr, or
    that it still runs (an assertion's message)."""
    if sim.poll() is None:
        return "the station process is running but was not seen on the link"
    return f"the station exited with {sim.returncode}: {sim.stderr.read()[-2000:]}"


def _run(name, duration, tmp_path, asynchronous=True):
    teleop = _teleop()
    scenario = teleop.TeleopScenario.load(CONFIGS / name)
    diagram, handles = teleop.build_teleop(scenario, asynchronous=asynchronous)
    metrics = teleop.run(diagram, handles, duration, 0.0, report_dir=tmp_path, progress=print)
    return metrics, np.load(tmp_path / "log.npz")


def test_scripted_force_run_tracks_the_diffused_setpoint(tmp_path):
    metrics, log = _run("bunny_force.yaml", 5.5, tmp_path)
    print(json.dumps(metrics, indent=1))
    assert metrics["contact_fraction"] == 1.0
    # the setpoint went from the soft region's 5 N to the firm region's 20 N ...
    moving = log["time"] > 1.2
    assert log["force_setpoint"][moving].min() < 6.0 and log["force_setpoint"].max() > 19.0
    # ... and the force followed it within 10 % of |F2 − F1|
    assert metrics["force_rms_error_n"] <= 0.1 * 15.0
    assert metrics["force_max_n"] < 30.0
    assert 0.05 < metrics["path_length_m"] < 0.12
    for name in ("force.png", "speed.png", "metrics.json"):
        assert (tmp_path / name).stat().st_size > 0


def _released_deadman(tmp_path, on_hold, duration):
    """bunny_force with the operator still: in contact by 0.9 s, the deadman released from 1.2 s
    to 2.4 s (a retreat: 2 cm at 4 cm/s), then pressed again."""
    teleop = _teleop()
    data = f"""
operator: {{twists: [{{t: 0.0, v: [0.0, 0.0, 0.0]}}]}}
assist: [{{t: 0.0, assist: 0.0}}, {{t: 1.2, assist: 0.0, enable: false}},
         {{t: 2.4, assist: 0.0, enable: true}}]
fixture: {{on_hold: {on_hold}, retreat_distance: 0.02, retreat_speed: 0.04}}
"""
    scenario = teleop.TeleopScenario.load(CONFIGS / "bunny_force.yaml", data=data)
    diagram, handles = teleop.build_teleop(scenario, asynchronous=False)
    teleop.run(diagram, handles, duration, 0.0, report_dir=tmp_path, progress=print)
    log = np.load(tmp_path / "log.npz")
    t = log["time"]
    at = int(np.searchsorted(t, 1.2))
    lift = (log["tool_position"] - log["tool_position"][at]) @ log["surface_normal"][at]
    return t, log, lift


def test_a_released_deadman_holds_in_contact_by_default(tmp_path):
    t, log, lift = _released_deadman(tmp_path, "hold", 2.0)
    held = t > 1.25
    assert log["hold"][held].all() and log["in_contact"][t > 0.9].all()
    assert np.abs(log["normal_force"][held] - 5.0).max() < 0.5
    assert np.abs(lift[held]).max() < 5e-4


def test_a_released_deadman_retreats_when_the_scenario_says_so(tmp_path):
    t, log, lift = _released_deadman(tmp_path, "retreat", 3.6)
    assert log["in_contact"][(t > 0.9) & (t < 1.2)].all()
    held = (t > 1.25) & (t < 2.4)
    assert log["hold"][held].all() and (log["force_setpoint"][held] < 0).all()
    # Lifted off along the normal by the retreat distance (less the tip's compression), in
    # 0.5 s, and no further; no contact and no force once off.
    off = (t > 1.8) & (t < 2.4)
    assert not log["in_contact"][off].any() and not log["normal_force"][off].any()
    assert 0.018 < lift[off].min() and lift[held].max() < 0.021
    # Pressed again: it approaches and regains contact at the setpoint.
    assert log["in_contact"][t > 3.3].all()
    assert abs(log["normal_force"][-1] - 5.0) < 0.2


def test_guidance_run_never_enters_the_obstacle(tmp_path):
    metrics, _ = _run("bunny_guidance.yaml", 6.5, tmp_path)
    print(json.dumps(metrics, indent=1))
    assert metrics["obstacle_entries"] == 0
    assert metrics["contact_fraction"] == 1.0
    assert metrics["path_length_m"] > 0.05


def test_sim_command_writes_the_metrics(tmp_path):
    out = tmp_path / "report"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_vf",
            "sim",
            "--config",
            str(CONFIGS / "bunny_force.yaml"),
            "--duration",
            "2",
            "--no-meshcat",
            "--report",
            str(out),
            "--realtime",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(metrics)
    assert metrics["sim_time_s"] == pytest.approx(2.0)


def test_bench_sim_prints_a_table_of_real_time_and_stages(tmp_path):
    out = tmp_path / "bench.md"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_vf",
            "bench-sim",
            "--config",
            str(CONFIGS / "bunny_force.yaml"),
            "--duration",
            "1.5",
            "--no-meshcat",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stderr
    table = out.read_text()
    assert table == done.stdout
    row = next(line for line in table.splitlines() if line.startswith("| bunny_force.yaml"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    header = next(line for line in table.splitlines() if line.startswith("| scenario"))
    names = [c.strip() for c in header.strip("|").split("|")]
    from teleop_vf.diagrams.sim_bench import NATIVE_STAGES, STAGES

    assert len(cells) == len(names) == 10 + len(STAGES)
    assert names[-2:] == ["plant alone", "Python / plant alone"]
    ms, *stages, drake, alone = (float(c) for c in cells[6:-1])
    assert ms > 0 and all(s >= 0 for s in stages) and alone > 0
    assert sum(stages) + drake == pytest.approx(ms, abs=len(stages) + 1)  # rounded cells
    # The share is the Python stages' (all but the plant's ports and the render) over the plant.
    python = sum(s for name, s in zip(names[7:], stages) if name not in NATIVE_STAGES)
    share = float(cells[-1].rstrip(" %"))
    assert share == pytest.approx(100 * python / alone, abs=1 + 100 * len(stages) / alone)
    assert "The plant alone" in table and "per simulated ms" in table
    for argv in (["--duration", "0.2"], ["--set", "no_such_setting: 1"]):
        bad = subprocess.run(
            [sys.executable, "-m", "teleop_vf", "bench-sim", *argv],
            capture_output=True,
            text=True,
        )
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


@pytest.mark.parametrize(
    "text",
    [
        "fixture_fields: {force: {spec: missing.yaml}}\n",
        "fixture: {max_speed: fast}\n",
        "fixture_fields: {pressure: {spec: field_force_back.yaml}}\n",
        # A retreat from a protective stop is not built: refused, not ignored.
        f"fixture_fields: {{force: {{spec: {CONFIGS / 'field_force_back.yaml'}}}}}\n"
        "safety: {on_stop: retreat}\n",
        # A stroke needs a direction field; the fixture's constants are checked at load.
        f"fixture_fields: {{direction: {{spec: {CONFIGS / 'field_force_back.yaml'}}}}}\n",
        f"fixture_fields: {{direction: {{spec: {CONFIGS / 'field_direction_back.yaml'}}}}}\n"
        "fixture: {stroke_damping: 2.0}\n",
    ],
)
def test_sim_command_rejects_a_bad_config_with_one_line(tmp_path, text):
    config = tmp_path / "bad.yaml"
    config.write_text(text)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_vf",
            "sim",
            "--config",
            str(config),
            "--duration",
            "1",
            "--no-meshcat",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), done.stderr


def test_sim_driven_over_zenoh(tmp_path):
    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.session import SessionOptions, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "report"
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleop_vf",
            "sim",
            "--config",
            str(CONFIGS / "bunny_force.yaml"),
            "--operator",
            "zenoh",
            "--listen",
            endpoint,
            "--duration",
            "4",
            "--no-meshcat",
            "--report",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    stamps = set()
    field = None
    try:
        with (
            open_session(SessionOptions(connect=(endpoint,), lease_ms=1000)) as session,
            OperatorLink(session, operator="tester") as link,
        ):
            assert link.wait_for_station(60.0), _station_missing(sim)
            deadline = time.monotonic() + 60.0
            while sim.poll() is None and time.monotonic() < deadline:
                state = link.latest_state()
                if state is not None:
                    stamps.add(state["t"])
                    assert state["retreat"] is False  # the scenario holds in contact
                    if field is None:  # the field queryable, at the tool's own position
                        field = link.query_field(state["tool_position"], timeout=10.0)
                    moving = state["t"] > 1.2
                    link.send([0.0, -0.025 if moving else 0.0, 0.0], enable=True, assist=0.0)
                time.sleep(0.01)
        _, stderr = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert sim.returncode == 0, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    print(json.dumps(metrics, indent=1))
    assert metrics["path_length_m"] > 0.02  # the operator moved the tool
    # an interpolation of the regions' 5 N and 20 N (to rounding)
    assert field is not None and 5.0 - 1e-9 <= field["force_setpoint"] <= 20.0 + 1e-9, field
    assert len(field["point"]) == 3 and abs(np.linalg.norm(field["normal"]) - 1.0) < 1e-9
    assert metrics["contact_fraction"] > 0.9
    # state at 50 Hz of simulated time (the reader sees most of them)
    t = np.sort(np.array(list(stamps)))
    assert len(t) > 100 and np.median(np.diff(t)) == pytest.approx(0.02, abs=1e-6)


def test_meshcat_shows_the_field_cloud_path_and_force(tmp_path):
    from pydrake.geometry import Meshcat, MeshcatParams

    from teleop_vf.systems.visualization import MeshcatFixtureControls

    teleop = _teleop()
    meshcat = Meshcat(MeshcatParams(port=0))
    # The force field asks for 5 N here; the force-regulation slider off: the default 8 N.
    scenario = teleop.TeleopScenario.load(
        CONFIGS / "bunny_force.yaml", data="fixture: {default_force: 8.0}"
    )
    diagram, handles = teleop.build_teleop(scenario, meshcat=meshcat, asynchronous=False)
    assert set(MeshcatFixtureControls.SWITCHES.values()) < set(meshcat.GetSliderNames())
    meshcat.SetSliderValue(MeshcatFixtureControls.SWITCHES["force_regulation"], 0.0)
    metrics = teleop.run(diagram, handles, 2.0, 0.0, report_dir=tmp_path, meshcat=meshcat)
    assert metrics["contact_fraction"] == 1.0 or np.isnan(metrics["contact_fraction"])
    for path in ("/fixture/cloud", "/fixture/force", "/drake/visualizer"):
        assert meshcat.HasPath(path), path
    assert "<html" in (tmp_path / "meshcat.html").read_text()[:2000].lower()
    log = np.load(tmp_path / "log.npz")
    assert np.all(log["force_setpoint"] == 8.0)
    assert abs(log["normal_force"][-1] - 8.0) < 0.5


def test_sim_plays_an_operator_script_and_rejects_a_bad_one(tmp_path):
    script = tmp_path / "push.yaml"
    script.write_text("steps:\n  - {duration: 1.0}\n  - {duration: 0.5, linear: [0, -0.02, 0]}\n")
    base = [sys.executable, "-m", "teleop_vf", "sim", "--config", str(CONFIGS / "bunny_force.yaml")]
    base += ["--no-meshcat", "--realtime", "0", "--report", str(tmp_path / "r")]
    done = subprocess.run([*base, "--operator", f"script:{script}"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["sim_time_s"] == pytest.approx(2.0)  # the script's 1.5 s and 0.5 s of hold
    bad = subprocess.run(
        [*base, "--operator", f"script:{tmp_path / 'none.yaml'}"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_scenario_fixture_params_mirror_the_fixture_config():
    """FixtureParams is FixtureConfig's YAML-loadable twin (yaml_load_typed needs a mutable
    dataclass; FixtureConfig is frozen and validated): same fields and defaults, no drift."""
    import dataclasses as dc

    from teleop_vf.control.fixture import FixtureConfig
    from teleop_vf.diagrams.teleop import FixtureParams

    config = {f.name: f.default for f in dc.fields(FixtureConfig) if f.name != "control_period"}
    # The crease guard's fields and the scan's edge band are the field computation's, not the
    # control law's.
    params = {
        f.name: f.default
        for f in dc.fields(FixtureParams)
        if f.name[:7] != "crease_" and f.name != "scan_edge_band"
    }
    assert params == config
    assert FixtureParams().config(0.002) == FixtureConfig(control_period=0.002)


def test_the_scenarios_safety_block_mirrors_the_safety_config():
    """SafetyParams (the scenario's safety: block) is SafetyConfig's YAML-loadable twin."""
    from teleop_vf.control.safety import SafetyConfig

    teleop = _teleop()
    params = {f.name: f.default for f in dc.fields(teleop.SafetyParams) if f.name != "enabled"}
    assert params == {f.name: f.default for f in dc.fields(SafetyConfig)}
    assert teleop.SafetyParams().config() == SafetyConfig()


def test_the_scenarios_fixture_constants_are_the_laws_with_its_defaults():
    """FixtureParams (what a scenario's YAML sets) covers every constant of the law's
    FixtureConfig but its period, with the same defaults: one source of defaults."""
    from teleop_vf.control.fixture import FixtureConfig

    teleop = _teleop()
    params = {f.name: f.default for f in dc.fields(teleop.FixtureParams)}
    law = {f.name: f.default for f in dc.fields(FixtureConfig) if f.name != "control_period"}
    assert {k: params[k] for k in law} == law
    assert teleop.FixtureParams().config(0.004) == FixtureConfig(control_period=0.004)


def test_at_a_slow_real_time_factor_the_watchdog_still_acts_on_wall_clock_time(tmp_path):
    """At 0.25× real time a silent operator is held within the 0.2 s watchdog of wall-clock
    time (on simulated time it would take 0.8 s), a released deadman within a poll, and the
    station reports the factor it runs at on ``diag``."""
    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.session import SessionOptions, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    command = [sys.executable, "-m", "teleop_vf", "sim", "--config"]
    command += [str(CONFIGS / "bunny_force.yaml"), "--operator", "zenoh", "--listen", endpoint]
    command += ["--duration", "4", "--realtime", "0.25", "--no-meshcat"]
    sim = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timeline: list[tuple[float, str | None]] = []  # (wall clock, hold reason) of each new state
    factors = []
    try:
        with (
            open_session(SessionOptions(connect=(endpoint,), lease_ms=1000)) as session,
            OperatorLink(session, operator="tester") as link,
        ):
            assert link.wait_for_station(60.0), _station_missing(sim)
            seen = None

            def watch(seconds: float, send: bool | None) -> None:
                nonlocal seen
                end = time.monotonic() + seconds
                while time.monotonic() < end and sim.poll() is None:
                    if send is not None:
                        link.send([0.0, 0.0, 0.0], enable=send)
                    state = link.latest_state()
                    if state is not None and state["t"] != seen:
                        seen = state["t"]
                        timeline.append((time.monotonic(), state["hold_reason"]))
                    diag = link.latest_diag()
                    if diag is not None and diag.get("realtime_factor") is not None:
                        factors.append(diag["realtime_factor"])
                    time.sleep(0.01)

            deadline = time.monotonic() + 60.0  # the first state: the loop runs
            while link.latest_state() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            watch(3.0, True)  # in charge, commanding
            silent_from = time.monotonic()
            watch(1.5, None)  # silence: the watchdog holds
            watch(1.0, True)
            released_at = time.monotonic()
            watch(1.0, False)  # the deadman released
            deadline = time.monotonic() + 20.0  # diag comes once per simulated second
            while not factors and time.monotonic() < deadline:
                watch(0.5, False)
        sim.send_signal(signal.SIGINT)  # as Ctrl-C: the station stops cleanly
        sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()

    def first(reason: str, after: float) -> float:
        return next(w for w, r in timeline if w > after and r == reason) - after

    assert factors and 0.05 < np.median(factors) <= 0.27
    # The 0.2 s watchdog in wall-clock time, and three 20 ms state periods of simulated time at
    # the factor the station achieved (a loaded machine runs below the 0.25 asked for); on
    # simulated time the watchdog alone would take 0.2 s / factor, 0.8 s or more.
    bound = 0.2 + 3 * 0.02 / float(np.median(factors))
    assert first("timeout", silent_from) < bound
    assert first("deadman", released_at) < bound


def test_the_real_time_watch_warns_once_per_slow_spell():
    watch = _teleop().RealTimeWatch(1.0, patience=3)
    watch.lap(0.0, 0.0)
    warnings = []
    for k in range(1, 12):  # 0.5× for 5 s, 1× for 2 s, then 0.5× again
        slow = k <= 5 or k >= 8
        wall = watch._last[1] + (2.0 if slow else 1.0)
        factor = watch.lap(float(k), wall)
        assert factor == pytest.approx(0.5 if slow else 1.0)
        warnings.append(watch.warn())
    assert [k + 1 for k, w in enumerate(warnings) if w] == [3, 10]
    assert not any(_teleop().RealTimeWatch(0.0).warn() for _ in range(3))  # no target


# ---------------------------------------------------------------------------------------------
# Clean shutdown, with real processes


def _descendants(pid: int) -> set[int]:
    """The live (not zombie) processes below ``pid``, from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":  # a zombie has exited; it only waits to be reaped
            alive.add(pid)
    return alive


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _running_station(tmp_path, sigint_ignored: bool = False):
    """A `teleop-vf sim --operator zenoh` run well into its simulation (its field worker
    started), and its descendant processes. ``sigint_ignored``: started as a background job of
    a non-interactive shell is, with SIGINT ignored."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    command = [sys.executable, "-m", "teleop_vf", "sim", "--config"]
    command += [str(CONFIGS / "bunny_force.yaml"), "--operator", "zenoh", "--listen", endpoint]
    command += ["--duration", "60", "--no-meshcat", "--report", str(tmp_path / "report")]
    sim = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_ignore_sigint if sigint_ignored else None,
    )
    lines = []
    for line in sim.stderr:
        lines.append(line)
        if line.startswith("t =   1.0 s"):
            break
    else:
        raise AssertionError("".join(lines))
    children = _descendants(sim.pid)
    assert children, "the station started no worker"
    return sim, children


def test_an_interrupt_between_two_advances_still_writes_the_report(tmp_path):
    """A signal is a KeyboardInterrupt wherever it lands: here in the first progress line after
    an advance, outside the simulator. The run ends there with its report written."""
    teleop = _teleop()
    scenario = teleop.TeleopScenario.load(CONFIGS / "bunny_force.yaml")
    diagram, handles = teleop.build_teleop(scenario, asynchronous=False)

    def progress(line: str) -> None:
        if line.startswith("t = "):
            raise KeyboardInterrupt

    try:
        metrics = teleop.run(diagram, handles, 3.0, 0.0, report_dir=tmp_path, progress=progress)
    except KeyboardInterrupt:
        pytest.fail("the interrupt escaped the run, which wrote no report")
    assert metrics["interrupted"] is True
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["interrupted"] is True and written["sim_time_s"] == pytest.approx(1.0, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signum", "sigint_ignored", "status"),
    [
        (signal.SIGTERM, False, 128 + signal.SIGTERM),
        (signal.SIGHUP, False, 128 + signal.SIGHUP),
        # Started in the background of a script (SIGINT ignored, as a non-interactive shell's
        # ``&`` leaves it), a station still stops on SIGINT as Ctrl-C and the stress harness
        # stop it: its summary written, exit 0.
        (signal.SIGINT, True, 0),
    ],
)
def test_signals_stop_a_station_as_ctrl_c_does(tmp_path, signum, sigint_ignored, status):
    """The report is written, the zenoh session closed and every worker gone; the exit status
    is 128 + the signal's number for SIGTERM and SIGHUP."""
    sim, children = _running_station(tmp_path, sigint_ignored=sigint_ignored)
    try:
        sim.send_signal(signum)
        _, stderr = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert sim.returncode == status, stderr
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["interrupted"] is True
    deadline = time.monotonic() + 10.0
    while _alive(children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(children)


@pytest.mark.slow
def test_a_station_killed_outright_leaves_no_orphan(tmp_path):
    """SIGKILL skips every clean-up: the field worker sees its parent gone and exits, and the
    resource tracker follows it."""
    sim, children = _running_station(tmp_path)
    sim.kill()
    sim.wait(timeout=60)  # (not communicate: an orphan would hold the pipes open)
    sim.stdout.close()
    sim.stderr.close()
    deadline = time.monotonic() + 10.0
    while _alive(children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(children)


@pytest.mark.slow
def test_a_protective_stop_shows_on_state_and_diag(tmp_path):
    """A station whose monitor allows 3 N stops as soon as the tool presses its 5 N: over the
    real link, state holds with hold_reason over_force and protective_stop, diag counts the
    stop, and the stop stays while the enable stays on (the re-arm needs an off-on cycle)."""
    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.session import SessionOptions, open_session

    text = (CONFIGS / "bunny_force.yaml").read_text()
    text = text.replace("spec: field_force_back.yaml", f"spec: {CONFIGS / 'field_force_back.yaml'}")
    text = text.replace("  max_force: 33.0", "  max_force: 3.0")
    assert "max_force: 3.0" in text
    config = tmp_path / "strict.yaml"
    config.write_text(text)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    command = [sys.executable, "-m", "teleop_vf", "sim", "--config", str(config)]
    command += ["--operator", "zenoh", "--listen", endpoint, "--duration", "60", "--no-meshcat"]
    sim = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stopped, diag = [], None
    try:
        with (
            open_session(SessionOptions(connect=(endpoint,), lease_ms=1000)) as session,
            OperatorLink(session, operator="tester") as link,
        ):
            assert link.wait_for_station(120.0), _station_missing(sim)
            deadline = time.monotonic() + 240.0
            while time.monotonic() < deadline and sim.poll() is None:
                link.send([0.0, 0.0, 0.0], enable=True, assist=0.0)
                state = link.latest_state()
                if state is not None and state["protective_stop"]:
                    stopped.append((state["t"], state["hold"], state["hold_reason"]))
                d = link.latest_diag()
                if stopped and d is not None and d["t"] > stopped[0][0] + 1.0:
                    diag = d
                    break
                time.sleep(0.02)
        sim.send_signal(signal.SIGINT)
        sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert stopped, "no protective stop was reported"
    assert all(hold and reason == "over_force" for _, hold, reason in stopped)
    assert stopped[-1][0] - stopped[0][0] >= 0.9  # latched with the enable held on
    # One stop per enable cycle: on a loaded machine a send may come later than the watchdog's
    # 0.2 s, which counts as the enable off, and the tool's next press stops it again.
    assert diag is not None and set(diag["protective_stops"]) == {"over_force"}
    assert diag["protective_stops"]["over_force"] >= 1
    assert set(diag["fixture_steps"]) == {"in_obstacle", "steered_by_waiting_field"}
