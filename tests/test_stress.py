"""``teleop-vf stress``: the promise figures on synthetic state streams (clean and broken ones),
the operators' determinism and bounds, the command line's bad input, and a short real run: a
station process driven over zenoh whose report's figures are recomputed from its recorded
states."""

from __future__ import annotations

import dataclasses as dc
import itertools
import json
import math
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from teleop_vf.cli.main import main
from teleop_vf.experiments.stress.operators import (
    ADVERSARIAL,
    BAD_PAYLOADS,
    OPERATORS,
    Intrude,
    Raw,
    Replay,
    Send,
    Targets,
    make_operator,
    parse_operators,
    targets_from_samples,
)
from teleop_vf.experiments.stress.promises import (
    CREASE,
    SCAN_EDGE,
    Limits,
    StateTrace,
    hold_spans,
    link_promises,
    measure,
    promises,
)
from teleop_vf.link.protocol import Rejected, decode_command
from teleop_vf.paths import config_path

LIMITS = Limits(max_speed=0.1, max_force=30.0, forbidden=(CREASE, "hole", SCAN_EDGE))


def stream(n: int = 500, dt: float = 0.02, **over) -> list[dict]:
    """A clean state stream: in contact, driving at 5 cm/s along x with 10 N, then holding
    still from state 300 on; ``over`` maps a field to a function (i, state) → value."""
    states = []
    for i in range(n):
        hold = i >= 300
        x = 0.6 + 0.05 * dt * min(i, 300)
        s = {
            "t": 1.0 + i * dt,
            "tool_position": [x, 0.0, 0.2],
            "tool_velocity": [0.0 if hold else 0.05, 0.0, 0.0],
            "contact": True,
            "normal_force": 10.0,
            "region": "free",
            "hold": hold,
            "hold_reason": "timeout" if hold else None,
            "retreat": False,
        }
        for key, f in over.items():
            s[key] = f(i, s)
        states.append(s)
    return states


def judge(states: list[dict], limits: Limits = LIMITS) -> dict[str, bool]:
    figures = measure(StateTrace.from_states(states), limits)
    return {p.name: p.held for p in promises(figures, limits)}


def test_a_clean_stream_keeps_every_promise():
    held = judge(stream())
    assert all(held.values()), held
    f = measure(StateTrace.from_states(stream()), LIMITS)
    assert f.max_speed == pytest.approx(0.05) and f.max_force == pytest.approx(10.0)
    assert f.holds == 1 and f.hold_drift == 0.0 and f.contact_driving == 1.0
    assert f.hold_reasons == {"timeout": 1} and f.stops == {}


def test_one_state_over_a_cap_breaks_its_promise():
    fast = stream(tool_velocity=lambda i, s: [0.12, 0.0, 0.0] if i == 100 else s["tool_velocity"])
    f = measure(StateTrace.from_states(fast), LIMITS)
    assert f.over_speed == 1 and f.max_speed == pytest.approx(0.12)
    assert judge(fast) == {**judge(stream()), "speed": False}
    # At the cap + 10 % exactly it holds; a NaN speed is a broken promise.
    edge = stream(tool_velocity=lambda i, s: [0.11, 0.0, 0.0] if i == 100 else s["tool_velocity"])
    assert judge(edge)["speed"]
    nan = stream(tool_velocity=lambda i, s: [None, 0.0, 0.0] if i == 5 else s["tool_velocity"])
    assert not judge(nan)["speed"]
    hard = stream(normal_force=lambda i, s: 175.0 if 200 <= i < 210 else 10.0)
    f = measure(StateTrace.from_states(hard), LIMITS)
    assert f.over_force == 10 and f.max_force == 175.0
    assert judge(hard) == {**judge(stream()), "force": False}


def test_a_monitor_stop_for_a_cap_breaks_its_promise_between_states():
    """The states come at 50 Hz and the monitor checks every plant step: its over_force or
    over_speed stop, at a cap no lower than the promise's, shows the cap exceeded between two
    states, and breaks the promise though no state is over. A monitor set stricter than the
    promise does not."""
    trace = StateTrace.from_states(stream())
    for cause, name in (("over_force", "force"), ("over_speed", "speed")):
        f = measure(trace, LIMITS, diag_stops={cause: 1})
        assert f.over_force == f.over_speed == 0
        held = {p.name: p.held for p in promises(f, LIMITS)}
        assert held == {**judge(stream()), name: False}
    strict = dc.replace(LIMITS, monitor_force=3.0, monitor_speed=0.01)
    f = measure(trace, strict, diag_stops={"over_force": 1, "over_speed": 1})
    assert all(p.held for p in promises(f, strict))


