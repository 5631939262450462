"""The operator's command-line tools: ``operator keyboard``, ``operator script FILE``, ``monitor``.

:func:`add_operator_commands` adds the ``operator`` and ``monitor`` subcommands to the
``teleop-vf`` parser. Every tool takes ``--station NAME`` (default ``sim``), ``--connect
ENDPOINT`` (repeatable; default ``tcp/127.0.0.1:7447`` when neither an endpoint nor
``--zenoh-config`` is given), ``--listen ENDPOINT`` (repeatable) and ``--zenoh-config FILE`` (a
json5 zenoh configuration, e.g. ``configs/zenoh_mtls_operator.json5``). Bad input (a missing or
malformed file, a bad endpoint or name) is one line on stderr and exit status 2 (the tool
functions raise it as a ValueError); a station that does not answer is reported on stderr with
exit status 1.

Scripted operator format (YAML), played by ``operator script FILE``::

    rate_hz: 50                    # commands per second, (0, 1000]; default 50
    steps:                         # played in order; at least one
      - duration: 2.0              # seconds, > 0 (required)
        linear: [0.02, 0.0, 0.0]   # m/s, default [0, 0, 0]
        angular: [0.0, 0.0, 0.0]   # rad/s, default [0, 0, 0]
        enable: true               # the deadman; false holds the station ("deadman")
        assist: 0.5                # fixture assistance in [0, 1]; default: the station's
        frame: world               # world | tool; default world

Each step's command is sent at ``rate_hz`` for its ``duration``; a final disabled, zero command
ends the script so the station holds at once instead of waiting for its watchdog. Example:
``configs/operator_sweep.yaml``.

Keyboard (curses, works in tmux): arrows or WASD step the tangential velocity along world x
(up/w +x, down/s -x) and y (left/a +y, right/d -y) — pressing the opposite direction stops that
axis, x stops both; ``+``/``-`` speed up/down; ``[``/``]`` assistance down/up; space toggles the
deadman; q quits. Commands go out at 50 Hz while the deadman is on; when it is switched off, one
disabled command at once and then one every 0.1 s, so the station holds with reason ``deadman``
(released) rather than ``timeout`` (a silent link). A keyboard that was never enabled sends
nothing and so never takes charge.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

import yaml

from teleop_vf.link.client import OperatorLink, StationClient
from teleop_vf.link.protocol import FRAMES, Frame, Keys, Vec3, check_name
from teleop_vf.link.session import DEFAULT_ENDPOINT, LinkError, SessionOptions, open_session

__all__ = [
    "DEFAULT_CONNECT",
    "KeyboardState",
    "PlayReport",
    "Script",
    "ScriptStep",
    "add_operator_commands",
    "apply_key",
    "format_status",
    "keyboard_loop",
    "load_script",
    "monitor_loop",
    "parse_script",
    "play_script",
]

DEFAULT_CONNECT = DEFAULT_ENDPOINT
MAX_RATE_HZ = 1000.0
SCRIPT_KEYS = ("rate_hz", "steps")
STEP_KEYS = ("duration", "linear", "angular", "enable", "assist", "frame")


# ------------------------------------------------------------------------------------------
# Scripted operator


@dataclass(frozen=True)
class ScriptStep:
    """One step of a script: a command held for ``duration`` seconds."""

    duration: float
    linear: Vec3 = (0.0, 0.0, 0.0)
    angular: Vec3 = (0.0, 0.0, 0.0)
    enable: bool = True
    assist: float | None = None
    frame: Frame = "world"


@dataclass(frozen=True)
class Script:
    """A scripted operator: steps played in order at ``rate_hz``."""

    steps: tuple[ScriptStep, ...]
    rate_hz: float = 50.0

    @property
    def duration(self) -> float:
        return sum(step.duration for step in self.steps)

    def step_at(self, t: float) -> ScriptStep | None:
        """The step playing at ``t`` seconds from the start, or None once the script is over."""
        if t < 0:
            return None
        end = 0.0
        for step in self.steps:
            end += step.duration
            if t < end:
                return step
        return None


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{where} must be finite, got {value!r}")
    return number


def _vec3(value: object, where: str) -> Vec3:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ValueError(f"{where} must be a list of 3 numbers, got {value!r}")
    x, y, z = (_number(v, f"{where}[{i}]") for i, v in enumerate(value))
    return (x, y, z)


def _step(obj: object, where: str) -> ScriptStep:
    if not isinstance(obj, Mapping):
        raise ValueError(f"{where} must be a mapping with at least 'duration', got {obj!r}")
    unknown = sorted(set(obj) - set(STEP_KEYS), key=str)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown} (allowed: {', '.join(STEP_KEYS)})")
    if "duration" not in obj:
        raise ValueError(f"{where}: 'duration' is required")
    duration = _number(obj["duration"], f"{where}.duration")
    if duration <= 0:
        raise ValueError(f"{where}.duration must be positive, got {duration:g}")
    enable = obj.get("enable", True)
    if not isinstance(enable, bool):
        raise ValueError(f"{where}.enable must be true or false, got {enable!r}")
    assist = obj.get("assist")
    if assist is not None:
        assist = _number(assist, f"{where}.assist")
        if not 0.0 <= assist <= 1.0:
            raise ValueError(f"{where}.assist must be in [0, 1], got {assist:g}")
    frame = obj.get("frame", "world")
    if frame not in FRAMES:
        raise ValueError(f"{where}.frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    return ScriptStep(
        duration=duration,
        linear=_vec3(obj.get("linear", [0.0, 0.0, 0.0]), f"{where}.linear"),
        angular=_vec3(obj.get("angular", [0.0, 0.0, 0.0]), f"{where}.angular"),
        enable=enable,
        assist=assist,
        frame=frame,
    )


def parse_script(obj: object, source: str = "script") -> Script:
    """A :class:`Script` from its YAML document; one-line ValueError naming what is wrong."""
    if not isinstance(obj, Mapping):
        raise ValueError(f"{source}: expected a mapping with 'steps', got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(SCRIPT_KEYS), key=str)
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {unknown} (allowed: {', '.join(SCRIPT_KEYS)})")
    rate = _number(obj.get("rate_hz", 50.0), f"{source}: rate_hz")
    if not 0.0 < rate <= MAX_RATE_HZ:
        raise ValueError(f"{source}: rate_hz must be in (0, {MAX_RATE_HZ:g}], got {rate:g}")
    steps = obj.get("steps")
    if not isinstance(steps, list) or not steps:
        raise ValueError(f"{source}: 'steps' must be a non-empty list")
    return Script(
        tuple(_step(s, f"{source}: steps[{i}]") for i, s in enumerate(steps)), rate_hz=rate
    )


def load_script(path: str | Path) -> Script:
    """Read a scripted operator YAML file (format in the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"script {path}: cannot read ({exc.__class__.__name__})") from None
    try:
        obj = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ValueError(f"script {path}: malformed YAML{where}") from None
    return parse_script(obj, f"script {path}")


