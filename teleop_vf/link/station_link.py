"""zenoh sessions and both ends of the operator link (no Drake).

- :class:`SessionOptions`, :func:`make_config` and :func:`open_session` build a zenoh session from
  endpoints, an optional json5 configuration file (routers, TLS, access control) and a few
  overrides. Multicast scouting is off by default: peers meet through explicit endpoints.
- :class:`StationLink` is the station's end: it receives commands, admits them through a
  :class:`~teleop_vf.link.protocol.CommandGate`, watches operator liveliness, publishes state, feedback
  and diagnostics and answers the ``config`` and ``field`` queries.
- :class:`StationClient` (observe only) and :class:`OperatorLink` (also commands) are the other end.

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
import json
import logging
import math
import re
import socket
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from teleop_vf.link.protocol import (
    MAX_PAYLOAD,
    Command,
    CommandGate,
    Frame,
    Keys,
    RateLimitedLog,
    Rejected,
    check_name,
    decode_command,
    decode_diag,
    decode_feedback,
    decode_json,
    decode_point_params,
    decode_state,
    decode_twist_cdr,
    encode_command,
    encode_diag,
    encode_feedback,
    encode_json,
    encode_state,
    operator_id,
)

__all__ = [
    "DEFAULT_CAPACITY",
    "DEFAULT_ENDPOINT",
    "LinkError",
    "OperatorLink",
    "SessionOptions",
    "StationClient",
    "StationLink",
    "check_endpoint",
    "make_config",
    "open_session",
]

logger = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where a station listens and operators connect by default
DEFAULT_CAPACITY = 64  # ring capacity of the station's command subscribers
QUERY_CAPACITY = (
    16  # pending queries kept per queryable; older ones are dropped (querier times out)
)
QUERIES_PER_POLL = 8  # queries answered per queryable and poll
MODES = ("peer", "client", "router")

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9\-]*)/(?P<addr>[^?#]+)(\?[^#]*)?(#.*)?")
_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[A-Za-z0-9.\-_]+):(?P<port>[0-9]{1,5})")


class LinkError(RuntimeError):
    """A link failure reported as one line: no reply, an error reply, a session that won't open."""


