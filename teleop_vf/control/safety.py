"""The station's safety configuration, apart from the motion control law (no pydrake).

Like a robot controller's safety configuration (monitored tool speed, force, joint limits and
workspace), the monitor checks what the arm measurably does against limits of its own, set
apart from the law's and the fixture's, and a violation makes a protective stop that stays
latched until the operator re-enables: releases the deadman (or the link goes silent) and
presses it again.

:class:`SafetyConfig` holds the limits; :class:`SafetyCheck` checks one sample of the measured
arm and the tool's place on the scanned surface against them (:meth:`SafetyCheck.violation`) and
advances the protective stop's state, a :class:`Latch`, by its rule (:meth:`SafetyCheck.step`):

- a violation latches a stop with its cause and counts it;
- the stop ends when the operator's enable has been seen off since the stop and is on again,
  and the measured speed and force are within the limits;
- a stop for a region or a joint limit ends in *recovery*: that check waits until the tool is
  out (the fixture's escape brings it out), so re-enabling does not stop it again at once;
- a region that a new field lays under the tool is not the arm's doing: recovery, no stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous

__all__ = ["CAUSES", "LATCH_SIZE", "ON_STOP", "Latch", "SafetyCheck", "SafetyConfig"]

#: Why a protective stop was made (``hold_reason`` on ``state``), in the order they are checked.
CAUSES = ("over_speed", "over_force", "joint_limit", "forbidden", "off_scan")

#: What a protective stop does: brake and hold the configuration the arm came to rest in.
#: (Retreating from a stop is not built: a config asking for it is refused.)
OnStop = Literal["hold"]
ON_STOP: tuple[OnStop, ...] = get_args(OnStop)


@dataclass(frozen=True)
class SafetyConfig:
    """The monitored limits (m, s, N, rad).

    ``max_speed`` bounds the measured tool-tip speed and ``max_force`` the measured contact
    force's magnitude. A joint may come no closer than ``joint_margin`` to a position limit nor
    move faster than ``joint_velocity_fraction`` of its velocity limit. ``forbidden``: the tool
    deeper than ``region_tolerance`` in a forbidden region (obstacles, creases); ``off_scan``:
    deeper than that in the band along the scan's edge, or farther than ``off_scan_distance``
    from the scanned surface. ``on_stop`` (:data:`ON_STOP`), ``brake_time`` (s: the joint
    setpoint's lag is let go over it, then the configuration is held) and ``period`` (s: how
    often it checks).
    """

    max_speed: float = 0.11
    max_force: float = 33.0
    joint_margin: float = 0.01
    joint_velocity_fraction: float = 1.0
    forbidden: bool = True
    off_scan: bool = True
    off_scan_distance: float = 0.035
    region_tolerance: float = 0.002
    on_stop: OnStop = "hold"
    brake_time: float = 0.03
    period: float = 0.002

    def __post_init__(self) -> None:
        for name in (
            "max_speed",
            "max_force",
            "joint_margin",
            "joint_velocity_fraction",
            "off_scan_distance",
            "region_tolerance",
            "brake_time",
            "period",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"SafetyConfig.{name} must be a finite number, got {v!r}")
            if v < 0 or (v == 0 and name in ("max_speed", "max_force", "period")):
                raise ValueError(f"SafetyConfig.{name} must be positive, got {v!r}")
        if self.on_stop not in ON_STOP:
            raise ValueError(
                f"SafetyConfig.on_stop must be one of {', '.join(ON_STOP)}, got {self.on_stop!r}"
                " (a retreat from a protective stop is not available)"
            )


@dataclass(frozen=True)
class Latch:
    """The monitor's state: ``stopped`` with its ``cause`` (index in :data:`CAUSES`, −1 none),
    whether the enable was ``seen_off`` since the stop, ``recovering`` (the region and joint
    checks wait until the tool is out) and the stops so far per cause (``counts``). As a
    vector (:meth:`to_vector`, :data:`LATCH_SIZE` entries) it is the monitor's state."""

    stopped: bool = False
    cause: int = -1
    seen_off: bool = False
    recovering: bool = False
    counts: tuple[int, ...] = field(default=(0,) * len(CAUSES))

    def to_vector(self) -> np.ndarray:
        return np.array(
            [float(self.stopped), float(self.cause), float(self.seen_off), float(self.recovering)]
            + [float(c) for c in self.counts]
        )

    @classmethod
    def from_vector(cls, x: np.ndarray) -> Latch:
        x = np.asarray(x, float)
        counts = tuple(int(c) for c in x[_COUNTS : _COUNTS + len(CAUSES)])
        return cls(bool(x[0] > 0.5), int(x[1]), bool(x[2] > 0.5), bool(x[3] > 0.5), counts)

    def stops(self) -> dict[str, int]:
        """The stops so far by cause (causes without one left out)."""
        return {c: n for c, n in zip(CAUSES, self.counts, strict=True) if n}


#: Entries of a latch vector: stopped, cause, seen off, recovering, then a count per cause.
_COUNTS = 4
LATCH_SIZE = _COUNTS + len(CAUSES)