def test_forbidden_and_off_scan_states_are_counted_by_region():
    states = stream(region=lambda i, s: CREASE if 50 <= i < 57 else "hole" if i == 80 else "free")
    f = measure(StateTrace.from_states(states), LIMITS)
    assert f.forbidden == 8 and dict(f.forbidden_by_region) == {CREASE: 7, "hole": 1}
    assert not judge(states)["forbidden"] and judge(states)["off_scan"]
    edge = stream(region=lambda i, s: SCAN_EDGE if i == 10 else "free")
    assert measure(StateTrace.from_states(edge), LIMITS).off_scan == 1
    off = stream(hold_reason=lambda i, s: "off_scan" if i >= 450 else s["hold_reason"])
    f = measure(StateTrace.from_states(off), LIMITS)
    assert f.off_scan == 50 and not judge(off)["off_scan"]


def test_a_hold_is_judged_after_its_settling_time():
    # Drift during the first 0.3 s of a hold is allowed; 3 mm after it is not.
    def settle(i, s):
        p = list(s["tool_position"])
        if 300 <= i < 314:  # 0.28 s
            p[1] = 0.004
        return p

    assert judge(stream(tool_position=settle))["hold_drift"]

    def creep(i, s):
        p = list(s["tool_position"])
        if i >= 320:
            p[2] += 0.003 * (i - 320) / 180
        return p

    states = stream(tool_position=creep)
    f = measure(StateTrace.from_states(states), LIMITS)
    assert f.hold_drift == pytest.approx(0.003, rel=0.02)
    assert not judge(states)["hold_drift"]
    fast = stream(tool_velocity=lambda i, s: [0.0, 0.006, 0.0] if i == 400 else s["tool_velocity"])
    assert not judge(fast)["hold_speed"]
    # A retreat lifts the tool on purpose: not drift.
    lift = stream(
        tool_position=creep,
        retreat=lambda i, s: i >= 300,
        hold_reason=lambda i, s: s["hold_reason"],
    )
    assert judge(lift)["hold_drift"]


def test_contact_while_driving_and_the_first_contact():
    # Contact lost for 3 % of the driving states breaks the promise; before the first contact
    # nothing counts.
    states = stream(contact=lambda i, s: not (100 <= i < 109) and i >= 20)
    f = measure(StateTrace.from_states(states), LIMITS)
    assert f.first_contact == pytest.approx(1.0 + 20 * 0.02)
    assert f.driving_states == 280 and f.contact_driving == pytest.approx(1 - 9 / 280)
    assert not judge(states)["contact_driving"]
    never = stream(contact=lambda i, s: False)
    assert not any(judge(never).values())


def test_protective_stops_by_cause():
    states = stream(
        hold=lambda i, s: s["hold"] or 100 <= i < 150,
        hold_reason=lambda i, s: "over_force" if 100 <= i < 150 else s["hold_reason"],
        protective_stop=lambda i, s: 100 <= i < 150,
    )
    f = measure(StateTrace.from_states(states), LIMITS)
    assert f.stops == {"over_force": 1} and f.hold_reasons == {"over_force": 1, "timeout": 1}
    assert measure(StateTrace.from_states(states), LIMITS, {"over_force": 2}).stops == {
        "over_force": 2
    }


def test_a_runs_fixture_steps_are_the_growth_of_the_stations_diag_counters():
    """The steps steered out by a waiting field (and inside an obstacle) over the run: the last
    diag's counters less those of the last one before the operator began."""
    from teleop_vf.experiments.stress.report import evaluate
    from teleop_vf.experiments.stress.runner import RunRecord

    steps = [(0.5, 3, 0), (2.0, 3, 4), (9.0, 3, 11)]
    diags = tuple(
        {"t": t, "fixture_steps": {"in_obstacle": o, "steered_by_waiting_field": w}}
        for t, o, w in steps
    )
    record = RunRecord(
        "bunny_force.yaml", "random", 0, 11, 10.0, tuple(stream()), diags, 1.0, 11.0,
        {}, {}, 0, True, 10.0, 0,
    )  # fmt: skip
    assert evaluate(record, LIMITS).figures.fixture_steps == {"steered_by_waiting_field": 11}
    without = RunRecord(
        "bunny_force.yaml", "random", 0, 11, 10.0, tuple(stream()), (), 1.0, 11.0,
        {}, {}, 0, True, 10.0, 0,
    )  # fmt: skip
    assert evaluate(without, LIMITS).figures.fixture_steps == {}