@dataclass(frozen=True)
class PlayReport:
    """What :func:`play_script` did: commands sent (the final stop included) and seconds taken."""

    sent: int
    duration: float


def play_script(
    link: OperatorLink,
    script: Script,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> PlayReport:
    """Play ``script`` through ``link`` in real time, then send one disabled zero command.

    Ticks follow the clock: a late tick is sent once, never as a catch-up burst, so a loaded
    machine sends fewer commands rather than bunched ones.
    """
    period = 1.0 / script.rate_hz
    total = script.duration
    start = clock()
    sent = 0
    while True:
        t = clock() - start
        step = script.step_at(t)
        if step is None:
            break
        link.send(step.linear, step.angular, step.enable, step.assist, step.frame)
        sent += 1
        next_t = (math.floor(t / period + 1e-9) + 1) * period
        if next_t >= total:
            break
        sleep(max(0.0, start + next_t - clock()))
    link.send((0.0, 0.0, 0.0), enable=False)
    return PlayReport(sent + 1, clock() - start)


# ------------------------------------------------------------------------------------------
# Monitor


def _num(value: object, fmt: str = ".3f") -> str:
    return format(value, fmt) if isinstance(value, (int, float)) and value is not None else "-"


def _vec(value: object) -> str:
    if isinstance(value, list) and len(value) == 3:
        return "[" + ", ".join(_num(v) for v in value) + "]"
    return "-"


def format_status(
    state: Mapping[str, Any] | None, diag: Mapping[str, Any] | None, age: float | None = None
) -> str:
    """One line: the station's latest state and diagnostics (``-`` where unknown)."""
    if state is None:
        head = "no state yet"
    else:
        hold = f"hold {state.get('hold_reason') or 'yes'}" if state.get("hold") else "moving"
        head = (
            f"t={_num(state.get('t'))} {hold} contact={'yes' if state.get('contact') else 'no'} "
            f"Fn={_num(state.get('normal_force'), '.2f')} N "
            f"(set {_num(state.get('force_setpoint'), '.2f')}) "
            f"v_set={_num(state.get('speed_setpoint'), '.3f')} region={state.get('region')} "
            f"seq={state.get('seq_applied')} tool={_vec(state.get('tool_position'))}"
        )
        if age is not None and age > 1.0:
            head += f" (stale {age:.1f} s)"
    if diag is None:
        return head
    by_reason = diag.get("rejected_by_reason") or {}
    reasons = " ".join(f"{k}={v}" for k, v in sorted(by_reason.items()))
    return (
        f"{head} | accepted={diag.get('accepted')} rejected={diag.get('rejected')}"
        f"{' (' + reasons + ')' if reasons else ''} operator={diag.get('operator')}"
    )


def monitor_loop(
    client: StationClient,
    out: TextIO,
    *,
    once: bool = False,
    as_json: bool = False,
    rate_hz: float = 5.0,
    timeout: float = 5.0,
    stop: Callable[[], bool] = lambda: False,
) -> int:
    """Print the station's state at ``rate_hz`` until ``stop()`` or Ctrl-C; with ``once``, the
    first state within ``timeout`` seconds (LinkError if none). Returns the lines printed."""
    period = 1.0 / rate_hz
    if once:
        deadline = time.monotonic() + timeout
        while (state := client.latest_state()) is None:
            if time.monotonic() > deadline:
                raise LinkError(f"no state from station {client.keys.station!r} in {timeout:g} s")
            time.sleep(0.01)
        diag = client.latest_diag()
        line = json.dumps({"state": state, "diag": diag}) if as_json else None
        print(line or format_status(state, diag, client.state_age()), file=out, flush=True)
        return 1
    lines = 0
    try:
        while not stop():
            state, diag = client.latest_state(), client.latest_diag()
            if as_json:
                print(json.dumps({"state": state, "diag": diag}), file=out, flush=True)
            else:
                print(format_status(state, diag, client.state_age()), file=out, flush=True)
            lines += 1
            time.sleep(period)
    except KeyboardInterrupt:
        pass
    return lines


# ------------------------------------------------------------------------------------------
# Keyboard


@dataclass(frozen=True)
class KeyboardState:
    """The keyboard operator's settings: direction per axis (-1, 0, 1), speed, assist, deadman."""

    x: int = 0
    y: int = 0
    speed: float = 0.02  # m/s
    assist: float = 0.5
    enabled: bool = False
    quit: bool = False

    @property
    def linear(self) -> Vec3:
        """The commanded tangential velocity (world x/y, m/s)."""
        norm = math.hypot(self.x, self.y)
        if norm == 0:
            return (0.0, 0.0, 0.0)
        return (self.speed * self.x / norm, self.speed * self.y / norm, 0.0)


IDLE_PERIOD = 0.1  # s between disabled commands once the deadman is off (below the gate timeout)
SPEED_STEP = 1.25
SPEED_RANGE = (0.002, 0.2)
ASSIST_STEP = 0.1
_DIRECTIONS = {
    "up": ("x", 1),
    "w": ("x", 1),
    "down": ("x", -1),
    "s": ("x", -1),
    "left": ("y", 1),
    "a": ("y", 1),
    "right": ("y", -1),
    "d": ("y", -1),
}


def apply_key(state: KeyboardState, key: str) -> KeyboardState:
    """The settings after one key (names: ``up``, ``w``, ``+``, ``space``, ``q``, ...)."""
    key = key.lower() if len(key) == 1 else key
    if key in _DIRECTIONS:
        axis, sign = _DIRECTIONS[key]
        value = getattr(state, axis)
        return replace(state, **{axis: max(-1, min(1, value + sign))})
    if key == "x":
        return replace(state, x=0, y=0)
    if key in ("+", "="):
        return replace(state, speed=min(SPEED_RANGE[1], state.speed * SPEED_STEP))
    if key in ("-", "_"):
        return replace(state, speed=max(SPEED_RANGE[0], state.speed / SPEED_STEP))
    if key == "]":
        return replace(state, assist=round(min(1.0, state.assist + ASSIST_STEP), 6))
    if key == "[":
        return replace(state, assist=round(max(0.0, state.assist - ASSIST_STEP), 6))
    if key in (" ", "space"):
        return replace(state, enabled=not state.enabled)
    if key == "q":
        return replace(state, quit=True)
    return state


def status_lines(
    kb: KeyboardState,
    state: Mapping[str, Any] | None,
    diag: Mapping[str, Any] | None,
    sent: int,
    title: str,
) -> list[str]:
    """The keyboard screen's text."""
    lin = kb.linear
    lines = [
        f"{title}   [q] quit",
        f"deadman {'ON ' if kb.enabled else 'off'} (space)   speed {kb.speed:.3f} m/s (+/-)   "
        f"assist {kb.assist:.1f} ([ ])   arrows/WASD steer, x stop",
        f"command linear [{lin[0]:+.3f}, {lin[1]:+.3f}, {lin[2]:+.3f}] m/s   sent {sent}",
    ]
    if state is None:
        lines.append("station: no state yet")
    else:
        hold = (state.get("hold_reason") or "yes") if state.get("hold") else "no"
        lines += [
            f"station t={_num(state.get('t'))} s  contact {'yes' if state.get('contact') else 'no'}"
            f"  normal force {_num(state.get('normal_force'), '.2f')} N"
            f" (setpoint {_num(state.get('force_setpoint'), '.2f')})  region {state.get('region')}",
            f"        hold {hold}  seq applied {state.get('seq_applied')}"
            f"  tool {_vec(state.get('tool_position'))}  guidance {_vec(state.get('guidance'))}",
        ]
    if diag is not None:
        by_reason = diag.get("rejected_by_reason") or {}
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(by_reason.items()))
        lines.append(
            f"diag    accepted {diag.get('accepted')}  rejected {diag.get('rejected')}"
            f"{' (' + reasons + ')' if reasons else ''}  in charge {diag.get('operator')}"
        )
    return lines