def _one_line(exc: BaseException) -> str:
    """The first line of a (zenoh) error, without the Rust source location."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return re.sub(r" at /\S+\.rs:\d+\.?", "", text)


def check_endpoint(endpoint: object, listen: bool = False) -> str:
    """Return ``endpoint`` if it is a usable zenoh locator such as ``tcp/127.0.0.1:7447``.

    IP protocols (tcp, udp, tls, quic, ws) need ``host:port``; port 0 (any free port) is only
    allowed for a listen endpoint. Raise a one-line ValueError otherwise.
    """
    what = "listen" if listen else "connect"
    if not isinstance(endpoint, str) or (m := _ENDPOINT.fullmatch(endpoint)) is None:
        raise ValueError(
            f"{what} endpoint {endpoint!r} is not valid: use <protocol>/<address>, "
            "e.g. tcp/127.0.0.1:7447 or tls/station.local:7447"
        )
    proto, addr = m["proto"], m["addr"]
    if proto in _IP_PROTOCOLS:
        hp = _HOST_PORT.fullmatch(addr)
        port = int(hp["port"]) if hp else -1
        if hp is None or port > 65535 or (port == 0 and not listen):
            raise ValueError(
                f"{what} endpoint {endpoint!r} is not valid: {proto} needs host:port with a "
                f"port in {'0' if listen else '1'}-65535, e.g. {proto}/127.0.0.1:7447"
            )
    elif proto not in _OTHER_PROTOCOLS:
        raise ValueError(
            f"{what} endpoint {endpoint!r}: unknown protocol {proto!r} "
            f"(use one of {', '.join(_IP_PROTOCOLS + _OTHER_PROTOCOLS)})"
        )
    return endpoint


def free_port() -> int:
    """A TCP port free on the loopback interface right now (zenoh endpoints need an explicit
    one; for tests and benchmarks on one machine)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class SessionOptions:
    """How to open a zenoh session; what is set here overrides ``config_file``.

    ``listen`` / ``connect``: endpoints (empty: keep the file's or zenoh's defaults).
    ``config_file``: a json5 zenoh configuration (routers, TLS, access control).
    ``scouting``: multicast scouting (off by default; peers meet through endpoints).
    ``lease_ms``: ``transport/link/tx/lease``, how long others wait before declaring this session
    gone (zenoh's default is 10 s; operators use about 1000 so a frozen operator is noticed within
    a second). ``mode``: peer, client or router.
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    scouting: bool = False
    lease_ms: int | None = None
    mode: str = "peer"

    def __post_init__(self) -> None:
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"{name} must be a sequence of endpoints, not one string")
            object.__setattr__(self, name, tuple(value))
        for e in self.listen:
            check_endpoint(e, listen=True)
        for e in self.connect:
            check_endpoint(e)
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise ValueError(f"zenoh config {path}: no such file")
            object.__setattr__(self, "config_file", path)
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")
        if self.lease_ms is not None and (
            type(self.lease_ms) is not int or not 100 <= self.lease_ms <= 3_600_000
        ):
            raise ValueError(f"lease_ms must be an integer in 100-3600000, got {self.lease_ms!r}")


def make_config(options: SessionOptions) -> zenoh.Config:
    """The zenoh configuration of ``options``: the file (if any), then the overrides."""
    try:
        conf = (
            zenoh.Config.from_file(str(options.config_file))
            if options.config_file is not None
            else zenoh.Config()
        )
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config {options.config_file}: {_one_line(exc)}") from None
    overrides: list[tuple[str, Any]] = [
        ("mode", options.mode),
        ("scouting/multicast/enabled", options.scouting),
    ]
    if options.listen:
        overrides.append(("listen/endpoints", list(options.listen)))
    if options.connect:
        overrides.append(("connect/endpoints", list(options.connect)))
    if options.lease_ms is not None:
        overrides.append(("transport/link/tx/lease", options.lease_ms))
    for key, value in overrides:
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"zenoh config {key}={value!r}: {_one_line(exc)}") from None
    return conf


@contextmanager
def open_session(options: SessionOptions) -> Iterator[zenoh.Session]:
    """Open a zenoh session and close it on exit (an unclosed session can hang the process)."""
    conf = make_config(options)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ValueError(f"cannot open the zenoh session: {_one_line(exc)}") from None
    with session:
        yield session


def _drain(handler: Any, limit: int) -> list[Any]:
    """Up to ``limit`` items from a channel-backed subscriber or queryable, without blocking."""
    items = []
    while len(items) < limit:
        item = handler.try_recv()
        if item is None:
            break
        items.append(item)
    return items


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
        self._polls = 0
        self._max_drained = 0
        self._received = {"cmd": 0, "ros": 0}
        # Wall-clock age of accepted JSON commands when polled (stamp → applied), last 1000.
        self._latency: collections.deque[float] = collections.deque(maxlen=1000)
        self._queries = {"config": 0, "field": 0}
        self._query_errors: dict[str, int] = {}
        self._published = {"state": 0, "feedback": 0, "diag": 0}
        self._hold: str | None = "no_command"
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
        """Drain what arrived since the last poll and return ``gate.active(now)``.

        Non-blocking; an empty poll only checks five channels. ``now`` is the station's clock
        (seconds), the one the gate's timeout is measured in.
        """
        self._now = now
        self._polls += 1
        drained = 0
        for sample in _drain(self._cmd_sub, self.capacity):
            drained += 1
            self._received["cmd"] += 1
            self._offer(sample, now, "json")
        if self._ros_sub is not None:
            for sample in _drain(self._ros_sub, self.capacity):
                drained += 1
                self._received["ros"] += 1
                self._offer(sample, now, "ros")
        self._max_drained = max(self._max_drained, drained)
        for sample in _drain(self._alive_sub, self.capacity):
            self._liveliness(sample)
        self.serve_queries()
        active, hold = self.gate.active(now)
        self._hold = hold
        return active, hold

    def _offer(self, sample: zenoh.Sample, now: float, source: str) -> None:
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
        accepted = self.gate.offer(cmd, now, self._operator_alive)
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
            self._log.log("query:reply_failed", "cannot reply to %s: %s", key, _one_line(exc))

    # -- publishing

    def publish_state(self, state: Mapping[str, Any]) -> None:
        """Publish a ``state`` message (every field of ``protocol.STATE_FIELDS``)."""
        self._state_pub.put(encode_state(state))
        self._published["state"] += 1

    def publish_feedback(self, feedback: Mapping[str, Any]) -> None:
        """Publish a ``feedback`` message: ``t``, ``force`` [3], ``torque`` [3]."""
        self._feedback_pub.put(encode_feedback(feedback))
        self._published["feedback"] += 1

    def diag(self, now: float) -> dict[str, Any]:
        """The ``diag`` message at ``now``: the gate's counters and the link's."""
        return {
            "t": now,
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


@dataclass(frozen=True)
class Received:
    """The latest message of one kind and when it arrived (``time.monotonic``)."""

    message: dict[str, Any]
    arrival: float


class _Latest:
    """The newest valid message of a ring-channel subscriber, decoded on demand."""

    def __init__(
        self, session: zenoh.Session, key: str, decode: Callable[[bytes], dict[str, Any]]
    ) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(4))
        self._decode = decode
        self.latest: Received | None = None
        self.received = 0
        self.invalid = 0

    def update(self) -> Received | None:
        while (sample := self._sub.try_recv()) is not None:
            self.received += 1
            try:
                if len(sample.payload) > MAX_PAYLOAD:
                    raise Rejected("too_large")
                self.latest = Received(self._decode(sample.payload.to_bytes()), time.monotonic())
            except Rejected:
                self.invalid += 1
        return self.latest

    def undeclare(self) -> None:
        self._sub.undeclare()


class StationClient:
    """Watches one station: the latest ``state``, ``feedback`` and ``diag``; its queries.

    Does not command (see :class:`OperatorLink`) and does not close ``session``.
    """

    def __init__(self, session: zenoh.Session, keys: Keys | None = None) -> None:
        self.session = session
        self.keys = keys or Keys()
        self._state = _Latest(session, self.keys.state, decode_state)
        self._feedback = _Latest(session, self.keys.feedback, decode_feedback)
        self._diag = _Latest(session, self.keys.diag, decode_diag)
        self._closed = False

    def latest_state(self) -> dict[str, Any] | None:
        """The newest valid ``state`` received, or None."""
        got = self._state.update()
        return got.message if got else None

    def latest_feedback(self) -> dict[str, Any] | None:
        """The newest valid ``feedback`` received, or None."""
        got = self._feedback.update()
        return got.message if got else None

    def latest_diag(self) -> dict[str, Any] | None:
        """The newest valid ``diag`` received, or None."""
        got = self._diag.update()
        return got.message if got else None

    def state_age(self) -> float | None:
        """Seconds since the newest state arrived, or None."""
        got = self._state.update()
        return time.monotonic() - got.arrival if got else None

    def received(self) -> dict[str, int]:
        """How many messages arrived per kind (``invalid``: those that failed to decode)."""
        subs = {"state": self._state, "feedback": self._feedback, "diag": self._diag}
        counts = {name: sub.received for name, sub in subs.items()}
        counts["invalid"] = sum(sub.invalid for sub in subs.values())
        return counts

    def station_alive(self, timeout: float = 1.0) -> bool:
        """Whether the station's liveliness token answers within ``timeout`` seconds."""
        replies = self.session.liveliness().get(self.keys.alive_station, timeout=timeout)
        return any(reply.ok is not None for reply in replies)

    def wait_for_station(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for the station's token; whether it appeared."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if self.station_alive(timeout=max(0.05, min(0.5, left))):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))

    def _query(self, selector: str, what: str, timeout: float) -> dict[str, Any]:
        error = None
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is not None:
                try:
                    return decode_json(reply.ok.payload.to_bytes())
                except Rejected as exc:
                    error = f"invalid reply ({exc})"
            elif reply.err is not None:
                error = _error_text(reply.err.payload.to_bytes())
        if error is None:
            error = f"no reply from station {self.keys.station!r} within {timeout:g} s"
        raise LinkError(f"{what} query failed: {error}")

    def query_config(self, timeout: float = 2.0) -> dict[str, Any]:
        """The station's ``config`` document; :class:`LinkError` if it does not answer."""
        return self._query(self.keys.config, "config", timeout)

    def query_field(self, point: Sequence[float], timeout: float = 2.0) -> dict[str, Any]:
        """The station's field at ``point`` (world, m); :class:`LinkError` on an error reply."""
        return self._query(self.keys.field_selector(point), "field", timeout)

    def close(self) -> None:
        """Undeclare the subscribers (the session stays open)."""
        if self._closed:
            return
        self._closed = True
        for sub in (self._state, self._feedback, self._diag):
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> StationClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _error_text(payload: bytes) -> str:
    """A one-line description of an error reply (ours are ``{"error": .., "detail": ..}``)."""
    try:
        obj = decode_json(payload)
        return (
            f"{obj.get('error')}: {obj.get('detail')}" if obj.get("detail") else str(obj["error"])
        )
    except (Rejected, KeyError):
        return payload[:200].decode("utf-8", "replace").splitlines()[0] if payload else "error"


class OperatorLink(StationClient):
    """An operator: a :class:`StationClient` that declares ``alive/operator/<id>`` and commands.

    :meth:`send` assigns increasing sequence numbers (from 0) and wall-clock stamps.
    """

    def __init__(
        self, session: zenoh.Session, keys: Keys | None = None, operator: str = "operator"
    ) -> None:
        self.operator = check_name(operator, "operator id")
        super().__init__(session, keys)
        self.seq = 0
        self._cmd_pub = session.declare_publisher(
            self.keys.cmd,
            priority=zenoh.Priority.INTERACTIVE_HIGH,  # not express: see StationLink
        )
        self._token = session.liveliness().declare_token(self.keys.alive_operator(operator))

    def send(
        self,
        linear: Sequence[float],
        angular: Sequence[float] = (0.0, 0.0, 0.0),
        enable: bool = True,
        assist: float | None = None,
        frame: Frame = "world",
    ) -> Command:
        """Publish one command; ValueError if a number is not finite. Returns what was sent."""
        if len(linear) != 3 or len(angular) != 3:
            raise ValueError("linear and angular must have 3 components each")
        if assist is not None and not 0.0 <= assist <= 1.0:
            raise ValueError(f"assist must be in [0, 1], got {assist!r}")
        cmd = Command(
            seq=self.seq,
            stamp=time.time(),
            linear=(float(linear[0]), float(linear[1]), float(linear[2])),
            angular=(float(angular[0]), float(angular[1]), float(angular[2])),
            frame=frame,
            enable=bool(enable),
            assist=None if assist is None else float(assist),
            operator=self.operator,
        )
        self._cmd_pub.put(encode_command(cmd))
        self.seq += 1
        return cmd

    def station_listening(self) -> bool:
        """Whether a subscriber (a station) matches this operator's command key right now."""
        return bool(self._cmd_pub.matching_status.matching)

    def wait_for_station(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the station's token and for its command subscriber to be
        known here (the token can be seen first; commands sent before that are lost)."""
        deadline = time.monotonic() + timeout
        if not super().wait_for_station(timeout):
            return False
        while not self.station_listening():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def close(self) -> None:
        """Undeclare the token, the publisher and the subscribers (the session stays open)."""
        if self._closed:
            return
        for entity in (self._token, self._cmd_pub):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        super().close()

    def __enter__(self) -> OperatorLink:
        return self
