"""The station's admission of operator commands (:class:`CommandGate`): one operator in charge,
fresh ordered commands, velocities clipped to the limits, and why the station holds."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

from teleop_vf.link.protocol import RESERVED_OPERATORS, Command, Vec3, operator_id


def _norm(v: Sequence[float]) -> float:
    return math.hypot(*v)


def clip_norm(v: Vec3, limit: float) -> Vec3:
    """``v`` scaled down, direction kept, so its norm never exceeds ``limit`` (even by rounding)."""
    peak = max(abs(x) for x in v)
    if peak == 0.0:
        return v
    unit = tuple(x / peak for x in v)  # avoids overflow of the norm of huge vectors
    n = _norm(unit)
    if peak * n <= limit:
        return v
    scale = limit / n
    out = tuple(x * scale for x in unit)
    while _norm(out) > limit:
        scale = math.nextafter(scale, 0.0)
        out = tuple(x * scale for x in unit)
    return out  # type: ignore[return-value]


def _positive(value: float, name: str, allow_zero: bool = False) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(
            f"{name} must be a finite {'non-negative' if allow_zero else 'positive'} number, got {value}"
        )
    return value


class CommandGate:
    """Which command the station applies: one operator in charge, fresh ordered commands, limits.

    Pure and deterministic: every call takes the receiver's clock ``now`` (seconds) and, where
    the receiver's clock is not the wall's (a simulation's), the wall clock ``wall`` too: a
    command times out when it is older than ``timeout`` on either, so a silent operator is held
    within ``timeout`` of wall-clock time however slowly the simulation runs, and the tool never
    moves longer than ``timeout`` of the station's time on a stale command. The operator
    in charge is the first one accepted; another may take over only once it is lost — after
    :meth:`release`, or when ``operator_alive`` reports it gone. Operators without a liveliness
    token (``ros``, ``anonymous``) are also considered lost once their commands time out.
    Sequence numbers must increase per operator; a released operator may restart from 0.
    """

    def __init__(self, linear_limit: float, angular_limit: float, timeout: float = 0.2) -> None:
        self.linear_limit = _positive(linear_limit, "linear_limit", allow_zero=True)
        self.angular_limit = _positive(angular_limit, "angular_limit", allow_zero=True)
        self.timeout = _positive(timeout, "timeout")
        self._in_charge: str | None = None
        self._latest: Command | None = None
        self._latest_time = -math.inf
        self._latest_wall = -math.inf
        self._lost = False
        self._last_seq: dict[str, int] = {}
        self._accepted = 0
        self._rejected: dict[str, int] = {}

    @property
    def in_charge(self) -> str | None:
        """The id of the operator in charge, or None."""
        return self._in_charge

    def reject(self, reason: str) -> None:
        """Count one rejected message (the decoder's :class:`Rejected` reasons go here too)."""
        self._rejected[reason] = self._rejected.get(reason, 0) + 1

    def release(self, operator: str) -> None:
        """The operator is gone (liveliness lost): if in charge, hold and let another take over."""
        self._last_seq.pop(operator, None)
        if operator == self._in_charge:
            self._in_charge = None
            self._latest = None
            self._latest_time = -math.inf
            self._latest_wall = -math.inf
            self._lost = True

    def _stale(self, now: float, wall: float | None) -> bool:
        """Whether the newest command is older than the timeout on either clock."""
        if now - self._latest_time > self.timeout:
            return True
        seen = math.isfinite(self._latest_wall)  # the command came with a wall time
        return wall is not None and seen and wall - self._latest_wall > self.timeout

    def _holder_lost(
        self, now: float, operator_alive: Callable[[str], bool] | None, wall: float | None
    ) -> bool:
        holder = self._in_charge
        if holder is None:
            return False
        if holder in RESERVED_OPERATORS:
            return self._stale(now, wall)
        return operator_alive is not None and not operator_alive(holder)

    def _admit(
        self,
        cmd: Command,
        now: float,
        operator_alive: Callable[[str], bool] | None,
        wall: float | None,
    ) -> str | None:
        """The rejection reason of ``cmd``, or None if it may be applied."""
        values = (cmd.stamp, *cmd.linear, *cmd.angular)
        if not all(math.isfinite(v) for v in values):
            return "non_finite"
        op = operator_id(cmd)
        if self._in_charge not in (None, op) and self._holder_lost(now, operator_alive, wall):
            self.release(self._in_charge)  # type: ignore[arg-type]
        if self._in_charge not in (None, op):
            return "not_in_charge"
        if cmd.seq <= self._last_seq.get(op, -1):
            return "stale_seq"
        return None

    def offer(
        self,
        cmd: Command,
        now: float,
        operator_alive: Callable[[str], bool] | None = None,
        wall: float | None = None,
    ) -> Command | None:
        """Admit ``cmd`` received at ``now`` (and ``wall``): the clipped command if accepted,
        else None."""
        reason = self._admit(cmd, now, operator_alive, wall)
        if reason is not None:
            self.reject(reason)
            return None
        op = operator_id(cmd)
        clipped = dataclasses.replace(
            cmd,
            linear=clip_norm(cmd.linear, self.linear_limit),
            angular=clip_norm(cmd.angular, self.angular_limit),
        )
        self._in_charge, self._latest, self._latest_time = op, clipped, now
        self._latest_wall = -math.inf if wall is None else wall
        self._last_seq[op] = cmd.seq
        self._lost = False
        self._accepted += 1
        return clipped

    def active(self, now: float, wall: float | None = None) -> tuple[Command | None, str | None]:
        """The command to apply at ``now`` (and ``wall``) and None, or None and a reason from
        :data:`HOLD_REASONS`."""
        if self._latest is None:
            return None, "operator_lost" if self._lost else "no_command"
        if self._stale(now, wall):
            return None, "timeout"
        if not self._latest.enable:
            return None, "deadman"
        return self._latest, None

    def stats(self) -> dict[str, Any]:
        """Counters for the ``diag`` message."""
        return {
            "accepted": self._accepted,
            "rejected": sum(self._rejected.values()),
            "rejected_by_reason": dict(self._rejected),
            "operator": self._in_charge,
        }