def _key_name(code: int) -> str | None:
    """A curses key code as a name for :func:`apply_key`."""
    import curses

    named = {
        curses.KEY_UP: "up",
        curses.KEY_DOWN: "down",
        curses.KEY_LEFT: "left",
        curses.KEY_RIGHT: "right",
        ord(" "): "space",
    }
    if code in named:
        return named[code]
    return chr(code) if 0 <= code < 256 else None


def keyboard_loop(
    link: OperatorLink,
    screen: Any,
    *,
    rate_hz: float = 50.0,
    title: str = "teleop-vf keyboard",
    key_name: Callable[[int], str | None] = _key_name,
) -> KeyboardState:
    """Run the keyboard operator on a curses-like ``screen`` until q; the final settings.

    ``screen`` needs ``nodelay``, ``getch``, ``erase``, ``addstr``, ``getmaxyx`` and ``refresh``.
    """
    screen.nodelay(True)
    kb = KeyboardState()
    period = 1.0 / rate_hz
    sent = 0
    next_tick = time.monotonic()
    next_draw = next_idle = next_tick
    engaged = False  # enabled at least once: this operator has taken charge
    while not kb.quit:
        while (code := screen.getch()) != -1:
            name = key_name(code)
            if name is None:
                continue
            before = kb
            kb = apply_key(kb, name)
            if before.enabled and (not kb.enabled or kb.quit):
                link.send((0.0, 0.0, 0.0), enable=False, assist=kb.assist)
                sent += 1
                next_idle = time.monotonic() + IDLE_PERIOD
            if kb.quit:
                break
        now = time.monotonic()
        if kb.enabled and not kb.quit and now >= next_tick:
            link.send(kb.linear, enable=True, assist=kb.assist)
            sent += 1
            engaged = True
            next_tick = max(next_tick + period, now)
        elif engaged and not kb.enabled and not kb.quit and now >= next_idle:
            # Off after having driven: a disabled command now and then, so the station reports
            # "deadman" (released) rather than "timeout" (silent link).
            link.send((0.0, 0.0, 0.0), enable=False, assist=kb.assist)
            sent += 1
            next_idle = now + IDLE_PERIOD
        if now >= next_draw:
            _draw(screen, status_lines(kb, link.latest_state(), link.latest_diag(), sent, title))
            next_draw = now + 0.1
        time.sleep(max(0.0, min(next_tick, next_draw) - time.monotonic()) if kb.enabled else 0.01)
    return kb


