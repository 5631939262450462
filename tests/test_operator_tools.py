"""The operator tools: script format and playback, keyboard logic, monitor, and the CLI bodies
against a real StationLink on loopback (in this process and in a subprocess)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import yaml

from teleop_vf.cli.operator import add_operator_commands, main
from teleop_vf.link.operator_tools import (
    KeyboardState,
    apply_key,
    format_status,
    keyboard_loop,
    monitor_loop,
    status_lines,
)
from teleop_vf.link.script import OperatorScript, ScriptStep, load_script, parse_script, play_script
from teleop_vf.link.session import free_port

ROOT = Path(__file__).resolve().parents[1]
SWEEP = ROOT / "configs" / "operator_sweep.yaml"

STATE = {
    "t": 1.5,
    "seq_applied": 4,
    "tool_position": [0.6, 0.0, 0.2],
    "tool_velocity": [0.0, 0.01, 0.0],
    "contact": True,
    "normal_force": 5.02,
    "force_setpoint": 5.0,
    "speed_setpoint": 0.02,
    "region": "target",
    "guidance": [1.0, 0.0, 0.0],
    "hold": False,
    "hold_reason": None,
}


# ---------------------------------------------------------------------------- script format


def test_shipped_sweep_script_loads() -> None:
    script = load_script(SWEEP)
    assert script.rate_hz == 50.0 and len(script.steps) == 5
    assert script.duration == pytest.approx(7.6)
    assert script.steps[1].linear == (0.0, 0.025, 0.0) and script.steps[1].assist == 0.5
    assert script.steps[-1].enable is False


def test_parse_script_defaults_and_step_at() -> None:
    script = parse_script({"steps": [{"duration": 1.0}, {"duration": 0.5, "frame": "tool"}]})
    assert script.rate_hz == 50.0
    assert script.steps[0] == ScriptStep(1.0)
    assert script.step_at(0.0) == script.steps[0]
    assert script.step_at(0.999) == script.steps[0]
    assert script.step_at(1.2).frame == "tool"
    assert script.step_at(1.5) is None and script.step_at(-0.1) is None


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        (None, "mapping"),
        ([1, 2], "mapping"),
        ({}, "steps"),
        ({"steps": []}, "steps"),
        ({"steps": [{"duration": 1}], "speed": 2}, "unknown key"),
        ({"rate_hz": 0, "steps": [{"duration": 1}]}, "rate_hz"),
        ({"rate_hz": 5000, "steps": [{"duration": 1}]}, "rate_hz"),
        ({"rate_hz": "fast", "steps": [{"duration": 1}]}, "rate_hz"),
        ({"steps": [{}]}, "steps[0]: 'duration'"),
        ({"steps": [{"duration": 0}]}, "duration must be positive"),
        ({"steps": [{"duration": float("nan")}]}, "finite"),
        ({"steps": [{"duration": 1, "linear": [0, 0]}]}, "steps[0].linear"),
        ({"steps": [{"duration": 1, "linear": [0, "x", 0]}]}, "steps[0].linear[1]"),
        ({"steps": [{"duration": 1}, {"duration": 1, "enable": "yes"}]}, "steps[1].enable"),
        ({"steps": [{"duration": 1, "assist": 1.5}]}, "assist"),
        ({"steps": [{"duration": 1, "frame": "base"}]}, "frame"),
        ({"steps": [{"duration": 1, "velocity": [0, 0, 0]}]}, "unknown key"),
        ({"steps": ["go"]}, "steps[0] must be a mapping"),
    ],
)
def test_bad_scripts_are_one_line_value_errors(doc: object, needle: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_script(doc)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_load_script_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read"):
        load_script(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rate_hz: 50\nsteps: [{duration: 1.0\n")
    with pytest.raises(ValueError, match="malformed YAML at line") as info:
        load_script(bad)
    assert "\n" not in str(info.value)


class FakeLink:
    """Records what an OperatorLink would send."""

    def __init__(self) -> None:
        self.sent: list[dict[str, Any]] = []
        self.times: list[float] = []
        self.clock = lambda: 0.0

    def send(self, linear, angular=(0.0, 0.0, 0.0), enable=True, assist=None, frame="world"):
        self.sent.append(
            {"linear": tuple(linear), "enable": enable, "assist": assist, "frame": frame}
        )
        self.times.append(self.clock())

    def latest_state(self) -> None:
        return None

    def latest_diag(self) -> None:
        return None


class FakeClock:
    def __init__(self, overshoot: float = 0.0) -> None:
        self.t = 100.0
        self.overshoot = overshoot

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt + self.overshoot


def test_play_script_sends_each_step_at_its_rate_then_a_stop() -> None:
    script = parse_script(
        {
            "rate_hz": 50,
            "steps": [
                {"duration": 1.0, "linear": [0.02, 0, 0], "assist": 0.5},
                {"duration": 0.5, "enable": False},
            ],
        }
    )
    link, clock = FakeLink(), FakeClock()
    link.clock = clock
    report = play_script(link, script, clock=clock, sleep=clock.sleep)  # type: ignore[arg-type]
    assert report.sent == len(link.sent) == 50 + 25 + 1
    assert report.duration == pytest.approx(1.48)
    assert all(s["linear"] == (0.02, 0, 0) and s["enable"] for s in link.sent[:50])
    assert not any(s["enable"] for s in link.sent[50:])
    assert link.sent[-1] == {"linear": (0, 0, 0), "enable": False, "assist": None, "frame": "world"}


def test_play_script_never_bursts_when_late() -> None:
    script = OperatorScript((ScriptStep(1.0, (0.01, 0.0, 0.0)),), rate_hz=100)
    link, clock = FakeLink(), FakeClock(overshoot=0.013)  # every sleep wakes 13 ms late
    link.clock = clock
    report = play_script(link, script, clock=clock, sleep=clock.sleep)  # type: ignore[arg-type]
    gaps = [b - a for a, b in zip(link.times, link.times[1:-1])]
    assert min(gaps) >= 0.01 - 1e-9  # late ticks are sent once, not caught up
    assert report.sent < 100


# --------------------------------------------------------------------------------- keyboard


def test_keyboard_keys() -> None:
    kb = KeyboardState()
    assert kb.linear == (0.0, 0.0, 0.0) and not kb.enabled
    kb = apply_key(kb, "up")
    assert kb.linear == pytest.approx((0.02, 0.0, 0.0))
    kb = apply_key(apply_key(kb, "W"), "a")  # stays +1 on x; adds +y: diagonal, same speed
    assert kb.linear == pytest.approx((0.02 / 2**0.5, 0.02 / 2**0.5, 0.0))
    kb = apply_key(kb, "s")  # opposite direction stops that axis
    assert (kb.x, kb.y) == (0, 1)
    kb = apply_key(apply_key(kb, "right"), "d")
    assert (kb.x, kb.y) == (0, -1)
    assert apply_key(kb, "x").linear == (0.0, 0.0, 0.0)
    assert apply_key(kb, "+").speed == pytest.approx(0.025)
    assert apply_key(kb, "-").speed == pytest.approx(0.016)
    fast = kb
    for _ in range(50):
        fast = apply_key(fast, "+")
    assert fast.speed == 0.2
    assert apply_key(kb, "]").assist == 0.6 and apply_key(kb, "[").assist == 0.4
    low = kb
    for _ in range(20):
        low = apply_key(low, "[")
    assert low.assist == 0.0
    assert apply_key(kb, "space").enabled and not apply_key(apply_key(kb, " "), " ").enabled
    assert apply_key(kb, "q").quit and apply_key(kb, "?") == kb


def test_status_texts() -> None:
    assert format_status(None, None) == "no state yet"
    line = format_status(
        STATE, {"accepted": 3, "rejected": 1, "rejected_by_reason": {"stale_seq": 1}}, 0.1
    )
    assert "t=1.500" in line and "Fn=5.02 N" in line and "region=target" in line
    assert "accepted=3 rejected=1 (stale_seq=1)" in line and "\n" not in line
    held = format_status({**STATE, "hold": True, "hold_reason": "timeout"}, None, 3.0)
    assert "hold timeout" in held and "stale 3.0 s" in held
    lines = status_lines(KeyboardState(enabled=True, x=1), STATE, {"accepted": 2}, 7, "title")
    assert lines[0].startswith("title") and "deadman ON" in lines[1]
    assert "+0.020" in lines[2] and "sent 7" in lines[2]
    assert any("normal force 5.02 N" in s for s in lines)
    assert "no state yet" in status_lines(KeyboardState(), None, None, 0, "t")[3]


class FakeScreen:
    """A curses-like screen that types ``keys`` one every ``gap`` seconds."""

    def __init__(self, keys: list[int], gap: float = 0.05) -> None:
        self.keys = keys
        self.gap = gap
        self.start = time.monotonic()
        self.drawn: list[str] = []

    def nodelay(self, flag: bool) -> None:
        pass

    def getch(self) -> int:
        due = int((time.monotonic() - self.start) / self.gap)
        if self.keys and due >= 1:
            self.start = time.monotonic()
            return self.keys.pop(0)
        return -1

    def erase(self) -> None:
        self.drawn = []

    def addstr(self, row: int, col: int, text: str) -> None:
        self.drawn.append(text)

    def getmaxyx(self) -> tuple[int, int]:
        return (24, 80)

    def refresh(self) -> None:
        pass


def test_keyboard_loop_sends_only_while_enabled() -> None:
    link = FakeLink()
    link.clock = time.monotonic
    keys = [ord(c) for c in " ww  q"]  # enable, +x, (+x), disable, enable, quit
    screen = FakeScreen(keys, gap=0.06)
    kb = keyboard_loop(link, screen, key_name=lambda c: chr(c), rate_hz=50)  # type: ignore[arg-type]
    assert kb.quit and kb.x == 1
    enabled = [s for s in link.sent if s["enable"]]
    disabled = [s for s in link.sent if not s["enable"]]
    assert len(disabled) >= 2  # one when toggled off (then 10 Hz while off), one on quit
    assert not link.sent[-1]["enable"] and link.sent[0]["enable"]  # nothing before enabling
    assert len(enabled) >= 5 and enabled[-1]["linear"] == pytest.approx((0.02, 0.0, 0.0))
    assert all(s["assist"] == 0.5 for s in link.sent)
    assert screen.drawn and screen.drawn[0].startswith("teleop-vf keyboard")


def test_keyboard_keeps_sending_disabled_commands_once_off() -> None:
    link = FakeLink()
    link.clock = time.monotonic
    screen = FakeScreen([ord(" "), ord(" "), ord("x"), ord("q")], gap=0.25)
    keyboard_loop(link, screen, key_name=lambda c: chr(c))  # type: ignore[arg-type]
    first_off = next(i for i, s in enumerate(link.sent) if not s["enable"])
    off = link.sent[first_off:]
    assert off and not any(s["enable"] for s in off)
    gaps = [b - a for a, b in zip(link.times[first_off:], link.times[first_off + 1 :])]
    assert len(off) >= 3 and min(gaps) >= 0.05  # ~10 Hz (not 50), below the 0.2 s timeout


# ------------------------------------------------------------- against a StationLink (zenoh)


@contextmanager
def serving_station(endpoint: str, name: str = "sim") -> Iterator[Any]:
    """A StationLink on ``endpoint`` polled at 1 kHz, publishing state at 50 Hz and diag at 5 Hz."""
    from teleop_vf.link.protocol import Keys
    from teleop_vf.link.session import SessionOptions, open_session
    from teleop_vf.link.station_link import StationLink

    stop = threading.Event()
    with open_session(SessionOptions(listen=(endpoint,))) as session:
        with StationLink(session, Keys(name), config={"station": name}) as station:

            def loop() -> None:
                n = 0
                while not stop.is_set():
                    now = time.monotonic()
                    cmd, hold = station.poll(now)
                    if n % 20 == 0:
                        seq = None if cmd is None else cmd.seq
                        held = {"hold": cmd is None, "hold_reason": hold}
                        station.publish_state({**STATE, "t": now, "seq_applied": seq, **held})
                    if n % 200 == 0:
                        station.publish_diag(now)
                    n += 1
                    time.sleep(0.001)

            thread = threading.Thread(target=loop, daemon=True)
            thread.start()
            try:
                yield station
            finally:
                stop.set()
                thread.join(timeout=5.0)


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="teleop-vf")
    add_operator_commands(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_cli_parses_the_subcommands() -> None:
    args = parse(["operator", "script", "f.yaml", "--connect", "tcp/a:1", "--connect", "tcp/b:2"])
    assert args.file == "f.yaml" and args.connect == ["tcp/a:1", "tcp/b:2"]
    assert args.station == "sim" and args.zenoh_config is None and args.wait == 5.0
    args = parse(["operator", "keyboard", "--station", "lab", "--id", "me", "--listen", "x"])
    assert (args.station, args.id, args.listen) == ("lab", "me", ["x"])
    args = parse(["monitor", "--once", "--json", "--zenoh-config", "z.json5"])
    assert args.once and args.json and args.zenoh_config == "z.json5" and callable(args.run)
    with pytest.raises(SystemExit):
        parse(["operator"])


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["monitor", "--once", "--connect", "tcp/127.0.0.1"], "connect endpoint"),
        (["monitor", "--once", "--connect", "bogus"], "connect endpoint"),
        (["monitor", "--once", "--station", "a/b"], "station name"),
        (["monitor", "--once", "--zenoh-config", "/nonexistent.json5"], "no such file"),
        (["monitor", "--rate", "0"], "--rate"),
        (["operator", "script", "/nonexistent.yaml"], "cannot read"),
        (["operator", "script", str(SWEEP), "--id", "x y"], "operator id"),
    ],
)
def test_bad_input_is_one_line_and_status_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = parse(argv)
    with pytest.raises(ValueError) as info:
        args.tool(args)
    assert needle in str(info.value) and "\n" not in str(info.value)
    assert args.run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and needle in err and err.count("\n") == 1


def test_main_exits_2_on_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["operator", "script", "/nonexistent.yaml"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: script /nonexistent.yaml") and err.count("\n") == 1


@pytest.mark.zenoh
def test_script_against_a_station(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "short.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "rate_hz": 50,
                "steps": [
                    {"duration": 0.3, "linear": [0.02, 0.0, 0.0], "assist": 0.5},
                    {"duration": 0.2, "linear": [0.0, 0.02, 0.0]},
                ],
            }
        )
    )
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with serving_station(endpoint) as station:
        args = parse(["operator", "script", str(path), "--connect", endpoint, "--id", "tester"])
        assert args.run(args) == 0
        time.sleep(0.1)
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("short.yaml: sent ")
    sent = int(out[0].split()[2])
    # 0.5 s at 50 Hz and the final stop; a loaded machine sends fewer (never bursts).
    assert 2 <= sent <= 26 and "to station sim as tester" in out[0]
    stats = station.stats()
    assert stats["accepted"] == sent and stats["rejected"] == 0
    assert station.gate.active(time.monotonic())[0] is None  # the final stop: held


@pytest.mark.zenoh
def test_monitor_once_against_a_station(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with serving_station(endpoint):
        args = parse(["monitor", "--once", "--connect", endpoint])
        assert args.run(args) == 0
        args = parse(["monitor", "--once", "--json", "--connect", endpoint])
        assert args.run(args) == 0
    text, as_json = capsys.readouterr().out.strip().splitlines()
    assert text.startswith("t=") and "region=target" in text and "hold no_command" in text
    assert json.loads(as_json)["state"]["region"] == "target"


@pytest.mark.zenoh
def test_monitor_loop_prints_lines_until_stopped() -> None:
    import io

    from teleop_vf.link.client import StationClient
    from teleop_vf.link.session import SessionOptions, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = io.StringIO()
    with serving_station(endpoint):
        with open_session(SessionOptions(connect=(endpoint,))) as session:
            with StationClient(session) as client:
                assert client.wait_for_station(2.0)
                deadline = time.monotonic() + 3.0
                while client.latest_diag() is None and time.monotonic() < deadline:
                    time.sleep(0.01)
                ticks = iter(range(4))
                lines = monitor_loop(client, out, rate_hz=20, stop=lambda: next(ticks) >= 3)
    printed = out.getvalue().splitlines()
    assert lines == len(printed) == 3
    assert printed[-1].startswith("t=") and "accepted=0" in printed[-1]


@pytest.mark.zenoh
def test_monitor_once_without_a_station_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = parse(["monitor", "--once", "--timeout", "0.3", "--connect", endpoint])
    assert args.run(args) == 1
    err = capsys.readouterr().err
    assert "no state from station 'sim'" in err and err.count("\n") == 1


@pytest.mark.zenoh
def test_monitor_and_script_in_subprocesses(tmp_path: Path) -> None:
    script = tmp_path / "sweep.yaml"
    script.write_text("rate_hz: 40\nsteps:\n  - {duration: 0.5, linear: [0.0, 0.025, 0.0]}\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "teleop_vf.cli.operator"]
    with serving_station(endpoint, "lab") as station:
        mon = subprocess.run(
            [*cmd, "monitor", "--once", "--station", "lab", "--connect", endpoint],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert mon.returncode == 0, mon.stderr
        assert mon.stdout.startswith("t=") and mon.stdout.count("\n") == 1
        play = subprocess.run(
            [*cmd, "operator", "script", str(script), "--station", "lab", "--connect", endpoint],
            capture_output=True,
            text=True,
            timeout=30,
            input="",
        )
        assert play.returncode == 0, play.stderr
    assert play.stdout.startswith("sweep.yaml: sent ") and "(40 Hz) to station lab" in play.stdout
    sent = int(play.stdout.split()[2])
    assert station.stats()["accepted"] == sent
    assert 2 <= sent <= 21  # 0.5 s at 40 Hz and the final stop, fewer if the machine lags