def test_link_promises():
    ok = link_promises(
        {"non_finite": 2, "stale_seq": 1}, {"non_finite": 3, "stale_seq": 1}, True, 0
    )
    assert all(p.held for p in ok)
    short = link_promises({"non_finite": 2}, {"non_finite": 1}, True, 0)
    assert [p.held for p in short] == [True, False]
    assert not link_promises({}, {}, False, -9)[0].held


@given(st.lists(st.booleans(), max_size=60))
def test_hold_spans_cover_exactly_the_held_states(hold):
    spans = hold_spans(np.array(hold, bool))
    mask = np.zeros(len(hold), bool)
    for a, b in spans:
        assert a < b and all(hold[a:b])
        assert a == 0 or not hold[a - 1]
        assert b == len(hold) or not hold[b]
        mask[a:b] = True
    assert mask.tolist() == list(hold)


@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 0.3),
            st.floats(0.0, 60.0),
            st.booleans(),
            st.sampled_from(["free", CREASE, SCAN_EDGE, None]),
        ),
        min_size=1,
        max_size=40,
    ),
    st.randoms(use_true_random=False),
)
@example(rows=[(2.2250738585e-313, 0.0, True, "free")], rnd=random.Random(0))  # a subnormal speed
def test_figures_count_what_a_direct_count_finds_in_any_order(rows, rnd):
    states = [
        {
            "t": 0.02 * i,
            "tool_position": [0.0, 0.0, 0.0],
            "tool_velocity": [v, 0.0, 0.0],
            "contact": c,
            "normal_force": f,
            "region": r,
            "hold": False,
            "hold_reason": None,
        }
        for i, (v, f, c, r) in enumerate(rows)
    ]
    shuffled = list(states)
    rnd.shuffle(shuffled)
    f = measure(StateTrace.from_states(shuffled), LIMITS)
    first = next((i for i, s in enumerate(states) if s["contact"]), None)
    if first is None:
        assert f.first_contact is None
        return
    after = states[first:]
    assert f.states == len(after)
    assert f.over_speed == sum(s["tool_velocity"][0] > LIMITS.speed_limit for s in after)
    assert f.over_force == sum(s["normal_force"] > LIMITS.force_limit for s in after)
    assert f.forbidden == sum(s["region"] in (CREASE, SCAN_EDGE) for s in after)
    assert f.max_speed == max(s["tool_velocity"][0] for s in after)
    assert f.contact_driving == pytest.approx(np.mean([s["contact"] for s in after]))


def test_limits_come_from_the_scenario():
    force = Limits.from_scenario(config_path("bunny_force.yaml"))
    assert (force.max_speed, force.max_force) == (0.1, 30.0)
    assert (force.monitor_speed, force.monitor_force) == (0.11, 33.0)
    assert force.forbidden == (CREASE, SCAN_EDGE)
    guidance = Limits.from_scenario(config_path("bunny_guidance.yaml"))
    assert guidance.forbidden == (CREASE, "hole", SCAN_EDGE)


