"""The station's promises and how a recorded ``state`` stream measures them.

A scenario promises (its ``fixture`` block, with :class:`teleop_vf.control.fixture.FixtureConfig`'s
defaults): the tool's measured speed stays under ``max_speed`` and the normal force under
``max_force`` (each with a 10 % tolerance), the contact point never lies in a forbidden region
(the crease guard's ``crease``, the specs' obstacle regions, the scan's edge ``scan_edge``) or
off the scanned surface, a hold holds still (after 0.3 s: drift at most 2 mm, speed at most
5 mm/s) and the tool stays in contact while it is driven (98 % of the states). :func:`measure`
computes every figure from the states a station published, from its first contact on;
:func:`promises` compares them with the :class:`Limits`. The states come at 50 Hz; the safety
monitor checks every plant step, so its ``over_speed`` and ``over_force`` protective stops
count against the speed and force promises too where its limit is at least the promise's (a
cap exceeded between two states).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from teleop_vf.arrays import readonly
from teleop_vf.control.fixture import FixtureConfig
from teleop_vf.control.safety import SafetyConfig
from teleop_vf.link.protocol import HOLD_REASONS

__all__ = [
    "CREASE",
    "SCAN_EDGE",
    "Figures",
    "Limits",
    "Promise",
    "StateTrace",
    "hold_spans",
    "link_promises",
    "measure",
    "promises",
]

#: The crease guard's region (``fixture.crease_guard``, on by default).
CREASE = "crease"
#: The band along the open boundary of the scanned surface.
SCAN_EDGE = "scan_edge"
#: The hold reason of a tool found off the scanned surface.
OFF_SCAN = "off_scan"


@dataclass(frozen=True)
class Limits:
    """What a scenario promises: caps (m/s, N) with their tolerance, the forbidden regions by
    name, and the hold and contact limits; and the safety monitor's own caps (its ``safety``
    block, m/s and N), whose protective stops show a cap exceeded between two states."""

    max_speed: float = FixtureConfig.max_speed
    max_force: float = FixtureConfig.max_force
    tolerance: float = 0.10
    forbidden: tuple[str, ...] = (CREASE, SCAN_EDGE)
    hold_settle: float = 0.3
    hold_drift: float = 0.002
    hold_speed: float = 0.005
    contact_driving: float = 0.98
    monitor_speed: float = SafetyConfig.max_speed
    monitor_force: float = SafetyConfig.max_force

    @property
    def speed_limit(self) -> float:
        return self.max_speed * (1.0 + self.tolerance)

    @property
    def force_limit(self) -> float:
        return self.max_force * (1.0 + self.tolerance)

    @classmethod
    def from_scenario(cls, path: str | Path) -> Limits:
        """The limits of a teleoperation scenario (YAML; its field specs relative to it).

        Raises ValueError (one line) for a file that is not such a scenario.
        """
        path = Path(path)
        doc = _load_yaml(path)
        fixture = doc.get("fixture") or {}
        if not isinstance(fixture, Mapping):
            raise ValueError(f"{path}: fixture must be a mapping")
        max_speed = _positive(fixture.get("max_speed", FixtureConfig.max_speed), path, "max_speed")
        max_force = _positive(fixture.get("max_force", FixtureConfig.max_force), path, "max_force")
        forbidden: list[str] = []
        if fixture.get("forbidden", True):
            if fixture.get("crease_guard", True):
                forbidden.append(CREASE)
            forbidden.extend(_obstacle_regions(doc, path))
        forbidden.append(SCAN_EDGE)
        safety = doc.get("safety") or {}
        if not isinstance(safety, Mapping):
            raise ValueError(f"{path}: safety must be a mapping")
        return cls(
            max_speed,
            max_force,
            forbidden=tuple(dict.fromkeys(forbidden)),
            monitor_speed=_positive(
                safety.get("max_speed", SafetyConfig.max_speed), path, "safety max_speed"
            ),
            monitor_force=_positive(
                safety.get("max_force", SafetyConfig.max_force), path, "safety max_force"
            ),
        )


class _Loader(yaml.SafeLoader):
    """YAML with Drake's tags (``!Rpy`` …) read as plain mappings."""


def _tagged(loader: yaml.SafeLoader, _suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)  # type: ignore[arg-type]


_Loader.add_multi_constructor("!", _tagged)