class SafetyCheck:
    """The monitor's checks for one arm: ``config``'s limits with the arm's joint position
    limits ``lower``/``upper`` and velocity limits ``velocity_limit`` (n,). Compiled, as it runs
    every monitor period inside the simulation loop."""

    def __init__(
        self,
        config: SafetyConfig,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
    ) -> None:
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        velocity_limit = np.asarray(velocity_limit, float)
        if not lower.shape == upper.shape == velocity_limit.shape:
            raise ValueError("joint limits must all have the same length")
        self.config = config
        self._low = readonly_contiguous(lower + config.joint_margin)
        self._high = readonly_contiguous(upper - config.joint_margin)
        self._fast = readonly_contiguous(config.joint_velocity_fraction * velocity_limit)
        self._limits = readonly_contiguous(
            [
                config.max_speed**2,
                config.max_force**2,
                float(config.forbidden),
                float(config.off_scan),
            ]
        )

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The kernels' bounds: [max_speed², max_force², forbidden (0/1), off_scan (0/1)], and
        the joints' lower and upper bounds (with the margin) and speed bounds (read-only)."""
        return self._limits, self._low, self._high, self._fast

    def violation(
        self,
        tip_velocity: np.ndarray,
        contact_force: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        *,
        in_forbidden: bool = False,
        off_scan: bool = False,
        joints: bool = True,
    ) -> int:
        """The index in :data:`CAUSES` of the first limit this sample breaks, or −1.

        Non-finite measurements break the speed limit (nothing measured, nothing promised).
        ``in_forbidden``/``off_scan`` are where the monitor found the tool (each counts only if
        the config checks it); ``joints`` false skips the joint limits (a recovery from a
        joint-limit stop, while the arm is brought back)."""
        return _violation(
            self._limits,
            self._low,
            self._high,
            self._fast,
            *_measured(tip_velocity, contact_force, q, v),
            bool(in_forbidden),
            bool(off_scan),
            bool(joints),
        )

    def step(
        self,
        latch: np.ndarray,
        tip_velocity: np.ndarray,
        contact_force: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        *,
        in_forbidden: bool,
        off_scan: bool,
        enable: bool,
        new_field: bool = False,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """The latch vector after one check (the rule of the module docstring), into ``out``
        when given. ``enable`` is the operator's deadman as the station applies it (a silent
        link counts as off); ``new_field`` marks the first check on a new field."""
        out = np.empty(LATCH_SIZE) if out is None else out
        _latch_step(
            readonly_contiguous(latch, np.float64),
            self._limits,
            self._low,
            self._high,
            self._fast,
            *_measured(tip_velocity, contact_force, q, v),
            bool(in_forbidden),
            bool(off_scan),
            bool(enable),
            bool(new_field),
            out,
        )
        return out

    def latch(self, latch: Latch, *args, **kwargs) -> Latch:
        """:meth:`step` on a :class:`Latch`."""
        return Latch.from_vector(self.step(latch.to_vector(), *args, **kwargs))


def _measured(*signals: np.ndarray) -> tuple[np.ndarray, ...]:
    """The measured signals as the kernels read them: read-only, contiguous float64."""
    return tuple(readonly_contiguous(signal, np.float64) for signal in signals)


@numba.njit(cache=True)
def _violation(
    limits, low, high, fast, u, f, q, v, in_forbidden, off_scan, joints
):  # pragma: no cover
    """:meth:`SafetyCheck.violation`; ``limits`` = [max_speed², max_force², forbidden (0/1),
    off_scan (0/1)], ``low``/``high``/``fast`` the joint bounds with the margin and fraction."""
    if not u[0] * u[0] + u[1] * u[1] + u[2] * u[2] <= limits[0]:
        return 0
    if not f[0] * f[0] + f[1] * f[1] + f[2] * f[2] <= limits[1]:
        return 1
    if joints:
        for i in range(len(low)):
            if not (low[i] <= q[i] <= high[i] and abs(v[i]) <= fast[i]):
                return 2
    if limits[2] > 0.0 and in_forbidden:
        return 3
    if limits[3] > 0.0 and off_scan:
        return 4
    return -1


@numba.njit(cache=True)
def _latch_step(
    x, limits, low, high, fast, u, f, q, v, in_forbidden, off_scan, enable, new_field, out
):  # pragma: no cover
    """:meth:`SafetyCheck.step` into ``out`` (``x`` the latch vector before)."""
    for i in range(len(x)):
        out[i] = x[i]
    at_limit = False
    for i in range(len(low)):
        if not low[i] <= q[i] <= high[i]:
            at_limit = True
    in_region = (limits[2] > 0.0 and in_forbidden) or (limits[3] > 0.0 and off_scan)
    if x[0] > 0.5:  # stopped: re-armed by an enable cycle, with speed and force in limits
        seen_off = x[2] > 0.5 or not enable
        out[2] = 1.0 if seen_off else 0.0
        motion = _violation(limits, low, high, fast, u, f, q, v, False, False, False)
        if seen_off and enable and motion < 0:
            out[0], out[1], out[2] = 0.0, -1.0, 0.0
            out[3] = 1.0 if in_region or at_limit else 0.0
        return
    recovering = x[3] > 0.5 or (new_field and in_region)
    if recovering and not (in_region or at_limit):
        recovering = False
    out[3] = 1.0 if recovering else 0.0
    cause = _violation(
        limits,
        low,
        high,
        fast,
        u,
        f,
        q,
        v,
        in_forbidden and not recovering,
        off_scan and not recovering,
        not recovering,
    )
    if cause >= 0:
        out[0], out[1], out[2] = 1.0, float(cause), 0.0
        out[_COUNTS + cause] += 1.0