def _draw(screen: Any, lines: Sequence[str]) -> None:
    import curses

    screen.erase()
    height, width = screen.getmaxyx()
    for row, line in enumerate(lines[: max(0, height - 1)]):
        try:
            screen.addstr(row, 0, line[: max(0, width - 1)])
        except curses.error:  # a terminal too small: show what fits
            pass
    screen.refresh()


# ------------------------------------------------------------------------------------------
# Command line


def _session_options(args: argparse.Namespace) -> SessionOptions:
    connect = tuple(args.connect or ())
    listen = tuple(args.listen or ())
    config = Path(args.zenoh_config) if args.zenoh_config else None
    if not connect and not listen and config is None:
        connect = (DEFAULT_CONNECT,)
    return SessionOptions(listen=listen, connect=connect, config_file=config, lease_ms=1000)


def _operator_id(args: argparse.Namespace, tool: str) -> str:
    return check_name(args.id or f"{tool}-{os.getpid()}", "operator id")


def _link_failed(exc: LinkError) -> int:
    print(f"error: {exc}", file=sys.stderr)
    return 1


def _wait(client: StationClient, seconds: float) -> None:
    if seconds > 0 and not client.wait_for_station(seconds):
        raise LinkError(f"station {client.keys.station!r} not seen within {seconds:g} s")


