"""The operator's terminal tools: the keyboard operator and the station monitor.

Keyboard (curses, works in tmux): arrows or WASD step the tangential velocity along world x
(up/w +x, down/s -x) and y (left/a +y, right/d -y) — pressing the opposite direction stops that
axis, x stops both; ``+``/``-`` speed up/down; ``[``/``]`` assistance down/up; space toggles the
deadman; q quits. Commands go out at 50 Hz while the deadman is on; when it is switched off, one
disabled command at once and then one every 0.1 s, so the station holds with reason ``deadman``
(released) rather than ``timeout`` (a silent link). A keyboard that was never enabled sends
nothing and so never takes charge.

The monitor prints a station's state and diagnostics as lines of text or JSON.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, TextIO

from teleop_vf.link.client import OperatorLink, StationClient
from teleop_vf.link.protocol import DEFAULT_ENDPOINT, Vec3
from teleop_vf.link.session import LinkError

__all__ = [
    "DEFAULT_CONNECT",
    "KeyboardState",
    "apply_key",
    "format_status",
    "keyboard_loop",
    "monitor_loop",
]

DEFAULT_CONNECT = DEFAULT_ENDPOINT


# ------------------------------------------------------------------------------------------
# Scripted operator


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
