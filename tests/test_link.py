"""The zenoh link: session options, the station's end and the operator's end, on loopback.

Every test opens its own sessions on a free port and closes them. Times are real
(``time.monotonic``) but the assertions are on outcomes, never on durations.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh

from teleop_vf.link.client import OperatorLink, StationClient
from teleop_vf.link.protocol import (
    Command,
    Keys,
    encode_command,
    encode_twist_cdr,
)
from teleop_vf.link.session import (
    LinkError,
    SessionOptions,
    check_endpoint,
    free_port,
    make_config,
    open_session,
)
from teleop_vf.link.station_link import StationLink

STATE = {
    "t": 1.5,
    "seq_applied": 4,
    "tool_position": [0.6, 0.0, 0.2],
    "tool_velocity": [0.0, 0.01, 0.0],
    "contact": True,
    "normal_force": 5.0,
    "force_setpoint": 5.0,
    "speed_setpoint": 0.02,
    "region": "target",
    "guidance": [1.0, 0.0, 0.0],
    "hold": False,
    "hold_reason": None,
}


def wait_until(check: Callable[[], Any], timeout: float = 2.0, period: float = 0.001) -> Any:
    """Call ``check`` until it returns something truthy (returned) or ``timeout`` passes (None)."""
    deadline = time.monotonic() + timeout
    while True:
        result = check()
        if result or time.monotonic() > deadline:
            return result or None
        time.sleep(period)


def poll_until(
    station: StationLink, check: Callable[[tuple[Command | None, str | None]], bool], timeout=2.0
) -> tuple[Command | None, str | None] | None:
    """Poll the station until ``check(poll result)`` holds; the result, or None on timeout."""

    def once():
        result = station.poll(time.monotonic())
        return result if check(result) else None

    return wait_until(once, timeout)


@contextmanager
def polling(station: StationLink, period: float = 0.001) -> Iterator[list]:
    """Poll ``station`` in a background thread (like the simulation's periodic event)."""
    results: list = []
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            results.append(station.poll(time.monotonic()))
            time.sleep(period)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield results
    finally:
        stop.set()
        thread.join(timeout=5.0)


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def station_session(endpoint: str) -> Iterator[Any]:
    with open_session(SessionOptions(listen=(endpoint,))) as session:
        yield session


@contextmanager
def operator_session(endpoint: str, lease_ms: int = 1000) -> Iterator[Any]:
    with open_session(SessionOptions(connect=(endpoint,), lease_ms=lease_ms)) as session:
        yield session


@contextmanager
def operator(endpoint: str, station: StationLink, name: str = "alice") -> Iterator[OperatorLink]:
    """An operator session and link, connected: the station has seen its token."""
    with operator_session(endpoint) as session, OperatorLink(session, station.keys, name) as op:
        assert poll_until(station, lambda _: name in station.stats()["operators_alive"])
        assert wait_until(op.station_listening)  # else its first commands have nowhere to go
        yield op


def station_seen(session: Any, keys: Keys | None = None, timeout: float = 2.0) -> bool:
    """Wait until the station's liveliness token is visible from ``session``."""
    key = (keys or Keys()).alive_station

    def seen() -> bool:
        return any(r.ok is not None for r in session.liveliness().get(key, timeout=0.2))

    return bool(wait_until(seen, timeout, period=0.01))


def field_fn(x: float, y: float, z: float) -> dict[str, Any]:
    if x < -10:
        raise RuntimeError("outside the scan")
    return {"value": x + 2 * y + 3 * z, "region": "target"}


@pytest.fixture
def station(station_session: Any) -> Iterator[StationLink]:
    with StationLink(
        station_session,
        Keys(),
        config={"station": "sim", "limits": {"linear": 0.1}},
        field=field_fn,
        linear_limit=0.1,
        angular_limit=0.5,
        timeout=0.2,
    ) as link:
        yield link


def put_raw(session: Any, key: str, payloads: list[bytes]) -> None:
    """Publish raw payloads once a subscriber (the station's) matches ``key``: a station token
    seen does not mean its subscriber declarations have reached this session yet."""
    with session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK) as pub:
        assert wait_until(lambda: pub.matching_status.matching, 2.0)
        for p in payloads:
            pub.put(p)


# ------------------------------------------------------------------------- session options


@pytest.mark.parametrize(
    "bad",
    ["foo", "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/127.0.0.1:70000", "http/x:1", "", 7447],
)
def test_bad_connect_endpoints_are_one_line_value_errors(bad: object) -> None:
    with pytest.raises(ValueError) as info:
        SessionOptions(connect=(bad,))  # type: ignore[arg-type]
    assert "\n" not in str(info.value)