def run_script(args: argparse.Namespace) -> int:
    """``teleop-vf operator script FILE``."""
    script = load_script(args.file)
    keys = Keys(args.station)
    options = _session_options(args)
    operator = _operator_id(args, "script")
    try:
        with open_session(options) as session, OperatorLink(session, keys, operator) as link:
            _wait(link, args.wait)
            report = play_script(link, script)
            diag = link.latest_diag()
    except LinkError as exc:
        return _link_failed(exc)
    tail = (
        f"; station's last diag: accepted {diag.get('accepted')}, rejected {diag.get('rejected')}"
        if diag
        else ""
    )
    print(
        f"{Path(args.file).name}: sent {report.sent} commands in {report.duration:.2f} s "
        f"({script.rate_hz:g} Hz) to station {keys.station} as {operator}{tail}",
        flush=True,
    )
    return 0


def run_monitor(args: argparse.Namespace) -> int:
    """``teleop-vf monitor``."""
    if not 0.0 < args.rate <= 100.0:
        raise ValueError(f"--rate must be in (0, 100] Hz, got {args.rate:g}")
    keys = Keys(args.station)
    options = _session_options(args)
    try:
        with open_session(options) as session, StationClient(session, keys) as client:
            monitor_loop(
                client,
                sys.stdout,
                once=args.once,
                as_json=args.json,
                rate_hz=args.rate,
                timeout=args.timeout,
            )
    except LinkError as exc:
        return _link_failed(exc)
    return 0