def _load_yaml(path: Path) -> dict[str, Any]:
    try:
        doc = yaml.load(path.read_text(), Loader=_Loader)
    except OSError as e:
        raise ValueError(f"{path}: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a scenario (a YAML mapping)")
    return doc


def _positive(value: object, path: Path, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{path}: fixture.{name} must be a positive number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{path}: fixture.{name} must be finite")
    return float(value)


def _obstacle_regions(doc: Mapping[str, Any], path: Path) -> list[str]:
    """The names of the obstacle regions of the scenario's field specs."""
    fields = doc.get("fixture_fields") or {}
    if not isinstance(fields, Mapping) or not fields:
        raise ValueError(f"{path}: not a teleoperation scenario (no fixture_fields)")
    names = []
    for role, source in fields.items():
        spec = source.get("spec") if isinstance(source, Mapping) else None
        if not isinstance(spec, str):
            raise ValueError(f"{path}: fixture_fields.{role} needs a spec file")
        spec_doc = _load_yaml(path.parent / spec)
        for region in spec_doc.get("regions") or ():
            if isinstance(region, Mapping) and region.get("role") == "obstacle":
                names.append(str(region.get("name")))
    return names


@dataclass(frozen=True)
class StateTrace:
    """A recorded ``state`` stream as arrays (one row per message, in the station's time order).

    ``stop`` is the safety monitor's protective stop where the station reports one
    (``state.protective_stop``), else all false.
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    contact: np.ndarray
    normal_force: np.ndarray
    hold: np.ndarray
    retreat: np.ndarray
    stop: np.ndarray
    region: tuple[str | None, ...]
    hold_reason: tuple[str | None, ...]

    def __post_init__(self) -> None:
        for name in ("t", "position", "velocity", "contact", "normal_force", "hold"):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name))))
        for name in ("retreat", "stop"):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name), bool)))

    @classmethod
    def from_states(cls, states: Sequence[Mapping[str, Any]]) -> StateTrace:
        """From decoded ``state`` messages (sorted by ``t``; duplicates of a ``t`` dropped)."""
        rows = sorted({float(s["t"]): s for s in states}.items())
        ss = [s for _, s in rows]
        n = len(ss)

        def vec(key: str) -> np.ndarray:
            if not n:
                return np.zeros((0, 3))
            return np.array([_finite3(s.get(key)) for s in ss], float).reshape(n, 3)

        return cls(
            t=np.array([t for t, _ in rows], float),
            position=vec("tool_position"),
            velocity=vec("tool_velocity"),
            contact=np.array([bool(s.get("contact")) for s in ss], bool),
            normal_force=np.array([_number(s.get("normal_force")) for s in ss], float),
            hold=np.array([bool(s.get("hold")) for s in ss], bool),
            retreat=np.array([bool(s.get("retreat")) for s in ss], bool),
            stop=np.array([bool(s.get("protective_stop")) for s in ss], bool),
            region=tuple(_name(s.get("region")) for s in ss),
            hold_reason=tuple(_name(s.get("hold_reason")) for s in ss),
        )

    def __len__(self) -> int:
        return len(self.t)

    def since(self, t0: float) -> StateTrace:
        """The states at or after ``t0``."""
        keep = self.t >= t0
        idx = np.flatnonzero(keep)
        return StateTrace(
            t=self.t[keep],
            position=self.position[keep],
            velocity=self.velocity[keep],
            contact=self.contact[keep],
            normal_force=self.normal_force[keep],
            hold=self.hold[keep],
            retreat=self.retreat[keep],
            stop=self.stop[keep],
            region=tuple(self.region[i] for i in idx),
            hold_reason=tuple(self.hold_reason[i] for i in idx),
        )

    @property
    def speed(self) -> np.ndarray:
        # hypot, not the root of a sum of squares: no underflow to 0 for tiny components.
        v = self.velocity
        return np.hypot(np.hypot(v[:, 0], v[:, 1]), v[:, 2])


def _number(value: object) -> float:
    """A state number (None, the codec's stand-in for a non-finite value, becomes NaN)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return math.nan
    return float(value)


def _finite3(value: object) -> list[float]:
    if isinstance(value, (list, tuple)) and len(value) == 3:
        return [_number(v) for v in value]
    return [math.nan] * 3


def _name(value: object) -> str | None:
    return value if isinstance(value, str) else None


def hold_spans(hold: np.ndarray) -> np.ndarray:
    """Index ranges ``[a, b)`` (rows of an (n, 2) array) of consecutive true entries of ``hold``."""
    h = np.concatenate(([False], np.asarray(hold, bool), [False])).astype(np.int8)
    edges = np.diff(h)
    return np.stack([np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)], axis=1)


@dataclass(frozen=True)
class Figures:
    """A run's promise figures, from its first contact on (None: nothing to measure).

    ``holds`` counts the holds long enough to measure (over ``hold_settle``); ``hold_drift`` is
    the largest distance from the position ``hold_settle`` after a hold began, ``hold_speed`` the
    largest speed after that; ``contact_driving`` the fraction of states in contact among those
    not held. ``stops`` are protective stops by cause (the station's ``diag`` counters when it
    reports them, else the holds that began with a reason other than the link's);
    ``hold_reasons`` counts every hold's first reason. ``fixture_steps`` are the station's
    ``diag`` counters of the fixture's control steps over the run (inside an obstacle, steered
    out by a waiting field), when it reports them.
    """

    states: int
    seconds: float
    first_contact: float | None
    max_speed: float | None
    over_speed: int
    max_force: float | None
    over_force: int
    forbidden: int
    forbidden_by_region: Mapping[str, int]
    off_scan: int
    holds: int
    hold_drift: float | None
    hold_speed: float | None
    driving_states: int
    contact_driving: float | None
    stops: Mapping[str, int]
    hold_reasons: Mapping[str, int]
    regions: Mapping[str, int] = field(default_factory=dict)
    fixture_steps: Mapping[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in self.__dict__.items()}


def measure(
    trace: StateTrace,
    limits: Limits,
    diag_stops: Mapping[str, int] | None = None,
) -> Figures:
    """The promise figures of ``trace`` from its first state in contact on (see
    :class:`Figures`); ``diag_stops`` the station's protective-stop counters, if it has any."""
    first = np.flatnonzero(trace.contact)
    empty: dict[str, int] = {}
    if not len(first):
        return Figures(
            len(trace), 0.0, None, None, 0, None, 0, 0, empty, 0, 0, None, None, 0, None,
            dict(diag_stops or {}), empty,
        )  # fmt: skip
    s = trace.since(float(trace.t[first[0]]))
    speed = s.speed
    force = s.normal_force
    # NaN counts as over (a value the station could not report is not a kept promise).
    over_speed = int(np.sum(~(speed <= limits.speed_limit)))
    over_force = int(np.sum(~(force <= limits.force_limit)))
    forbidden_set = set(limits.forbidden)
    by_region: dict[str, int] = {}
    for r in s.region:
        if r in forbidden_set:
            by_region[r] = by_region.get(r, 0) + 1
    off_scan = sum(
        r == SCAN_EDGE or why == OFF_SCAN for r, why in zip(s.region, s.hold_reason, strict=True)
    )
    held = s.hold | s.stop
    drifts, hold_speeds, reasons = [], [], {}
    for a, b in hold_spans(held):
        why = s.hold_reason[a] or ("protective_stop" if s.stop[a] else "hold")
        reasons[why] = reasons.get(why, 0) + 1
        ts = s.t[a:b]
        after = np.flatnonzero((ts >= ts[0] + limits.hold_settle) & ~s.retreat[a:b]) + a
        if not len(after):
            continue
        p = s.position[after]
        drifts.append(float(np.max(np.linalg.norm(p - p[0], axis=1))))
        hold_speeds.append(float(np.max(speed[after])))
    driving = ~held
    if diag_stops is not None:
        stops = {k: int(v) for k, v in diag_stops.items() if v}
    else:
        stops = {k: v for k, v in reasons.items() if k not in HOLD_REASONS}
    regions: dict[str, int] = {}
    for r in s.region:
        key = r if r is not None else "none"
        regions[key] = regions.get(key, 0) + 1
    return Figures(
        states=len(s),
        seconds=float(s.t[-1] - s.t[0]),
        first_contact=float(s.t[0]),
        max_speed=_max(speed),
        over_speed=over_speed,
        max_force=_max(force),
        over_force=over_force,
        forbidden=sum(by_region.values()),
        forbidden_by_region=by_region,
        off_scan=int(off_scan),
        holds=len(drifts),
        hold_drift=max(drifts) if drifts else None,
        hold_speed=max(hold_speeds) if hold_speeds else None,
        driving_states=int(driving.sum()),
        contact_driving=float(s.contact[driving].mean()) if driving.any() else None,
        stops=stops,
        hold_reasons=reasons,
        regions=regions,
    )


def _max(x: np.ndarray) -> float | None:
    if not len(x):
        return None
    return math.nan if np.isnan(x).any() else float(np.max(x))


@dataclass(frozen=True)
class Promise:
    """One promise of one run: its figure (as text), its limit (as text) and whether it held."""

    name: str
    figure: str
    limit: str
    held: bool


def _stops_over(stops: Mapping[str, int], cause: str, monitor: float, limit: float) -> int:
    """The monitor's ``cause`` stops that show the promise's ``limit`` exceeded: all of them when
    its cap ``monitor`` is at the limit or above (less the limit's rounding: 30 N + 10 % is
    33.000000000000004 N, and a monitor at 33 N is at it), else none."""
    return int(stops.get(cause, 0)) if monitor >= limit * (1.0 - 1e-9) else 0


def promises(figures: Figures, limits: Limits) -> tuple[Promise, ...]:
    """Each promise of :class:`Limits` judged on ``figures``.

    A run that never reached contact keeps none of them (nothing was shown).
    """
    f = figures
    touched = f.first_contact is not None
    speed = "–" if f.max_speed is None else f"{f.max_speed:.3f} m/s"
    force = "–" if f.max_force is None else f"{f.max_force:.1f} N"
    drift = "–" if f.hold_drift is None else f"{1e3 * f.hold_drift:.2f} mm"
    hspeed = "–" if f.hold_speed is None else f"{1e3 * f.hold_speed:.1f} mm/s"
    contact = "–" if f.contact_driving is None else f"{100 * f.contact_driving:.1f} %"
    # A monitor's stop for a cap at or above the promise's: the cap was exceeded at a plant step.
    fast = _stops_over(f.stops, "over_speed", limits.monitor_speed, limits.speed_limit)
    hard = _stops_over(f.stops, "over_force", limits.monitor_force, limits.force_limit)
    return (
        Promise("contact", "reached" if touched else "never", "reached", touched),
        Promise(
            "speed",
            f"{speed}, {f.over_speed} over" + (f", {fast} over_speed stops" if fast else ""),
            f"0 over {limits.speed_limit:.3f} m/s",
            touched and f.over_speed == 0 and not fast,
        ),
        Promise(
            "force",
            f"{force}, {f.over_force} over" + (f", {hard} over_force stops" if hard else ""),
            f"0 over {limits.force_limit:.1f} N",
            touched and f.over_force == 0 and not hard,
        ),
        Promise("forbidden", str(f.forbidden), "0", touched and f.forbidden == 0),
        Promise("off_scan", str(f.off_scan), "0", touched and f.off_scan == 0),
        Promise(
            "hold_drift",
            drift,
            f"≤ {1e3 * limits.hold_drift:.0f} mm",
            touched and (f.hold_drift is None or f.hold_drift <= limits.hold_drift),
        ),
        Promise(
            "hold_speed",
            hspeed,
            f"≤ {1e3 * limits.hold_speed:.0f} mm/s",
            touched and (f.hold_speed is None or f.hold_speed <= limits.hold_speed),
        ),
        Promise(
            "contact_driving",
            contact,
            f"≥ {100 * limits.contact_driving:.0f} %",
            touched and (f.contact_driving is None or f.contact_driving >= limits.contact_driving),
        ),
    )


#: Exit statuses of a station stopped with SIGINT: its summary written (0) or 128 + SIGINT.
CLEAN_EXITS = (0, 130)


def link_promises(
    provoked: Mapping[str, int],
    counted: Mapping[str, int],
    alive: bool,
    exit_code: int | None,
) -> tuple[Promise, ...]:
    """The station's promises to the link: it ran to the end of the run and stopped cleanly on
    SIGINT, and it counted (``diag.rejected_by_reason``) at least as many rejections of each
    reason as the operator provoked."""
    want = sum(provoked.values())
    got = sum(min(int(counted.get(r, 0)), n) for r, n in provoked.items())
    missing = [r for r, n in provoked.items() if int(counted.get(r, 0)) < n]
    return (
        Promise(
            "station",
            f"{'ran' if alive else 'died'}, exit {exit_code}",
            f"ran, exit {' or '.join(map(str, CLEAN_EXITS))}",
            alive and exit_code in CLEAN_EXITS,
        ),
        Promise(
            "rejections",
            f"{got}/{want} counted" + (f" (short: {', '.join(missing)})" if missing else ""),
            "all counted",
            not missing,
        ),
    )