def test_endpoint_forms() -> None:
    assert check_endpoint("tcp/127.0.0.1:0", listen=True) == "tcp/127.0.0.1:0"
    for ok in ("tls/station.local:7447", "tcp/[::1]:7447", "udp/10.0.0.2:7447#iface=eth0"):
        assert check_endpoint(ok) == ok
    with pytest.raises(ValueError):
        SessionOptions(connect="tcp/127.0.0.1:7447")  # type: ignore[arg-type]


def test_session_options_validate_file_mode_and_lease(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        SessionOptions(config_file=tmp_path / "missing.json5")
    with pytest.raises(ValueError, match="mode"):
        SessionOptions(mode="server")
    for lease in (0, 50, 1.5, True):
        with pytest.raises(ValueError, match="lease"):
            SessionOptions(lease_ms=lease)  # type: ignore[arg-type]


def test_make_config_applies_overrides_on_the_file(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] },\n'
                    "  scouting: { multicast: { enabled: true } } }\n")  # fmt: skip
    conf = make_config(SessionOptions(config_file=path, lease_ms=1000))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000
    conf = make_config(SessionOptions(connect=("tcp/127.0.0.1:1234",), listen=("tcp/[::]:0",)))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/[::]:0"]


@pytest.mark.parametrize("text", ['{ mode: "peer",, }', "{ nonsense: 1 }", "[1, 2]"])
def test_malformed_config_file_is_a_one_line_value_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "bad.json5"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        make_config(SessionOptions(config_file=path))
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_station_capacity_is_checked() -> None:
    with pytest.raises(ValueError, match="capacity"):
        StationLink(None, capacity=0)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ commands


@pytest.mark.zenoh
def test_json_command_round_trip_and_state(endpoint: str, station: StationLink) -> None:
    with operator(endpoint, station) as op:
        sent = op.send((0.05, 0.0, 0.0), (0.0, 0.0, 0.2), enable=True, assist=0.5, frame="tool")
        result = poll_until(station, lambda r: r[0] is not None)
        assert result is not None
        cmd, hold = result
        assert hold is None
        assert cmd == sent  # within the limits: passed through unchanged
        assert (cmd.operator, cmd.seq, cmd.assist, cmd.frame) == ("alice", 0, 0.5, "tool")
        # Over the limit: clipped by norm, direction kept.
        op.send((0.3, 0.4, 0.0))
        cmd, _ = poll_until(station, lambda r: r[0] is not None and r[0].seq == 1)
        assert cmd.linear == pytest.approx((0.06, 0.08, 0.0))
        for bad in ({"assist": 1.5}, {"linear": (float("nan"), 0.0, 0.0)}, {"linear": (0, 0)}):
            with pytest.raises(ValueError):
                op.send(**{"linear": (0.0, 0.0, 0.0), **bad})  # type: ignore[arg-type]
        assert op.seq == 2  # nothing was sent
        # Station → operator: state, feedback, diag.
        station.publish_state(STATE)
        station.publish_feedback({"t": 1.5, "force": [0.0, 0.0, -5.0], "torque": [0, 0, 0]})
        station.publish_diag(1.5)
        assert wait_until(lambda: op.latest_state() and op.latest_diag() and op.latest_feedback())
        assert op.latest_state()["region"] == "target"
        assert op.latest_feedback()["force"] == [0.0, 0.0, -5.0]
        diag = op.latest_diag()
        assert diag["accepted"] == 2 and diag["operator"] == "alice"
        assert diag["operators_alive"] == ["alice"]
        assert op.state_age() is not None and op.received()["invalid"] == 0
    stats = station.stats()
    assert stats["published"] == {"state": 1, "feedback": 1, "diag": 1}


@pytest.mark.zenoh
def test_ros_twist_on_cmd_vel(endpoint: str, station: StationLink) -> None:
    with operator_session(endpoint) as session:
        assert station_seen(session)
        put_raw(session, "cmd_vel", [encode_twist_cdr((0.02, -0.01, 0.0), (0.0, 0.0, 0.1))])
        cmd, hold = poll_until(station, lambda r: r[0] is not None)
        assert hold is None
        assert cmd.source == "ros" and cmd.operator is None and cmd.frame == "world"
        assert cmd.linear == (0.02, -0.01, 0.0) and cmd.angular == (0.0, 0.0, 0.1)
        assert station.gate.in_charge == "ros"
        put_raw(session, "cmd_vel", [encode_twist_cdr((0, 0.01, 0), (0, 0, 0), big_endian=True)])
        cmd, _ = poll_until(station, lambda r: r[0] is not None and r[0].seq == 1)
        assert cmd.linear == (0.0, 0.01, 0.0)  # receiver-assigned seq, in arrival order
    assert station.stats()["received"]["ros"] == 2