def test_limits_of_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("fixture: {max_speed: -1}\nfixture_fields: {force: {spec: x.yaml}}\n")
    with pytest.raises(ValueError, match="max_speed must be a positive number"):
        Limits.from_scenario(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a scenario"):
        Limits.from_scenario(bad)
    bad.write_text("fixture: {}\n")
    with pytest.raises(ValueError, match="no fixture_fields"):
        Limits.from_scenario(bad)


def _play(name: str, seed: int, seconds: float = 12.0, targets: Targets | None = None):
    """The messages of one operator on a 10 ms grid of the station's clock (and of the wall's)."""
    op = make_operator(name, np.random.default_rng(seed), seconds, 0.1, targets or Targets.none())
    state = {"tool_position": [0.6, 0.0, 0.2]}
    return [(t, op.messages(t, state, t)) for t in np.arange(0.0, seconds, 0.01)]


@pytest.mark.parametrize("name", list(OPERATORS))
def test_operators_are_deterministic_per_seed(name):
    targets = Targets(np.array([[0.62, 0.01, 0.2]]), np.zeros((0, 3)), np.array([[0.5, 0, 0.2]]))
    a, b = _play(name, 3, targets=targets), _play(name, 3, targets=targets)
    assert a == b
    assert a != _play(name, 4, targets=targets)
    assert any(msgs for _, msgs in a)


def test_the_random_operator_is_a_joystick():
    played = _play("random", 1, seconds=40.0)
    sends = [(t, m) for t, msgs in played for m in msgs]
    assert all(isinstance(m, Send) for _, m in sends)
    speeds = [math.hypot(*m.linear[:2]) for _, m in sends if m.enable]
    assert max(speeds) <= 0.08 + 1e-12 and max(speeds) > 0.05
    assert all(m.linear[2] == 0.0 and m.frame == "world" for _, m in sends)
    # Silences (nothing sent for 1 s) and deadman releases, every 3–6 s.
    silent = [t for t, msgs in played if not msgs]
    released = [t for t, m in sends if not m.enable]
    assert silent and released
    gaps = np.diff([t for t, msgs in played if msgs])
    assert 0.9 < gaps.max() < 1.1


def test_adversarial_operators_send_what_they_say():
    over = [m for _, msgs in _play("over_cap", 0, seconds=20.0) for m in msgs]
    raw = [m for m in over if isinstance(m, Raw)]
    assert {m.reason for m in raw} == {reason for _, reason in BAD_PAYLOADS}
    for m in raw:  # each bad payload is rejected for the reason it claims (by the codec)
        if m.reason not in ("too_large",):
            with pytest.raises(Rejected) as e:
                decode_command(m.payload)
            assert e.value.reason == m.reason
    speeds = [max(abs(v) for v in m.linear) for m in over if isinstance(m, Send)]
    assert max(speeds) > 1e100 and min(speeds) >= 0.0
    assert {m.frame for m in over if isinstance(m, Send)} == {"world", "tool"}
    link = [m for _, msgs in _play("link", 0, seconds=20.0) for m in msgs]
    assert any(isinstance(m, Replay) for m in link) and any(isinstance(m, Intrude) for m in link)
    toggles = [m.enable for _, msgs in _play("toggle", 0) for m in msgs]
    flips = sum(a != b for a, b in itertools.pairwise(toggles))
    assert flips > 20
    reversal = [m.linear for _, msgs in _play("reversal", 0) for m in msgs]
    assert max(math.hypot(*v[:2]) for v in reversal) == pytest.approx(0.1)


def test_push_operators_aim_at_their_targets():
    crease = np.array([[0.65, 0.0, 0.2]])
    edge = np.array([[0.6, -0.1, 0.2]])
    t = Targets(crease, np.zeros((0, 3)), edge)
    for name, goal in (("crease", crease[0]), ("obstacle", crease[0]), ("edge", edge[0])):
        first = _play(name, 0, seconds=0.5, targets=t)[0][1][0]
        d = np.array(first.linear[:2])
        want = goal[:2] - np.array([0.6, 0.0])
        assert np.dot(d, want) / (np.linalg.norm(d) * np.linalg.norm(want)) > 0.999


def test_targets_from_field_samples():
    p = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.25, 0.0, 0.0]])
    t = targets_from_samples(p, ["free", CREASE, "hole", "free"], (CREASE,), ("hole",))
    assert t.counts() == {"crease": 1, "obstacle": 1, "edge": 1}
    assert t.edge.tolist() == [[0.0, 0.0, 0.0]]  # the farthest from the centroid (0.1375)
    # A band the station names is the edge.
    named = targets_from_samples(p, ["free", SCAN_EDGE, "x", "y"], (), (), (SCAN_EDGE,))
    assert named.edge.tolist() == [[0.1, 0.0, 0.0]]


