"""The station's safety configuration, apart from the motion control law (no pydrake).

Like a robot controller's safety configuration (monitored tool speed, force, joint limits and
workspace), the monitor checks what the arm measurably does against limits of its own, set
apart from the law's and the fixture's, and a violation makes a protective stop that stays
latched until the operator re-enables: releases the deadman (or the link goes silent) and
presses it again.

:class:`SafetyConfig` holds the limits; :func:`violation` checks one sample of the measured arm
and the tool's place on the scanned surface against them; :class:`Latch` is the protective
stop's state and :meth:`Latch.step` its rule:

- a violation latches a stop with its cause and counts it;
- the stop ends when the operator's enable has been seen off since the stop and is on again,
  and the measured speed and force are within the limits;
- a stop for a region or a joint limit ends in *recovery*: that check waits until the tool is
  out (the fixture's escape brings it out), so re-enabling does not stop it again at once;
- a region that a new field lays under the tool is not the arm's doing: recovery, no stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal, get_args

import numpy as np

__all__ = ["CAUSES", "ON_STOP", "Latch", "SafetyConfig", "violation"]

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


def violation(
    config: SafetyConfig,
    tip_velocity: np.ndarray,
    contact_force: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    velocity_limit: np.ndarray,
    *,
    in_forbidden: bool = False,
    off_scan: bool = False,
    joints: bool = True,
) -> int:
    """The index in :data:`CAUSES` of the first limit this sample breaks, or −1.

    Non-finite measurements break the speed limit (nothing measured, nothing promised).
    ``in_forbidden``/``off_scan`` are where the monitor found the tool (each counts only if
    ``config`` checks it); ``joints`` false skips the joint limits (a recovery from a
    joint-limit stop, while the arm is brought back)."""
    u = np.asarray(tip_velocity, float)
    if not math.sqrt(float(u @ u)) <= config.max_speed:
        return 0
    f = np.asarray(contact_force, float)
    if not math.sqrt(float(f @ f)) <= config.max_force:
        return 1
    if joints:
        m = config.joint_margin
        q, v = np.asarray(q, float), np.asarray(v, float)
        inside = np.all(q >= lower + m) and np.all(q <= upper - m)
        slow = np.all(np.abs(v) <= config.joint_velocity_fraction * velocity_limit)
        if not (inside and slow):
            return 2
    if config.forbidden and in_forbidden:
        return 3
    if config.off_scan and off_scan:
        return 4
    return -1


@dataclass(frozen=True)
class Latch:
    """The monitor's state: ``stopped`` with its ``cause`` (index in :data:`CAUSES`, −1 none),
    whether the enable was ``seen_off`` since the stop, ``recovering`` (the region and joint
    checks wait until the tool is out) and the stops so far per cause (``counts``)."""

    stopped: bool = False
    cause: int = -1
    seen_off: bool = False
    recovering: bool = False
    counts: tuple[int, ...] = field(default=(0,) * len(CAUSES))

    #: Entries of :meth:`to_vector`.
    SIZE = 4 + len(CAUSES)

    def to_vector(self) -> np.ndarray:
        return np.array(
            [float(self.stopped), float(self.cause), float(self.seen_off), float(self.recovering)]
            + [float(c) for c in self.counts]
        )

    @classmethod
    def from_vector(cls, x: np.ndarray) -> Latch:
        x = np.asarray(x, float)
        return cls(
            bool(x[0] > 0.5),
            int(x[1]),
            bool(x[2] > 0.5),
            bool(x[3] > 0.5),
            tuple(int(c) for c in x[4 : 4 + len(CAUSES)]),
        )

    def stops(self) -> dict[str, int]:
        """The stops so far by cause (causes without one left out)."""
        return {c: n for c, n in zip(CAUSES, self.counts, strict=True) if n}

    def step(
        self,
        config: SafetyConfig,
        tip_velocity: np.ndarray,
        contact_force: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
        *,
        in_forbidden: bool,
        off_scan: bool,
        enable: bool,
        new_field: bool = False,
    ) -> Latch:
        """The latch after one check (the rule of the module docstring). ``enable`` is the
        operator's deadman as the station applies it (a silent link counts as off);
        ``new_field`` marks the first check on a new field."""
        arm = (tip_velocity, contact_force, q, v, lower, upper, velocity_limit)
        m = config.joint_margin
        at_limit = not (np.all(q >= lower + m) and np.all(q <= upper - m))
        in_region = (config.forbidden and in_forbidden) or (config.off_scan and off_scan)
        if self.stopped:
            seen_off = self.seen_off or not enable
            if seen_off and enable and violation(config, *arm, joints=False) < 0:
                return replace(
                    self, stopped=False, cause=-1, seen_off=False, recovering=in_region or at_limit
                )
            return replace(self, seen_off=seen_off)
        recovering = self.recovering or (new_field and in_region)
        if recovering and not (in_region or at_limit):
            recovering = False
        cause = violation(
            config,
            *arm,
            in_forbidden=in_forbidden and not recovering,
            off_scan=off_scan and not recovering,
            joints=not recovering,
        )
        if cause < 0:
            return replace(self, recovering=recovering)
        counts = list(self.counts)
        counts[cause] += 1
        return Latch(True, cause, False, recovering, tuple(counts))