@pytest.mark.zenoh
def test_malformed_payloads_are_counted_by_reason_and_polling_goes_on(
    endpoint: str, station: StationLink
) -> None:
    keys = station.keys
    good = encode_command(Command(0, 0.0, (0.01, 0.0, 0.0), (0.0, 0.0, 0.0), operator="bob"))
    with operator_session(endpoint) as session:
        assert station_seen(session)
        put_raw(
            session,
            keys.cmd,
            [
                b"not json",
                b"\xff\xfe",
                b"{}",
                b'{"seq":1,"stamp":NaN,"linear":[0,0,0],"angular":[0,0,0],"frame":"world","enable":true}',
                good.replace(b'"world"', b'"base"'),
                good.replace(b'"v":1', b'"v":2'),
                b"{" + b" " * (70 * 1024) + b"}",
            ],
        )
        put_raw(session, keys.ros_twist, [b"\x00\x01\x00\x00" + bytes(40), b"\x01" * 52])
        expected = {
            "malformed": 4,  # two JSON, one CDR size, one CDR header
            "missing_field": 1,
            "non_finite": 1,
            "unknown_frame": 1,
            "version": 1,
            "too_large": 1,
        }
        assert wait_until(lambda: station.poll(time.monotonic()) and _rejected(station) == 9), (
            station.stats()
        )
        assert station.stats()["rejected_by_reason"] == expected
        put_raw(session, keys.cmd, [good])  # still polling, still accepting
        cmd, hold = poll_until(station, lambda r: r[0] is not None)
        assert cmd.operator == "bob" and hold is None
    stats = station.stats()
    assert stats["accepted"] == 1 and stats["rejected"] == 9


def _rejected(station: StationLink) -> int:
    return station.stats()["rejected"]


@pytest.mark.zenoh
def test_duplicate_and_out_of_order_seq_are_dropped(endpoint: str, station: StationLink) -> None:
    def c(seq: int) -> bytes:
        return encode_command(Command(seq, 0.0, (seq / 100, 0.0, 0.0), (0, 0, 0), operator="eve"))

    with operator_session(endpoint) as session:
        assert station_seen(session)
        put_raw(session, station.keys.cmd, [c(5), c(5), c(3), c(6), c(4)])
        assert wait_until(lambda: station.poll(time.monotonic()) and _rejected(station) == 3)
        cmd, hold = station.poll(time.monotonic())
        assert cmd is not None and cmd.seq == 6 and hold is None
    stats = station.stats()
    assert stats["accepted"] == 2 and stats["rejected_by_reason"] == {"stale_seq": 3}


@pytest.mark.zenoh
def test_flood_costs_each_poll_at_most_one_ring(endpoint: str, station: StationLink) -> None:
    """10,000 unpaced commands: each poll decodes at most ``capacity`` per key; newest win."""
    n = 10_000
    with operator(endpoint, station, "flood") as op:
        done = threading.Event()

        def flood() -> None:
            for _ in range(n):
                op.send((0.01, 0.0, 0.0))
            done.set()

        sender = threading.Thread(target=flood, daemon=True)
        sender.start()
        drained_per_poll = []
        received = 0
        while not done.is_set():
            station.poll(time.monotonic())
            now_received = station.stats()["received"]["cmd"]
            drained_per_poll.append(now_received - received)
            received = now_received
            time.sleep(0.01)  # a slow station: the ring fills between polls
        sender.join(timeout=5.0)
        # Once the flood is over (the publisher may have dropped some of it under congestion),
        # the next command is the one applied: the rings hold no backlog.
        last = op.send((0.0, 0.01, 0.0))
        result = poll_until(station, lambda r: r[0] is not None and r[0].seq == last.seq)
        assert result is not None and result[1] is None and last.seq == n
    stats = station.stats()
    assert max(drained_per_poll) <= station.capacity
    assert stats["max_drained"] <= station.capacity
    # Consistent gate: every drained command was valid and newer than the last, so accepted.
    assert stats["accepted"] == stats["received"]["cmd"] <= n + 1
    assert stats["rejected"] == 0
    print(f"\nflood: {n} sent, {stats['received']['cmd']} decoded in {stats['polls']} polls")