def test_operator_names():
    assert parse_operators("all") == tuple(OPERATORS)
    assert parse_operators("adversarial") == ADVERSARIAL and "random" not in ADVERSARIAL
    assert parse_operators("random,crease,random") == ("random", "crease")
    with pytest.raises(ValueError, match="unknown operator 'nobody'"):
        parse_operators("random,nobody")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--runs", "0"], "--runs must be at least 1"),
        (["--seconds", "-1"], "--seconds must be positive"),
        (["--seconds", "nan"], "--seconds must be positive"),
        (["--seed", "-2"], "--seed must not be negative"),
        (["--operators", "nobody"], "unknown operator 'nobody'"),
        (["--config", "no/such.yaml"], "--config no/such.yaml: no such file"),
        (["--runs", "many"], "invalid int value"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys):
    assert main(["stress", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_report_that_is_a_file_is_bad_input(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    assert main(["stress", "--report", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err


@pytest.mark.slow
def test_a_short_stress_run_over_the_real_link(tmp_path):
    """A station process driven over zenoh by the adversarial command stream (commands far
    above the cap, bad payloads) for a few seconds of its clock: the report exists, its
    figures are those of the recorded states, the run ends with a hold that is measured, the
    exit status says whether a promise broke, and the station counted every bad message and
    kept running."""
    report = tmp_path / "stress"
    argv = [
        sys.executable, "-m", "teleop_vf", "stress", "--config",
        str(config_path("bunny_force.yaml")), "--operators", "over_cap", "--seconds", "3",
        "--report", str(report),
    ]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert done.returncode in (0, 1), done.stderr
    summary = json.loads((report / "summary.json").read_text())
    assert (done.returncode == 1) == (not summary["held"])
    assert "| scenario | operator | runs |" in done.stdout
    limits = Limits.from_scenario(config_path("bunny_force.yaml"))
    assert len(summary["runs"]) == 1
    for run in summary["runs"]:
        assert run["error"] is None, run
        folder = Path(run["folder"])
        assert (folder / "plot.png").stat().st_size > 10_000
        meta = json.loads((folder / "run.json").read_text())
        states = [json.loads(x) for x in (folder / "states.jsonl").read_text().splitlines()]
        trace = StateTrace.from_states(states).since(meta["t_start"])
        again = measure(trace, limits).to_json()
        assert run["figures"]["max_speed"] == again["max_speed"]
        assert run["figures"]["over_force"] == again["over_force"]
        assert run["figures"]["states"] == again["states"] > 100
        assert run["figures"]["seconds"] >= 2.9
        # The closing hold: the run ends with a hold long enough to measure.
        assert run["figures"]["holds"] >= 1 and run["figures"]["hold_drift"] is not None
        assert states[-1]["hold"] and "deadman" in {s["hold_reason"] for s in states[-60:]}
        assert run["broken"] == [p["name"] for p in run["promises"] if not p["held"]]
        held = {p["name"]: p["held"] for p in run["promises"]}
        assert held["station"] and held["rejections"], run["promises"]
        assert sum(meta["provoked"].values()) >= 4


def _children(pid: int) -> set[int]:
    """The child processes of ``pid`` (Linux /proc)."""
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow
def test_ctrl_c_stops_the_harness_and_its_station(tmp_path):
    """SIGINT to ``teleop-vf stress`` while its station starts: the station is stopped, the
    summary of the runs done (none) is written, and the exit status is 130."""
    import signal
    import time

    report = tmp_path / "stress"
    argv = [
        sys.executable, "-m", "teleop_vf", "stress", "--config",
        str(config_path("bunny_force.yaml")), "--operators", "random", "--report", str(report),
    ]  # fmt: skip
    harness = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = report / "bunny_force" / "random-0" / "station.log"
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline and "waiting for an operator" not in (
        log.read_text() if log.exists() else ""
    ):
        time.sleep(0.2)
    stations = _children(harness.pid)
    assert stations, "the station process did not start"
    for pid in list(stations):  # and its workers, if any yet
        stations |= _children(pid)
    harness.send_signal(signal.SIGINT)
    _, err = harness.communicate(timeout=120)
    assert harness.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not any(_running(pid) for pid in stations)
    assert json.loads((report / "summary.json").read_text())["runs"] == []


def test_the_harness_does_not_import_pydrake():
    """The station runs in a process of its own; the harness stays a pure layer."""
    script = (
        "import sys\n"
        "import teleop_vf.experiments.stress.campaign, teleop_vf.cli.main\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'pydrake'))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


@pytest.mark.parametrize("name", ["reversal", "link"])
def test_operators_rearm_a_protective_stop(name):
    """Half a second into a protective stop an operator releases the deadman for 0.3 s (the
    stop's re-arm rule), then commands again."""
    op = make_operator(name, np.random.default_rng(0), 10.0, 0.1, Targets.none())
    released = []
    for t in np.arange(0.0, 4.0, 0.005):
        stopped = 1.0 <= t < 3.0
        state = {"tool_position": [0.6, 0.0, 0.2], "protective_stop": stopped}
        for m in op.messages(float(t), state, float(t)):
            if isinstance(m, Send) and not m.enable:
                released.append(float(t))
    assert released and min(released) >= 1.5 - 1e-9 and max(released) < 3.0
    assert not [t for t in released if 1.8 + 0.02 <= t < 2.3 - 1e-9]  # re-armed, then again
