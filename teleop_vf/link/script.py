"""Operator scripts: timed command steps played over the link (:func:`play_script`) or, in the
simulation, by a scripted operator on the fixture's input.

Format (YAML), as ``teleop-vf operator script FILE`` plays it::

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
``configs/operator_sweep.yaml``. Bad input raises a one-line ValueError naming what is wrong.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml

from teleop_vf.link.client import OperatorLink
from teleop_vf.link.protocol import FRAMES, Frame, Vec3

MAX_RATE_HZ = 1000.0


SCRIPT_KEYS = ("rate_hz", "steps")


STEP_KEYS = ("duration", "linear", "angular", "enable", "assist", "frame")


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
class OperatorScript:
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


def parse_script(obj: object, source: str = "script") -> OperatorScript:
    """A :class:`OperatorScript` from its YAML document; one-line ValueError naming what is wrong."""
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
    return OperatorScript(
        tuple(_step(s, f"{source}: steps[{i}]") for i, s in enumerate(steps)), rate_hz=rate
    )


def load_script(path: str | Path) -> OperatorScript:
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
    script: OperatorScript,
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