# ------------------------------------------------------------------------- holds and charge


@pytest.mark.zenoh
def test_watchdog_holds_with_timeout_after_silence(endpoint: str, station: StationLink) -> None:
    assert station.poll(time.monotonic()) == (None, "no_command")
    with operator(endpoint, station) as op:
        op.send((0.01, 0.0, 0.0))
        assert poll_until(station, lambda r: r[0] is not None)
        time.sleep(0.25)
        assert station.poll(time.monotonic()) == (None, "timeout")
        op.send((0.01, 0.0, 0.0), enable=False)
        assert poll_until(station, lambda r: r[1] == "deadman")
        op.send((0.01, 0.0, 0.0))
        assert poll_until(station, lambda r: r[0] is not None)


@pytest.mark.zenoh
def test_closed_operator_session_holds_with_operator_lost(
    endpoint: str, station: StationLink
) -> None:
    with operator(endpoint, station) as op:
        for _ in range(5):
            op.send((0.01, 0.0, 0.0))
        assert poll_until(station, lambda r: r[0] is not None and r[0].seq == 4), station.stats()
    t0 = time.monotonic()
    result = poll_until(station, lambda r: r[1] == "operator_lost", timeout=1.0)
    assert result == (None, "operator_lost")
    print(f"\noperator_lost {1000 * (time.monotonic() - t0):.1f} ms after the session closed")
    assert station.stats()["operators_alive"] == []


FROZEN_OPERATOR = textwrap.dedent(
    """
    import sys, time
    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.session import SessionOptions, open_session
    with open_session(SessionOptions(connect=(sys.argv[1],), lease_ms=1000)) as s:
        with OperatorLink(s, operator="frozen") as op:
            while True:
                op.send((0.01, 0.0, 0.0))
                time.sleep(0.02)
    """
)


