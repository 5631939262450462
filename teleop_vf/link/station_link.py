"""The station's end of the operator link (no Drake): :class:`StationLink` receives commands,
admits them through a :class:`~teleop_vf.link.gate.CommandGate`, watches operator liveliness,
publishes state, feedback and diagnostics and answers the ``config`` and ``field`` queries.
Sessions are :mod:`teleop_vf.link.session`; the operator's end is :mod:`teleop_vf.link.client`.

Everything received is read from ring channels with ``try_recv()``, never from callbacks: pydrake
holds the GIL inside ``Simulator.AdvanceTo``, so a Python callback would starve, and a starved
callback stalls the zenoh thread that runs it. The station therefore does all its link work,
queries included, inside :meth:`StationLink.poll`, which the simulation calls periodically.

Flooding: a ring channel keeps only its newest ``capacity`` messages and drops older ones, so one
poll decodes at most ``capacity`` commands per key (JSON and ROS Twist) whatever the sender's
rate; between polls the newest commands win. A flood of 10,000 messages per second costs each
poll one ring's worth of decoding (64 by default), not 10,000.

Queries are answered only while the station polls: a station that is not polling (not yet
simulating) lets them time out. Publishers are not ``express``: zenoh queues two batches per
priority and drops after 1 ms when they are full, so one-message batches lost bursts of commands
on a loaded machine, while batched delivery measured just as fast on loopback.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from teleop_vf.link.gate import CommandGate
from teleop_vf.link.protocol import (
    MAX_PAYLOAD,
    Command,
    Keys,
    Rejected,
    decode_command,
    decode_point_params,
    decode_twist_cdr,
    encode_diag,
    encode_feedback,
    encode_json,
    encode_state,
    operator_id,
)
from teleop_vf.link.session import _drain, zenoh_error_line
from teleop_vf.logs import RateLimitedLog

__all__ = ["DEFAULT_CAPACITY", "StationLink"]

logger = logging.getLogger(__name__)

DEFAULT_CAPACITY = 64  # ring capacity of the station's command subscribers
QUERY_CAPACITY = (
    16  # pending queries kept per queryable; older ones are dropped (querier times out)
)
QUERIES_PER_POLL = 8
#: Wall-clock seconds over which ``diag.realtime_factor`` is measured.
REALTIME_WINDOW = 2.0  # queries answered per queryable and poll


def _count(counter: dict[str, int], key: str, n: int = 1) -> None:
    counter[key] = counter.get(key, 0) + n


# ------------------------------------------------------------------------------------------
# The station's end


class StationLink:
    """The station's end of the link over an open ``session`` (which it does not close).

    Receives JSON commands on ``keys.cmd`` and, if ``ros_twist``, ROS 2 Twists (CDR) on
    ``keys.ros_twist``; admits them through a :class:`CommandGate` with the given limits; declares
    the liveliness token ``alive/station`` and releases an operator whose token disappears;
    publishes ``state``, ``feedback`` and ``diag``; answers ``config`` with the ``config`` document
    and ``field?x=..;y=..;z=..`` with ``field(x, y, z)`` (a JSON-ready mapping), both from
    :meth:`poll`. An operator that never declared a token counts as present while its commands
    keep arriving within the gate's timeout. Use it from one thread (the simulation's).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys | None = None,
        *,
        config: Mapping[str, Any] | None = None,
        field: Callable[[float, float, float], Mapping[str, Any]] | None = None,
        linear_limit: float = 0.1,
        angular_limit: float = 0.5,
        timeout: float = 0.2,
        capacity: int = DEFAULT_CAPACITY,
        ros_twist: bool = True,
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if type(capacity) is not int or not 1 <= capacity <= 4096:
            raise ValueError(f"capacity must be an integer in 1-4096, got {capacity!r}")
        self.keys = keys or Keys()
        self.capacity = capacity
        self.gate = CommandGate(linear_limit, angular_limit, timeout)
        self._field = field
        self._config_payload = encode_json(config or {})
        self._log = RateLimitedLog(logger)
        self._alive: set[str] = set()
        self._tokens_seen: set[str] = set()
        self._last_heard: dict[str, float] = {}
        self._ros_seq = 0
        self._now = -math.inf
        self._wall_clock = wall_clock
        self._wall = -math.inf
        # (station time, wall time) of the polls of the last few seconds, for the real-time factor.
        self._clocks: collections.deque[tuple[float, float]] = collections.deque()
        self._polls = 0
        self._max_drained = 0
        self._received = {"cmd": 0, "ros": 0}
        # Wall-clock age of accepted JSON commands when polled (stamp → applied), last 1000.
        self._latency: collections.deque[float] = collections.deque(maxlen=1000)
        self._queries = {"config": 0, "field": 0}
        self._query_errors: dict[str, int] = {}
        self._published = {"state": 0, "feedback": 0, "diag": 0}
        self._hold: str | None = "no_command"
        # What the station beyond the link adds to ``diag`` (set_diag), e.g. protective stops.
        self._station_diag: dict[str, Any] = {}
        self._closed = False
        k = self.keys
        ring = zenoh.handlers.RingChannel
        self._cmd_sub = session.declare_subscriber(k.cmd, ring(capacity))
        self._ros_sub = (
            session.declare_subscriber(k.ros_twist, ring(capacity)) if ros_twist else None
        )
        liveliness = session.liveliness()
        self._alive_sub = liveliness.declare_subscriber(
            k.alive_operators, ring(capacity), history=True
        )
        self._config_q = session.declare_queryable(k.config, ring(QUERY_CAPACITY))
        self._field_q = session.declare_queryable(k.field, ring(QUERY_CAPACITY))
        # Not express: zenoh queues 2 batches per priority and drops after 1 ms when they are
        # full, so one-message express batches lose bursts on a loaded machine; batched
        # messages measured just as fast on loopback.
        self._state_pub = session.declare_publisher(k.state)
        self._feedback_pub = session.declare_publisher(k.feedback)
        self._diag_pub = session.declare_publisher(k.diag)
        self._token = liveliness.declare_token(k.alive_station)

    # -- receiving

    def poll(self, now: float) -> tuple[Command | None, str | None]:
        """Drain what arrived since the last poll and return ``gate.active(now, wall)``.

        Non-blocking; an empty poll only checks five channels. ``now`` is the station's clock
        (seconds; a simulation's time), ``wall`` the wall clock read here: the gate's timeout
        holds on both (see :class:`~teleop_vf.link.gate.CommandGate`).
        """
        self._now = now
        self._wall = wall = self._wall_clock()
        self._clocks.append((now, wall))
        while len(self._clocks) > 2 and wall - self._clocks[1][1] >= REALTIME_WINDOW:
            self._clocks.popleft()
        self._polls += 1
        drained = 0
        for sample in _drain(self._cmd_sub, self.capacity):
            drained += 1
            self._received["cmd"] += 1
            self._offer(sample, now, wall, "json")
        if self._ros_sub is not None:
            for sample in _drain(self._ros_sub, self.capacity):
                drained += 1
                self._received["ros"] += 1
                self._offer(sample, now, wall, "ros")
        self._max_drained = max(self._max_drained, drained)
        for sample in _drain(self._alive_sub, self.capacity):
            self._liveliness(sample)
        self.serve_queries()
        active, hold = self.gate.active(now, wall)
        self._hold = hold
        return active, hold

    def _offer(self, sample: zenoh.Sample, now: float, wall: float, source: str) -> None:
        payload = sample.payload
        try:
            if len(payload) > MAX_PAYLOAD:
                raise Rejected("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD}")
            data = payload.to_bytes()
            if source == "ros":
                cmd = decode_twist_cdr(data, seq=self._ros_seq, stamp=now)
                self._ros_seq += 1
            else:
                cmd = decode_command(data)
        except Rejected as exc:
            self.gate.reject(exc.reason)
            self._log.log(exc.reason, "rejected %s command on %s: %s", source, sample.key_expr, exc)
            return
        op = operator_id(cmd)
        self._last_heard[op] = now
        accepted = self.gate.offer(cmd, now, self._operator_alive, wall)
        if accepted is not None and source == "json":
            self._latency.append(time.time() - cmd.stamp)
        if accepted is None:
            reason = "not_in_charge" if self.gate.in_charge not in (None, op) else "stale_seq"
            self._log.log(reason, "dropped command seq %d from %s", cmd.seq, op, level=logging.INFO)

    def _operator_alive(self, op: str) -> bool:
        if op in self._alive:
            return True
        if op in self._tokens_seen:
            return False  # its token was seen and is gone
        return self._now - self._last_heard.get(op, -math.inf) <= self.gate.timeout

    def _liveliness(self, sample: zenoh.Sample) -> None:
        op = self.keys.operator_of(str(sample.key_expr))
        if op is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.add(op)
            self._tokens_seen.add(op)
            logger.info("operator %s present", op)
        else:
            self._alive.discard(op)
            was_in_charge = self.gate.in_charge == op
            self.gate.release(op)
            logger.log(
                logging.WARNING if was_in_charge else logging.INFO,
                "operator %s gone%s",
                op,
                " while in charge: holding" if was_in_charge else "",
            )

    # -- queries

    def serve_queries(self, limit: int = QUERIES_PER_POLL) -> int:
        """Answer up to ``limit`` pending queries of each queryable; the number answered."""
        served = 0
        for query in _drain(self._config_q, limit):
            self._queries["config"] += 1
            self._reply(query, self.keys.config, lambda _q: self._config_payload)
            served += 1
        for query in _drain(self._field_q, limit):
            self._queries["field"] += 1
            self._reply(query, self.keys.field, self._field_reply)
            served += 1
        return served

    def _field_reply(self, query: zenoh.Query) -> bytes:
        point = decode_point_params(str(query.parameters))
        if self._field is None:
            raise Rejected("unavailable", "this station has no field")
        try:
            return encode_json(self._field(*point))
        except Exception as exc:  # the user's function: report, never break the poll
            raise Rejected("field_failed", f"{type(exc).__name__}: {exc}") from None

    def _reply(self, query: zenoh.Query, key: str, answer: Callable[[zenoh.Query], bytes]) -> None:
        try:
            try:
                query.reply(key, answer(query))
            except Rejected as exc:
                _count(self._query_errors, exc.reason)
                self._log.log(f"query:{exc.reason}", "query %s failed: %s", query.selector, exc)
                query.reply_err(encode_json({"error": exc.reason, "detail": exc.detail}))
            finally:
                query.drop()  # send the final reply now, not when garbage-collected
        except zenoh.ZError as exc:  # the querier went away or timed out
            _count(self._query_errors, "reply_failed")
            self._log.log(
                "query:reply_failed", "cannot reply to %s: %s", key, zenoh_error_line(exc)
            )

    # -- publishing

    def publish_state(self, state: Mapping[str, Any]) -> None:
        """Publish a ``state`` message (every field of ``protocol.STATE_FIELDS``)."""
        self._state_pub.put(encode_state(state))
        self._published["state"] += 1

    def publish_feedback(self, feedback: Mapping[str, Any]) -> None:
        """Publish a ``feedback`` message: ``t``, ``force`` [3], ``torque`` [3]."""
        self._feedback_pub.put(encode_feedback(feedback))
        self._published["feedback"] += 1

    def realtime_factor(self) -> float | None:
        """Station time over wall time across the polls of the last :data:`REALTIME_WINDOW`
        seconds of wall time (None before two polls): 1 at real time, 0.5 at half speed."""
        if len(self._clocks) < 2:
            return None
        (t0, w0), (t1, w1) = self._clocks[0], self._clocks[-1]
        return (t1 - t0) / (w1 - w0) if w1 > w0 else None

    def set_diag(self, **fields: Any) -> None:
        """Entries the station adds to every later ``diag`` message (JSON-ready values), e.g.
        ``protective_stops={cause: count}``; they cannot replace the link's own."""
        self._station_diag.update(fields)

    def diag(self, now: float) -> dict[str, Any]:
        """The ``diag`` message at ``now``: the station's entries (:meth:`set_diag`), the gate's
        counters and the link's."""
        return {
            **self._station_diag,
            "t": now,
            "realtime_factor": self.realtime_factor(),
            **self.gate.stats(),
            "hold_reason": self._hold,
            "operators_alive": sorted(self._alive),
            "received": dict(self._received),
            "query_errors": dict(self._query_errors),
            "latency_ms": self.latency_ms(),
        }

    def latency_ms(self) -> dict[str, float | int | None]:
        """Command → applied latency over the last 1000 accepted JSON commands: the wall-clock
        time from the sender's ``stamp`` to the poll that hands the command to the simulation
        (median and p99, ms). Meaningful when sender and station share a clock (one machine, or
        synchronised clocks)."""
        if not self._latency:
            return {"count": 0, "median": None, "p99": None}
        a = sorted(self._latency)
        return {
            "count": len(a),
            "median": 1e3 * a[len(a) // 2],
            "p99": 1e3 * a[min(len(a) - 1, int(0.99 * len(a)))],
        }

    def publish_diag(self, now: float) -> None:
        """Publish the ``diag`` message (the caller does, at 1 Hz or more)."""
        self._diag_pub.put(encode_diag(self.diag(now)))
        self._published["diag"] += 1

    def stats(self) -> dict[str, Any]:
        """Counters: the gate's, messages received and drained per poll, queries, publications."""
        return {
            **self.gate.stats(),
            "polls": self._polls,
            "capacity": self.capacity,
            "max_drained": self._max_drained,
            "received": dict(self._received),
            "queries": dict(self._queries),
            "query_errors": dict(self._query_errors),
            "published": dict(self._published),
            "operators_alive": sorted(self._alive),
        }

    # -- lifetime

    def close(self) -> None:
        """Undeclare everything (the session stays open)."""
        if self._closed:
            return
        self._closed = True
        for entity in (
            self._token,
            self._cmd_sub,
            self._ros_sub,
            self._alive_sub,
            self._config_q,
            self._field_q,
            self._state_pub,
            self._feedback_pub,
            self._diag_pub,
        ):
            if entity is not None:
                try:
                    entity.undeclare()
                except zenoh.ZError:  # the session was closed first
                    pass

    def __enter__(self) -> StationLink:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------
# The operator's end
