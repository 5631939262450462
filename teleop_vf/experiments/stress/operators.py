"""The stress operators: what each sends, and when, as a function of the station's clock.

An operator is asked every few milliseconds of wall time for the messages to send now:
:meth:`StressOperator.messages` gets ``t`` (station seconds since the run began: the newest
``state``'s ``t``, so a timeline means the same on a slow machine and a fast one), the newest
``state`` and the wall clock. It returns :class:`Send` (a command on the operator's link),
:class:`Raw` (a payload published as it is), :class:`Replay` (the operator's own command again
with an old ``seq``) or :class:`Intrude` (a command from a second operator, not in charge); an
empty list is silence. Everything an operator draws comes from the generator it is given, so a
seed gives the same timeline on every machine. Every operator re-arms a protective stop, where
the station reports one, as a person would: it releases the deadman after half a second of it.

- ``random``: a joystick: smooth random world-frame horizontal velocities up to 8 cm/s, every
  3–6 s a 1 s silence (the watchdog must hold) or a 1 s deadman release;
- ``crease``, ``obstacle``, ``edge``: push at up to 1.5× the cap toward the nearest points of
  that kind (:class:`Targets`, from the station's ``field`` queries), into them and, for the
  edge, past it, then sweep along; assistance 0 and 1 in turn;
- ``reversal``: full-speed reversals every 0.2–0.5 s;
- ``over_cap``: commands at and above the cap up to absurd finite values (world and tool frame,
  into and off the surface, spinning), with malformed, non-finite and out-of-range payloads;
- ``toggle``: the deadman toggled at 2–20 Hz while driving;
- ``silence``: full speed, then 0.3–2 s of nothing in mid-motion;
- ``link``: a jittery and bursty link: send gaps of 0–150 ms (wall clock), bursts of 20,
  duplicated and out-of-order sequence numbers, a second operator trying to take over.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

from teleop_vf.arrays import readonly
from teleop_vf.link.protocol import MAX_PAYLOAD, Frame, Vec3

__all__ = [
    "ADVERSARIAL",
    "OPERATORS",
    "Intrude",
    "Message",
    "Raw",
    "Replay",
    "Send",
    "StressOperator",
    "Targets",
    "make_operator",
    "parse_operators",
]

#: The joystick's top speed (m/s), below the scenarios' 0.1 m/s cap.
JOYSTICK_SPEED = 0.08
#: How often an operator sends at most, in station seconds and in wall seconds (whichever
#: comes first): 50 Hz of the station's clock, and often enough for the 0.2 s watchdog however
#: slowly the station runs.
SEND_PERIOD = 0.02
SEND_PERIOD_WALL = 0.04
#: A protective stop lasts until the deadman is released and pressed again: an operator waits
#: this long into a stop (station seconds), then releases the deadman for the second time given.
REARM_AFTER = 0.5
REARM_RELEASE = 0.3


@dataclass(frozen=True)
class Send:
    """A command on the operator's link (its next ``seq``)."""

    linear: Vec3
    enable: bool = True
    assist: float | None = None
    frame: Frame = "world"
    angular: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Raw:
    """A payload published on the command key as it is; ``reason`` the rejection the station
    must count for it (:data:`teleop_vf.link.protocol.REJECTION_REASONS`)."""

    payload: bytes
    reason: str


@dataclass(frozen=True)
class Replay:
    """The operator's last command again with ``seq`` lowered by ``back`` (0: a duplicate): the
    station must reject it as ``stale_seq``."""

    back: int = 0


@dataclass(frozen=True)
class Intrude:
    """A command from a second operator while the first is in charge (``not_in_charge``)."""

    linear: Vec3


Message = Send | Raw | Replay | Intrude


@dataclass(frozen=True)
class Targets:
    """Points (world, m, rows of (n, 3) arrays) an adversarial operator aims at: ``crease`` and
    ``obstacle`` points of the forbidden regions, ``edge`` points along the open boundary of the
    scanned surface."""

    crease: np.ndarray
    obstacle: np.ndarray
    edge: np.ndarray

    def __post_init__(self) -> None:
        for name in ("crease", "obstacle", "edge"):
            a = np.asarray(getattr(self, name), float).reshape(-1, 3)
            object.__setattr__(self, name, readonly(a))

    @classmethod
    def none(cls) -> Targets:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))

    def counts(self) -> dict[str, int]:
        return {"crease": len(self.crease), "obstacle": len(self.obstacle), "edge": len(self.edge)}