def run_keyboard(args: argparse.Namespace) -> int:
    """``teleop-vf operator keyboard``."""
    import curses

    keys = Keys(args.station)
    options = _session_options(args)
    operator = _operator_id(args, "keyboard")
    if not sys.stdin.isatty():
        raise ValueError("operator keyboard needs a terminal (stdin is not a tty)")
    try:
        with open_session(options) as session, OperatorLink(session, keys, operator) as link:
            _wait(link, args.wait)
            title = f"teleop-vf keyboard: station {keys.station}, operator {operator}"
            curses.wrapper(lambda screen: keyboard_loop(link, screen, title=title))
    except LinkError as exc:
        return _link_failed(exc)
    return 0


def _exit_2_on_bad_input(tool: Callable[[argparse.Namespace], int]) -> Callable[..., int]:
    """``tool`` for a CLI: a ValueError (bad input) becomes one line on stderr and status 2."""

    def run(args: argparse.Namespace) -> int:
        try:
            return tool(args)
        except ValueError as exc:
            text = str(exc).strip()
            print(f"error: {text.splitlines()[0] if text else repr(exc)}", file=sys.stderr)
            return 2

    run.__doc__ = tool.__doc__
    return run


def _common_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--station", default="sim", help="station name (default sim)")
    common.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT})",
    )
    common.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="zenoh endpoint to listen on"
    )
    common.add_argument(
        "--zenoh-config", metavar="FILE", help="json5 zenoh configuration (TLS, routers, ACL)"
    )
    return common


def add_operator_commands(subparsers: Any) -> None:
    """Add ``operator keyboard``, ``operator script FILE`` and ``monitor`` to ``subparsers``
    (the object ``add_subparsers`` returned). Each leaf parser sets ``run(args) -> status``, which
    prints bad input (a ValueError) as one line and returns 2, and ``tool``, the same function
    letting the ValueError through."""
    common = _common_options()
    operator = subparsers.add_parser("operator", help="drive a station over zenoh")
    tools = operator.add_subparsers(dest="operator_command", required=True)

    def operator_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--id", help="operator id (default <tool>-<pid>)")
        p.add_argument(
            "--wait",
            type=float,
            default=5.0,
            metavar="SECONDS",
            help="wait this long for the station first (default 5; 0: don't)",
        )

    kb = tools.add_parser(
        "keyboard", parents=[common], help="drive from the terminal (curses; arrows/WASD)"
    )
    operator_options(kb)
    kb.set_defaults(run=_exit_2_on_bad_input(run_keyboard), tool=run_keyboard)

    sc = tools.add_parser("script", parents=[common], help="play a scripted operator (YAML)")
    sc.add_argument("file", metavar="FILE", help="script: {rate_hz, steps: [...]}")
    operator_options(sc)
    sc.set_defaults(run=_exit_2_on_bad_input(run_script), tool=run_script)

    mon = subparsers.add_parser(
        "monitor", parents=[common], help="print a station's state and diagnostics"
    )
    mon.add_argument("--once", action="store_true", help="print one state and exit")
    mon.add_argument("--json", action="store_true", help="print JSON lines")
    mon.add_argument("--rate", type=float, default=5.0, help="lines per second (default 5)")
    mon.add_argument(
        "--timeout", type=float, default=5.0, help="--once: seconds to wait for a state"
    )
    mon.set_defaults(run=_exit_2_on_bad_input(run_monitor), tool=run_monitor)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m teleop_vf.link.operator_tools operator|monitor ...`` (the CLI's subcommands)."""
    parser = argparse.ArgumentParser(prog="teleop-vf")
    add_operator_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