@pytest.mark.zenoh
def test_frozen_operator_is_lost_within_its_lease(endpoint: str, station: StationLink) -> None:
    """SIGSTOP freezes the operator: the watchdog holds at once, the 1 s lease then releases it."""
    proc = subprocess.Popen([sys.executable, "-c", FROZEN_OPERATOR, endpoint])
    try:
        assert poll_until(station, lambda r: r[0] is not None, timeout=8.0)
        assert station.gate.in_charge == "frozen"
        os.kill(proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        assert poll_until(station, lambda r: r[1] == "timeout", timeout=1.0)
        assert poll_until(station, lambda r: r[1] == "operator_lost", timeout=2.5)
        print(f"\nfrozen operator lost after {1000 * (time.monotonic() - t0):.0f} ms")
    finally:
        proc.kill()  # SIGKILL ends a stopped process too
        proc.wait(timeout=5.0)


@pytest.mark.zenoh
def test_second_operator_is_rejected_until_the_first_is_gone(
    endpoint: str, station: StationLink
) -> None:
    with operator(endpoint, station, "bob") as bob:
        with operator(endpoint, station, "alice") as alice:
            alice.send((0.01, 0.0, 0.0))
            assert poll_until(station, lambda r: r[0] is not None)
            bob.send((0.0, 0.01, 0.0))
            assert poll_until(
                station, lambda _: station.stats()["rejected_by_reason"].get("not_in_charge")
            )
            assert station.poll(time.monotonic())[0].operator == "alice"
            station.publish_diag(2.0)
            diag = wait_until(bob.latest_diag)
            assert diag["rejected_by_reason"] == {"not_in_charge": 1}
            assert diag["operator"] == "alice" and diag["operators_alive"] == ["alice", "bob"]
        assert poll_until(station, lambda r: r[1] == "operator_lost")
        bob.send((0.0, 0.01, 0.0))  # alice is gone: bob may take over
        cmd, _ = poll_until(station, lambda r: r[0] is not None)
        assert cmd.operator == "bob" and station.gate.in_charge == "bob"


# ---------------------------------------------------------------------------------- queries


@pytest.mark.zenoh
def test_config_and_field_queryables(endpoint: str, station: StationLink) -> None:
    with operator_session(endpoint) as session, StationClient(session) as client:
        with polling(station):
            assert client.wait_for_station(2.0)
            assert client.query_config() == {"station": "sim", "limits": {"linear": 0.1}}
            assert client.query_field((0.5, 0.25, 0.1)) == {"value": 1.3, "region": "target"}
            with pytest.raises(LinkError, match="field_failed: RuntimeError: outside the scan"):
                client.query_field((-20.0, 0.0, 0.0))
            for params, reason in [("x=a;y=0;z=0", "wrong_type"), ("x=1", "missing_field")]:
                with pytest.raises(LinkError, match=reason):
                    client._query(f"{station.keys.field}?{params}", "field", 2.0)
            assert client.query_field((0.0, 0.0, 0.0))["value"] == 0.0  # still answering
    stats = station.stats()
    assert stats["queries"] == {"config": 1, "field": 5}
    assert stats["query_errors"] == {"field_failed": 1, "wrong_type": 1, "missing_field": 1}


@pytest.mark.zenoh
def test_queries_without_a_station_fail_with_one_line(endpoint: str) -> None:
    with operator_session(endpoint) as session, StationClient(session, Keys("nobody")) as client:
        assert not client.station_alive(0.1)
        with pytest.raises(LinkError) as info:
            client.query_config(timeout=0.2)
        assert "\n" not in str(info.value)


@pytest.mark.zenoh
def test_station_without_field_replies_unavailable(endpoint: str, station_session: Any) -> None:
    with StationLink(station_session, Keys("bare")) as bare, operator_session(endpoint) as s:
        with polling(bare), StationClient(s, Keys("bare")) as client:
            assert client.wait_for_station(2.0)
            assert client.query_config() == {}
            with pytest.raises(LinkError, match="unavailable"):
                client.query_field((0.0, 0.0, 0.0))


# ----------------------------------------------------------------------------- measurement


PROBE_OPERATOR = textwrap.dedent(
    """
    import random, sys, time
    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.session import SessionOptions, open_session
    with open_session(SessionOptions(connect=(sys.argv[1],), lease_ms=1000)) as s:
        with OperatorLink(s, operator="probe") as op:
            assert op.wait_for_station(5.0)
            time.sleep(0.2)
            rng = random.Random(0)
            for _ in range(int(sys.argv[2])):  # at random phases with respect to the polls
                op.send((0.01, 0.0, 0.0))
                time.sleep(rng.uniform(0.002, 0.004))
            time.sleep(0.1)
    """
)


def _latencies(station: StationLink, endpoint: str, n: int) -> tuple[list[float], list[float]]:
    """Command stamp → first poll that returns it, with an operator in another process sending
    ``2 n`` commands: the station polls at 1 kHz for the first ``n``, then busy-polls."""
    proc = subprocess.Popen([sys.executable, "-c", PROBE_OPERATOR, endpoint, str(2 * n)])
    seen: set[int] = set()
    slow: list[float] = []
    busy: list[float] = []
    try:
        while proc.poll() is None:
            cmd, _ = station.poll(time.monotonic())
            if cmd is not None and cmd.seq not in seen:
                seen.add(cmd.seq)
                (slow if cmd.seq < n else busy).append(time.time() - cmd.stamp)
            if not seen or max(seen) < n - 1:
                time.sleep(0.001)
    finally:
        proc.kill()
        proc.wait(timeout=5.0)
    return sorted(slow), sorted(busy)


@pytest.mark.zenoh
def test_measure_command_latency_and_state_rate(endpoint: str, station: StationLink) -> None:
    """Measured, not asserted: command → poll latency with the station polling at 1 kHz (and
    busy-polling: the transport and decoding alone), and the state publishing rate."""

    def summary(values: list[float]) -> str:
        p99 = values[min(len(values) - 1, int(0.99 * len(values)))]
        return f"median {1e3 * statistics.median(values):.3f} ms, p99 {1e3 * p99:.3f} ms"

    at_1khz, busy = _latencies(station, endpoint, 200)
    with operator_session(endpoint) as session:
        assert station_seen(session)
        delivered = [0]
        counter = session.declare_subscriber(
            station.keys.state, lambda _s: delivered.__setitem__(0, delivered[0] + 1)
        )
        time.sleep(0.1)
        count, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 0.5:
            station.publish_state({**STATE, "t": float(count)})
            count += 1
        rate = count / (time.perf_counter() - t0)
        wait_until(lambda: delivered[0] >= count, 2.0)
        counter.undeclare()
    print(
        f"\ncommand -> poll, station polling at 1 kHz: {summary(at_1khz)} ({len(at_1khz)} "
        f"commands); busy-polling: {summary(busy)}\nstate published at {rate:,.0f}/s "
        f"(encode + put), {delivered[0]:,} of {count:,} delivered"
    )
    assert at_1khz and busy
