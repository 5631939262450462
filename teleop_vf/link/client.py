"""The operator's end of the link: :class:`StationClient` watches a station (state, feedback,
diagnostics, its ``config`` and ``field`` queries) and :class:`OperatorLink` also commands it,
with a liveliness token so that the station sees it go."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from teleop_vf.link.protocol import (
    MAX_PAYLOAD,
    Command,
    Frame,
    Keys,
    Rejected,
    check_name,
    decode_diag,
    decode_feedback,
    decode_json,
    decode_state,
    encode_command,
)
from teleop_vf.link.session import LinkError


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


class StationClock:
    """The station's clock as an operator sees it: the newest ``state``'s ``t`` (seconds).

    An operator's timeline on this clock means the same however slowly the station runs (a
    station below real time publishes its states further apart in wall time). Before the first
    state it reads ``start``; :class:`LinkError` once no new state has arrived for ``stale``
    wall seconds (a station that stopped would otherwise stop the clock for ever).
    """

    def __init__(self, client: StationClient, stale: float = 10.0, start: float = 0.0) -> None:
        self._client = client
        self._stale = float(stale)
        self._t = float(start)
        self._seen = time.monotonic()

    def __call__(self) -> float:
        state = self._client.latest_state()
        now = time.monotonic()
        if state is not None and float(state["t"]) != self._t:
            self._t, self._seen = float(state["t"]), now
        elif now - self._seen > self._stale:
            raise LinkError(f"no new state from the station for {self._stale:g} s")
        return self._t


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