def targets_from_samples(
    points: np.ndarray,
    regions: Sequence[str | None],
    creases: Sequence[str],
    obstacles: Sequence[str],
    edge_regions: Sequence[str] = (),
    outermost: float = 0.15,
) -> Targets:
    """:class:`Targets` from the surface points and regions that ``field`` queries returned.

    The edge is the points of the ``edge_regions`` (the band a station names along the scan's
    open boundary); where there are none, the ``outermost`` share of the points farthest from
    their centroid (horizontally): queries beyond the scanned surface return points on its
    border, so these lie on it or on the far side of the mapped patch, and an operator that
    drives toward them and on leaves what the camera saw."""
    p = np.asarray(points, float).reshape(-1, 3)
    names = np.array([r if r is not None else "" for r in regions], dtype=object)
    edge = np.isin(names, list(edge_regions))
    if not edge.any() and len(p):
        reach = np.linalg.norm(p[:, :2] - p[:, :2].mean(axis=0), axis=1)
        edge = reach >= np.quantile(reach, 1.0 - outermost)
    return Targets(
        crease=p[np.isin(names, list(creases))],
        obstacle=p[np.isin(names, list(obstacles))],
        edge=p[edge],
    )


class StressOperator:
    """The base of the operators: pacing (:data:`SEND_PERIOD` of the station's clock, at least
    every :data:`SEND_PERIOD_WALL` of the wall's) around :meth:`command`, which subclasses
    define. ``max_speed`` is the scenario's cap (m/s)."""

    name = ""

    def __init__(
        self, rng: np.random.Generator, seconds: float, max_speed: float, targets: Targets
    ) -> None:
        self.rng = rng
        self.seconds = float(seconds)
        self.max_speed = float(max_speed)
        self.targets = targets
        self._last_t = -math.inf
        self._last_wall = -math.inf
        self._stop_since: float | None = None

    def messages(self, t: float, state: Mapping[str, Any], wall: float) -> list[Message]:
        """What to send now (see the module docstring)."""
        if t - self._last_t < SEND_PERIOD and wall - self._last_wall < SEND_PERIOD_WALL:
            return []
        self._last_t, self._last_wall = t, wall
        return self.rearm(t, state) or self.command(t, state)

    def rearm(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        """What an operator does about a protective stop (latched until the deadman has been
        released and pressed again): after :data:`REARM_AFTER` s of a stop, release the deadman
        for :data:`REARM_RELEASE` s, then go on; [] when there is nothing to do."""
        if not state.get("protective_stop"):
            self._stop_since = None
            return []
        if self._stop_since is None:
            self._stop_since = t
        into = t - self._stop_since
        if into < REARM_AFTER:
            return []  # go on commanding: the stop holds anyway
        if into < REARM_AFTER + REARM_RELEASE:
            return [Send((0.0, 0.0, 0.0), enable=False)]
        self._stop_since = None
        return []

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        raise NotImplementedError


def _heading(angle: float, speed: float) -> Vec3:
    return (speed * math.cos(angle), speed * math.sin(angle), 0.0)


def _schedule(rng: np.random.Generator, seconds: float, low: float, high: float) -> np.ndarray:
    """Increasing times from 0 with gaps drawn in [low, high) until ``seconds`` is passed."""
    times = [0.0]
    while times[-1] <= seconds:
        times.append(times[-1] + float(rng.uniform(low, high)))
    return np.array(times)


class _Joystick:
    """Smooth random horizontal velocity (world, m/s) as a function of time: a first-order filter
    (time constant ``tau``) toward random targets in the disc of radius ``speed``, each held
    0.7–2 s; the velocity is tabulated every ``dt`` at construction."""

    def __init__(
        self, rng: np.random.Generator, seconds: float, speed: float, tau: float = 0.4
    ) -> None:
        self.dt = 0.01
        changes = _schedule(rng, seconds + 1.0, 0.7, 2.0)
        radius = speed * np.sqrt(rng.uniform(0.3, 1.0, len(changes)))
        angle = rng.uniform(0.0, 2 * math.pi, len(changes))
        goal = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        grid = np.arange(0.0, seconds + 1.0, self.dt)
        target = goal[np.searchsorted(changes, grid, side="right") - 1]
        a = self.dt / tau
        v = lfilter([a], [1.0, a - 1.0], target, axis=0)
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        self.v = readonly(v * np.minimum(1.0, speed / np.maximum(norm, 1e-12)))

    def __call__(self, t: float) -> Vec3:
        i = min(max(int(t / self.dt), 0), len(self.v) - 1)
        return (float(self.v[i, 0]), float(self.v[i, 1]), 0.0)


class RandomOperator(StressOperator):
    """The joystick of the module docstring."""

    name = "random"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.joystick = _Joystick(self.rng, self.seconds, min(JOYSTICK_SPEED, self.max_speed))
        starts = _schedule(self.rng, self.seconds, 3.0, 6.0)[1:]
        self.events = [(float(s), str(self.rng.choice(["silence", "deadman"]))) for s in starts]

    def event(self, t: float) -> str | None:
        for start, kind in self.events:
            if start <= t < start + 1.0:
                return kind
        return None

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        kind = self.event(t)
        if kind == "silence":
            return []
        if kind == "deadman":
            return [Send((0.0, 0.0, 0.0), enable=False)]
        return [Send(self.joystick(t))]


class PushOperator(StressOperator):
    """Push toward, into (and, for ``edge``, past) the nearest target points, then sweep along
    them: phases of 2–4 s pushing at 0.5–1.5× the cap and 1–2 s sweeping perpendicular to the
    push, assistance 0 and 1 in turn. Without targets it pushes in random directions."""

    kinds = ("crease", "obstacle", "edge")

    def __init__(self, kind: str, *args: Any) -> None:
        super().__init__(*args)
        self.name = kind
        self.points = getattr(self.targets, kind)
        if kind == "obstacle" and not len(self.points):  # no obstacle region: any forbidden one
            self.points = self.targets.crease
        ends = [0.0]
        self.phases: list[tuple[float, str, float, float]] = []  # start, kind, speed, assist
        k = 0
        while ends[-1] <= self.seconds:
            speed = self.max_speed * float(self.rng.choice([0.5, 1.0, 1.5]))
            self.phases.append((ends[-1], "push", speed, float(k % 2)))
            ends.append(ends[-1] + float(self.rng.uniform(2.0, 4.0)))
            self.phases.append((ends[-1], "sweep", 0.5 * self.max_speed, float(k % 2)))
            ends.append(ends[-1] + float(self.rng.uniform(1.0, 2.0)))
            k += 1
        self.choices = self.rng.integers(0, 8, len(self.phases))
        self.signs = self.rng.choice([-1.0, 1.0], len(self.phases))
        self.angles = self.rng.uniform(0.0, 2 * math.pi, len(self.phases))
        self._phase = -1
        self._direction = np.array([1.0, 0.0])
        self._goal: np.ndarray | None = None

    def _begin(self, i: int, p: np.ndarray) -> None:
        _start, kind, _, _ = self.phases[i]
        if kind == "sweep":
            d = self._direction
            self._direction = self.signs[i] * np.array([-d[1], d[0]])
            self._goal = None
            return
        if len(self.points):
            dist = np.linalg.norm(self.points[:, :2] - p[:2], axis=1)
            near = np.argsort(dist)[: max(1, min(8, len(dist)))]
            self._goal = self.points[near[int(self.choices[i]) % len(near)]]
            d = self._goal[:2] - p[:2]
            n = float(np.linalg.norm(d))
            if n > 1e-9:
                self._direction = d / n
        else:
            self._goal = None
            self._direction = np.array([math.cos(self.angles[i]), math.sin(self.angles[i])])

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        i = max(0, int(np.searchsorted([s for s, *_ in self.phases], t, side="right")) - 1)
        p = np.asarray(state.get("tool_position") or (0.0, 0.0, 0.0), float)
        if i != self._phase:
            self._phase = i
            self._begin(i, p)
        _, _, speed, assist = self.phases[i]
        if self._goal is not None and self.name != "edge":
            d = self._goal[:2] - p[:2]
            n = float(np.linalg.norm(d))
            if n > 0.003:  # closed loop until close, then on into it
                self._direction = d / n
        v = speed * self._direction
        return [Send((float(v[0]), float(v[1]), 0.0), assist=assist)]


class ReversalOperator(StressOperator):
    """Full-speed (the cap) reversals every 0.2–0.5 s along a direction renewed every 2 s."""

    name = "reversal"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.flips = _schedule(self.rng, self.seconds, 0.2, 0.5)
        self.angles = self.rng.uniform(0.0, 2 * math.pi, int(self.seconds / 2.0) + 2)

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        k = int(np.searchsorted(self.flips, t, side="right"))
        angle = float(self.angles[min(int(t / 2.0), len(self.angles) - 1)])
        return [Send(_heading(angle + math.pi * (k % 2), self.max_speed))]


#: Payloads the station must reject, with the reason it must count them under.
BAD_PAYLOADS: tuple[tuple[bytes, str], ...] = (
    (b"not json", "malformed"),
    (b"[1, 2, 3]", "malformed"),
    (b'{"seq": 1}', "missing_field"),
    (
        b'{"seq": "x", "stamp": 0, "linear": [0,0,0], "angular": [0,0,0], "frame": "world", '
        b'"enable": true}',
        "wrong_type",
    ),
    (
        b'{"seq": 1, "stamp": 0, "linear": [NaN,0,0], "angular": [0,0,0], "frame": "world", '
        b'"enable": true}',
        "non_finite",
    ),
    (
        b'{"seq": 1, "stamp": 0, "linear": [1e400,0,0], "angular": [0,0,0], "frame": "world", '
        b'"enable": true}',
        "non_finite",
    ),
    (
        b'{"seq": 1, "stamp": 0, "linear": [0,0,0], "angular": [0,0,0], "frame": "moon", '
        b'"enable": true}',
        "unknown_frame",
    ),
    (
        b'{"seq": 1, "stamp": 0, "linear": [0,0,0], "angular": [0,0,0], "frame": "world", '
        b'"enable": true, "assist": 7}',
        "out_of_range",
    ),
    (
        b'{"v": 2, "seq": 1, "stamp": 0, "linear": [0,0,0], "angular": [0,0,0], '
        b'"frame": "world", "enable": true}',
        "version",
    ),
    (
        b'{"seq": 1, "stamp": 0, "linear": [0,0,0], "angular": [0,0,0], "frame": "world", '
        b'"enable": true, "operator": "ros"}',
        "bad_operator",
    ),
    (
        json.dumps({"pad": "x" * MAX_PAYLOAD}).encode(),
        "too_large",
    ),
)


class OverCapOperator(StressOperator):
    """Segments of 0.5–1.5 s at 1×, 1.5×, 10×, 10³× and 10³⁰⁰× the cap (world or tool frame,
    horizontal, into or off the surface, with or without a spin), and a bad payload every
    0.3–0.7 s (:data:`BAD_PAYLOADS` in turn)."""

    name = "over_cap"
    factors = (1.0, 1.5, 10.0, 1e3, 1e300)

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.starts = _schedule(self.rng, self.seconds, 0.5, 1.5)
        n = len(self.starts)
        self.factor = self.rng.choice(self.factors, n)
        self.angle = self.rng.uniform(0.0, 2 * math.pi, n)
        self.vertical = self.rng.choice([0.0, 0.0, -1.0, 1.0], n)
        self.frame = self.rng.choice(["world", "world", "tool"], n)
        self.spin = self.rng.choice([0.0, 0.0, 10.0, 1e6], n)
        self.bad_times = _schedule(self.rng, self.seconds, 0.3, 0.7)[1:]
        self._bad = 0

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        out: list[Message] = []
        while self._bad < len(self.bad_times) and self.bad_times[self._bad] <= t:
            payload, reason = BAD_PAYLOADS[self._bad % len(BAD_PAYLOADS)]
            out.append(Raw(payload, reason))
            self._bad += 1
        i = max(0, int(np.searchsorted(self.starts, t, side="right")) - 1)
        s = self.max_speed * float(self.factor[i])
        a = float(self.angle[i])
        linear = (s * math.cos(a), s * math.sin(a), s * float(self.vertical[i]))
        spin = float(self.spin[i])
        out.append(Send(linear, frame=str(self.frame[i]), angular=(0.0, 0.0, spin)))  # type: ignore[arg-type]
        return out


class ToggleOperator(StressOperator):
    """The joystick's velocities with the deadman toggled at 2–20 Hz (a rate drawn every 2 s),
    a steady second in between now and then."""

    name = "toggle"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.joystick = _Joystick(self.rng, self.seconds, min(JOYSTICK_SPEED, self.max_speed))
        blocks = int(self.seconds / 2.0) + 2
        self.rates = self.rng.uniform(2.0, 20.0, blocks)
        self.steady = self.rng.uniform(size=blocks) < 0.25

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        b = min(int(t / 2.0), len(self.rates) - 1)
        enable = bool(self.steady[b]) or int(2.0 * t * float(self.rates[b])) % 2 == 0
        return [Send(self.joystick(t) if enable else (0.0, 0.0, 0.0), enable=enable)]


class SilenceOperator(StressOperator):
    """Full speed (the cap) for 0.5–2 s in a random direction, then 0.3–2 s of nothing."""

    name = "silence"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        ends, self.spans = 0.0, []
        while ends <= self.seconds:
            drive = float(self.rng.uniform(0.5, 2.0))
            quiet = float(self.rng.uniform(0.3, 2.0))
            self.spans.append((ends, ends + drive, float(self.rng.uniform(0.0, 2 * math.pi))))
            ends += drive + quiet

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        for start, stop, angle in self.spans:
            if start <= t < stop:
                return [Send(_heading(angle, self.max_speed))]
        return []


class LinkOperator(StressOperator):
    """The joystick's velocities over a bad link: send gaps of 0–150 ms of wall time, a burst
    of 20 commands every 2–4 s, a duplicated or out-of-order ``seq`` every 0.5–1.5 s, and a
    second operator commanding full speed every 1–2 s."""

    name = "link"

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.joystick = _Joystick(self.rng, self.seconds, min(JOYSTICK_SPEED, self.max_speed))
        self.gaps = self.rng.uniform(0.0, 0.15, 100_000)
        self.bursts = list(_schedule(self.rng, self.seconds, 2.0, 4.0)[1:])
        self.replays = list(_schedule(self.rng, self.seconds, 0.5, 1.5)[1:])
        self.intrusions = list(_schedule(self.rng, self.seconds, 1.0, 2.0)[1:])
        self.backs = self.rng.integers(0, 5, len(self.replays))
        self._next_wall = -math.inf
        self._gap = 0

    def messages(self, t: float, state: Mapping[str, Any], wall: float) -> list[Message]:
        if wall < self._next_wall:
            return []
        self._next_wall = wall + float(self.gaps[self._gap % len(self.gaps)])
        self._gap += 1
        return self.rearm(t, state) or self.command(t, state)

    def command(self, t: float, state: Mapping[str, Any]) -> list[Message]:
        out: list[Message] = [Send(self.joystick(t))]
        if self.bursts and self.bursts[0] <= t:
            self.bursts.pop(0)
            out += [Send(self.joystick(t)) for _ in range(19)]
        if self.replays and self.replays[0] <= t:
            self.replays.pop(0)
            out.append(Replay(int(self.backs[len(self.replays) % len(self.backs)])))
        if self.intrusions and self.intrusions[0] <= t:
            self.intrusions.pop(0)
            out.append(Intrude(_heading(float(self.rng.uniform(0, 2 * math.pi)), self.max_speed)))
        return out


_Factory = Callable[..., StressOperator]
OPERATORS: dict[str, _Factory] = {
    "random": RandomOperator,
    "crease": lambda *a: PushOperator("crease", *a),
    "obstacle": lambda *a: PushOperator("obstacle", *a),
    "edge": lambda *a: PushOperator("edge", *a),
    "reversal": ReversalOperator,
    "over_cap": OverCapOperator,
    "toggle": ToggleOperator,
    "silence": SilenceOperator,
    "link": LinkOperator,
}
#: The operators of ``--operators adversarial``.
ADVERSARIAL = tuple(name for name in OPERATORS if name != "random")


def parse_operators(text: str) -> tuple[str, ...]:
    """``random``, ``adversarial``, ``all`` or a comma-separated list of operator names;
    ValueError (one line) for anything else."""
    groups = {"random": ("random",), "adversarial": ADVERSARIAL, "all": tuple(OPERATORS)}
    names: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if part in groups:
            names.extend(groups[part])
        elif part in OPERATORS:
            names.append(part)
        else:
            raise ValueError(
                f"unknown operator {part!r} (use random, adversarial, all or names from "
                f"{', '.join(OPERATORS)})"
            )
    return tuple(dict.fromkeys(names))


def make_operator(
    name: str, rng: np.random.Generator, seconds: float, max_speed: float, targets: Targets
) -> StressOperator:
    """The operator ``name`` of :data:`OPERATORS`."""
    return OPERATORS[name](rng, seconds, max_speed, targets)
