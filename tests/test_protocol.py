"""The operator protocol: keys, codecs, rejection reasons, the command gate and the rate-limited log."""

from __future__ import annotations

import json
import logging
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleop_vf.link.gate import CommandGate, clip_norm
from teleop_vf.link.protocol import (
    FRAMES,
    HOLD_REASONS,
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    REJECTION_REASONS,
    Command,
    Keys,
    Rejected,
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
    encode_point_params,
    encode_state,
    encode_twist_cdr,
)
from teleop_vf.logs import RateLimitedLog

VALID = {
    "seq": 3,
    "stamp": 12.5,
    "linear": [0.1, -0.2, 0.0],
    "angular": [0.0, 0.0, 0.5],
    "frame": "world",
    "enable": True,
}


def payload(**changes: object) -> bytes:
    """A valid JSON command with fields changed (a value of ... deletes the field)."""
    obj = {**VALID, **changes}
    return json.dumps({k: v for k, v in obj.items() if v is not ...}).encode()


def reason_of(data: bytes) -> str:
    with pytest.raises(Rejected) as info:
        decode_command(data)
    assert info.value.reason in REJECTION_REASONS
    return info.value.reason


def cmd(seq: int, operator: str | None = "alice", enable: bool = True, **kw: object) -> Command:
    return Command(
        seq=seq,
        stamp=0.0,
        linear=kw.pop("linear", (0.1, 0.0, 0.0)),
        angular=kw.pop("angular", (0.0, 0.0, 0.0)),
        enable=enable,
        operator=operator,
        **kw,
    )


# ------------------------------------------------------------------------------------ keys


def test_keys_default_station() -> None:
    keys = Keys()
    assert keys.cmd == "teleop_vf/@v1/sim/cmd"
    assert keys.state == "teleop_vf/@v1/sim/state"
    assert keys.feedback == "teleop_vf/@v1/sim/feedback"
    assert keys.diag == "teleop_vf/@v1/sim/diag"
    assert keys.config == "teleop_vf/@v1/sim/config"
    assert keys.field == "teleop_vf/@v1/sim/field"
    assert keys.alive_station == "teleop_vf/@v1/sim/alive/station"
    assert keys.alive_operator("op-1") == "teleop_vf/@v1/sim/alive/operator/op-1"
    assert keys.alive_operators == "teleop_vf/@v1/sim/alive/operator/*"
    assert keys.ros_twist == "cmd_vel"
    assert Keys("lab2", ros_twist="robot/cmd_vel").cmd == "teleop_vf/@v1/lab2/cmd"


def test_keys_operator_of_token_key() -> None:
    keys = Keys()
    assert keys.operator_of(keys.alive_operator("bob")) == "bob"
    assert keys.operator_of(keys.alive_station) is None
    assert keys.operator_of(Keys("other").alive_operator("bob")) is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a#", "a?b", "@v1", "a b", "x" * 65, None])
def test_keys_reject_bad_station_names(bad: object) -> None:
    with pytest.raises(ValueError) as info:
        Keys(bad)  # type: ignore[arg-type]
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("bad", ["", "/cmd_vel", "cmd_vel/", "a//b", "cmd/*", "a$b"])
def test_keys_reject_bad_ros_key(bad: str) -> None:
    with pytest.raises(ValueError):
        Keys(ros_twist=bad)


def test_keys_reject_bad_operator_id() -> None:
    with pytest.raises(ValueError):
        Keys().alive_operator("a/b")


def test_keys_are_valid_zenoh_key_expressions() -> None:
    import zenoh

    keys = Keys()
    for key in (keys.cmd, keys.state, keys.diag, keys.alive_station, keys.ros_twist):
        zenoh.KeyExpr(key)
    pattern = zenoh.KeyExpr(keys.alive_operators)
    assert pattern.intersects(zenoh.KeyExpr(keys.alive_operator("bob")))
    assert not pattern.intersects(zenoh.KeyExpr(keys.alive_station))
    # @v1 is a verbatim chunk: a wildcard over versions does not reach it by accident.
    assert not zenoh.KeyExpr("teleop_vf/*/sim/cmd").intersects(zenoh.KeyExpr(keys.cmd))
    selector = zenoh.Selector(keys.field_selector((0.6, 0.0, 0.2)))
    assert decode_point_params(str(selector.parameters)) == (0.6, 0.0, 0.2)


# ------------------------------------------------------------------------ JSON commands


def test_decode_valid_command() -> None:
    c = decode_command(payload(assist=0.5, operator="alice"))
    assert c == Command(3, 12.5, (0.1, -0.2, 0.0), (0.0, 0.0, 0.5), "world", True, 0.5, "alice")
    assert c.source == "json"
    assert decode_command(payload()).assist is None
    assert decode_command(payload()).operator is None


def test_command_round_trip() -> None:
    c = Command(7, 1.25, (1e-3, 2.0, -3.5), (0.1, 0.2, 0.3), "tool", False, 1.0, "op.7")
    data = encode_command(c)
    assert decode_command(data) == c
    assert b" " not in data and b"NaN" not in data
    assert json.loads(data)["v"] == PROTOCOL_VERSION


def test_encode_command_refuses_non_finite() -> None:
    with pytest.raises(ValueError):
        encode_command(cmd(0, linear=(math.nan, 0.0, 0.0)))


def test_ignores_unknown_keys_and_accepts_version_1() -> None:
    assert decode_command(payload(future={"x": 1}, v=1)).seq == 3
    assert decode_command(payload(stamp=5)).stamp == 5.0  # an integer stamp is a number
    assert decode_command(payload(assist=None)).assist is None


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (payload(pad="x" * (70 * 1024)), "too_large"),
        (b"\xff\xfe{}", "malformed"),
        (b'{"seq": 1,', "malformed"),
        (b"", "malformed"),
        (b"[1, 2, 3]", "malformed"),
        (b'"cmd"', "malformed"),
        (b"[" * 100_000, "too_large"),
        (b"[" * 30_000 + b"]" * 30_000, "malformed"),
        (payload(enable=...), "missing_field"),
        (payload(seq=...), "missing_field"),
        (payload(linear=...), "missing_field"),
        (payload(seq=True), "wrong_type"),
        (payload(seq=1.0), "wrong_type"),
        (payload(seq="1"), "wrong_type"),
        (payload(seq=-1), "out_of_range"),
        (payload(seq=2**64), "out_of_range"),
        (payload(stamp="12.5"), "wrong_type"),
        (payload(stamp=None), "wrong_type"),
        (payload(linear=[0.1, 0.2]), "wrong_type"),
        (payload(linear=[0.1, 0.2, 0.3, 0.4]), "wrong_type"),
        (payload(linear=[0.1, "0.2", 0.3]), "wrong_type"),
        (payload(angular=[0.1, True, 0.3]), "wrong_type"),
        (payload(angular={"x": 1}), "wrong_type"),
        (payload(enable=1), "wrong_type"),
        (payload(enable="true"), "wrong_type"),
        (payload(frame=1), "wrong_type"),
        (payload(frame="base"), "unknown_frame"),
        (payload(frame="World"), "unknown_frame"),
        (payload(assist=1.5), "out_of_range"),
        (payload(assist=-0.1), "out_of_range"),
        (payload(assist="0.5"), "wrong_type"),
        (payload(operator=5), "wrong_type"),
        (payload(operator="a/b"), "bad_operator"),
        (payload(operator="ros"), "bad_operator"),
        (payload(v=2), "version"),
        (payload(v=True), "version"),
        (payload(v="1"), "version"),
    ],
)
def test_rejection_reasons(data: bytes, reason: str) -> None:
    assert reason_of(data) == reason


@pytest.mark.parametrize(
    "literal",
    [
        b'{"seq":1,"stamp":NaN,"linear":[0,0,0],"angular":[0,0,0],"frame":"world","enable":true}',
        b'{"seq":1,"stamp":0,"linear":[Infinity,0,0],"angular":[0,0,0],"frame":"world","enable":true}',
        b'{"seq":1,"stamp":0,"linear":[0,0,0],"angular":[0,-Infinity,0],"frame":"world","enable":true}',
        b'{"seq":1,"stamp":0,"linear":[1e400,0,0],"angular":[0,0,0],"frame":"world","enable":true}',
        b'{"seq":1,"stamp":-1e400,"linear":[0,0,0],"angular":[0,0,0],"frame":"world","enable":true}',
        b'{"seq":1,"stamp":0,"linear":[0,0,0],"angular":[0,0,0],"frame":"world","enable":true,"assist":NaN}',
        b'{"seq":1,"stamp":0,"linear":[0,0,0],"angular":[0,0,0],"frame":"world","enable":true,"x":NaN}',
    ],
)
def test_non_finite_numbers_rejected(literal: bytes) -> None:
    assert reason_of(literal) == "non_finite"


def test_huge_integer_overflows_to_non_finite() -> None:
    assert reason_of(payload(stamp=10**400)) == "non_finite"


def test_payload_limit_is_inclusive_and_bytes_like_accepted() -> None:
    data = payload()
    padded = data[:-1] + b" " * (MAX_PAYLOAD - len(data)) + b"}"
    assert len(padded) == MAX_PAYLOAD and decode_command(padded).seq == 3
    assert decode_command(memoryview(data)).seq == 3
    assert decode_command(bytearray(data)).seq == 3
    assert reason_of("{}") == "malformed"  # type: ignore[arg-type]


def test_rejected_str_and_pickle() -> None:
    import pickle

    exc = Rejected("wrong_type", "seq must be an integer")
    assert str(exc) == "wrong_type: seq must be an integer"
    again = pickle.loads(pickle.dumps(exc))
    assert (again.reason, again.detail) == ("wrong_type", "seq must be an integer")


# ------------------------------------------------------------------------------ CDR twist


def test_twist_cdr_layout_little_endian() -> None:
    data = bytes([0, 1, 0, 0]) + struct.pack("<6d", 0.1, 0.2, 0.3, -1.0, -2.0, -3.0)
    assert len(data) == 52
    c = decode_twist_cdr(data, seq=9, stamp=4.5)
    assert c == Command(9, 4.5, (0.1, 0.2, 0.3), (-1.0, -2.0, -3.0), "world", True, source="ros")
    assert encode_twist_cdr((0.1, 0.2, 0.3), (-1.0, -2.0, -3.0)) == data


def test_twist_cdr_big_endian() -> None:
    data = bytes(4) + struct.pack(">6d", 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    c = decode_twist_cdr(data, seq=0, stamp=0.0)
    assert (c.linear, c.angular) == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert encode_twist_cdr((1, 2, 3), (4, 5, 6), big_endian=True) == data


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (encode_twist_cdr((0, 0, 0), (0, 0, 0))[:51], "malformed"),
        (encode_twist_cdr((0, 0, 0), (0, 0, 0)) + b"\0", "malformed"),
        (b"", "malformed"),
        (b"\x00\x02\x00\x00" + bytes(48), "malformed"),
        (b"\x01\x01\x00\x00" + bytes(48), "malformed"),
        (encode_twist_cdr((math.nan, 0, 0), (0, 0, 0)), "non_finite"),
        (encode_twist_cdr((0, 0, 0), (0, 0, math.inf)), "non_finite"),
        (bytes(MAX_PAYLOAD + 1), "too_large"),
    ],
)
def test_twist_cdr_rejections(data: bytes, reason: str) -> None:
    with pytest.raises(Rejected) as info:
        decode_twist_cdr(data, seq=0, stamp=0.0)
    assert info.value.reason == reason


# ------------------------------------------------------------- state, feedback, diag, JSON

STATE = {
    "t": 1.5,
    "seq_applied": 4,
    "tool_position": (0.6, 0.0, 0.2),
    "tool_velocity": [0.0, 0.01, math.nan],
    "contact": True,
    "normal_force": 5.0,
    "force_setpoint": 5.0,
    "speed_setpoint": math.inf,
    "region": "target",
    "guidance": [1.0, 0.0, 0.0],
    "hold": False,
    "hold_reason": None,
    "assist": 0.7,
    "operator": "alice",
}


def test_state_round_trip_replaces_non_finite_by_null() -> None:
    data = encode_state(STATE)
    assert b"NaN" not in data and b"Infinity" not in data
    state = decode_state(data)
    assert state["tool_position"] == [0.6, 0.0, 0.2]
    assert state["tool_velocity"] == [0.0, 0.01, None]
    assert state["speed_setpoint"] is None
    assert state["operator"] == "alice" and state["v"] == PROTOCOL_VERSION


def test_state_accepts_numpy_values() -> None:
    import numpy as np

    state = decode_state(
        encode_state({**STATE, "tool_position": np.array([0.1, np.nan, 0.3]), "t": np.float32(2)})
    )
    assert state["tool_position"] == [0.1, None, 0.3] and state["t"] == 2.0


def test_state_requires_its_fields() -> None:
    with pytest.raises(ValueError, match="hold_reason"):
        encode_state({k: v for k, v in STATE.items() if k != "hold_reason"})
    with pytest.raises(Rejected) as info:
        decode_state(b'{"t": 1.0}')
    assert info.value.reason == "missing_field"
    with pytest.raises(Rejected) as info:
        decode_state(b'{"t": NaN}')
    assert info.value.reason == "non_finite"


def test_feedback_and_diag_round_trip() -> None:
    fb = {"t": 0.5, "force": [0.0, 0.0, -5.0], "torque": [0.0, 0.0, 0.0]}
    assert decode_feedback(encode_feedback(fb)) == {"v": 1, **fb}
    gate = CommandGate(0.5, 1.0)
    gate.reject("malformed")
    diag = decode_diag(encode_diag({"t": 2.0, **gate.stats()}))
    assert diag["rejected"] == 1 and diag["rejected_by_reason"] == {"malformed": 1}
    assert diag["operator"] is None
    with pytest.raises(ValueError):
        encode_feedback({"t": 0.0})


def test_generic_json_and_point_params() -> None:
    assert decode_json(encode_json({"a": (1, math.nan)})) == {"a": [1, None]}
    with pytest.raises(TypeError):
        encode_json({"a": object()})
    assert decode_point_params(encode_point_params((0.6, 0.0, 0.2))) == (0.6, 0.0, 0.2)
    assert decode_point_params("x=0.6;y=0.0;z=0.2") == (0.6, 0.0, 0.2)
    for bad, reason in [("x=1;y=2", "missing_field"), ("x=a;y=0;z=0", "wrong_type")]:
        with pytest.raises(Rejected) as info:
            decode_point_params(bad)
        assert info.value.reason == reason
    with pytest.raises(Rejected) as info:
        decode_point_params("x=nan;y=0;z=1e400")
    assert info.value.reason == "non_finite"


# ----------------------------------------------------------------------------- the gate


def test_gate_holds_before_any_command() -> None:
    gate = CommandGate(0.5, 1.0)
    assert gate.active(0.0) == (None, "no_command")


def test_gate_timeout_after_0_2_s() -> None:
    gate = CommandGate(0.5, 1.0, timeout=0.2)
    accepted = gate.offer(cmd(0), now=10.0)
    assert accepted is not None
    assert gate.active(10.1) == (accepted, None)
    assert gate.active(10.2) == (accepted, None)
    assert gate.active(10.21) == (None, "timeout")
    assert gate.offer(cmd(1), now=10.3) is not None
    assert gate.active(10.3)[1] is None


def test_gate_deadman() -> None:
    gate = CommandGate(0.5, 1.0)
    assert gate.offer(cmd(0, enable=False), now=0.0) is not None
    assert gate.active(0.05) == (None, "deadman")
    gate.offer(cmd(1, enable=True), now=0.1)
    assert gate.active(0.1)[0] is not None


def test_gate_drops_stale_and_duplicate_seq() -> None:
    gate = CommandGate(0.5, 1.0)
    assert gate.offer(cmd(5), 0.0) is not None
    assert gate.offer(cmd(5), 0.01) is None
    assert gate.offer(cmd(4), 0.02) is None
    assert gate.offer(cmd(6), 0.03) is not None
    stats = gate.stats()
    assert stats["accepted"] == 2
    assert stats["rejected"] == 2 and stats["rejected_by_reason"] == {"stale_seq": 2}


def test_gate_clips_by_norm_keeping_direction() -> None:
    gate = CommandGate(linear_limit=0.5, angular_limit=1.0)
    out = gate.offer(cmd(0, linear=(3.0, 4.0, 0.0), angular=(0.0, 0.0, -2.0)), 0.0)
    assert out is not None
    assert out.linear == pytest.approx((0.3, 0.4, 0.0))
    assert out.angular == pytest.approx((0.0, 0.0, -1.0))
    assert math.hypot(*out.linear) <= 0.5 and math.hypot(*out.angular) <= 1.0
    small = gate.offer(cmd(1, linear=(0.1, 0.0, 0.0)), 0.01)
    assert small is not None and small.linear == (0.1, 0.0, 0.0)


def test_clip_norm_huge_and_zero_vectors() -> None:
    big = clip_norm((1.7e308, 1.7e308, -1.7e308), 1.0)
    assert math.hypot(*big) <= 1.0
    assert big == pytest.approx((3**-0.5, 3**-0.5, -(3**-0.5)))
    assert clip_norm((0.0, 0.0, 0.0), 1.0) == (0.0, 0.0, 0.0)
    assert clip_norm((5.0, 0.0, 0.0), 0.0) == (0.0, 0.0, 0.0)


def test_gate_one_operator_in_charge_until_released() -> None:
    gate = CommandGate(0.5, 1.0)
    assert gate.offer(cmd(0, "alice"), 0.0) is not None
    assert gate.offer(cmd(0, "bob"), 0.01) is None
    assert gate.in_charge == "alice"
    assert gate.stats()["rejected_by_reason"] == {"not_in_charge": 1}
    gate.release("bob")  # not in charge: nothing changes
    assert gate.active(0.02)[1] is None
    gate.release("alice")
    assert gate.active(0.02) == (None, "operator_lost")
    assert gate.stats()["operator"] is None
    assert gate.offer(cmd(1, "bob"), 0.03) is not None
    assert gate.in_charge == "bob" and gate.active(0.03)[1] is None
    assert gate.offer(cmd(5, "alice"), 0.04) is None


def test_gate_released_operator_may_restart_its_seq() -> None:
    gate = CommandGate(0.5, 1.0)
    gate.offer(cmd(100, "alice"), 0.0)
    gate.release("alice")
    assert gate.offer(cmd(0, "alice"), 0.1) is not None


def test_gate_takeover_when_liveliness_says_gone() -> None:
    alive = {"alice", "bob"}
    gate = CommandGate(0.5, 1.0)
    gate.offer(cmd(0, "alice"), 0.0, alive.__contains__)
    assert gate.offer(cmd(0, "bob"), 0.01, alive.__contains__) is None
    alive.discard("alice")
    assert gate.offer(cmd(1, "bob"), 0.02, alive.__contains__) is not None
    assert gate.in_charge == "bob"


def test_gate_ros_twist_counts_as_operator_ros() -> None:
    gate = CommandGate(0.5, 1.0)
    twist = decode_twist_cdr(encode_twist_cdr((1.0, 0, 0), (0, 0, 0)), seq=0, stamp=0.0)
    out = gate.offer(twist, 0.0)
    assert out is not None and out.linear == pytest.approx((0.5, 0.0, 0.0))
    assert gate.in_charge == "ros" and gate.active(0.1)[1] is None  # a Twist is enabled
    assert gate.offer(cmd(0, "alice"), 0.1) is None  # ros still streaming
    # No liveliness token for ROS: once its Twists stop for the timeout, another may take over.
    assert gate.offer(cmd(1, "alice"), 0.25) is not None
    assert gate.in_charge == "alice"


def test_gate_rejects_non_finite_and_counts_decoder_rejections() -> None:
    gate = CommandGate(0.5, 1.0)
    assert gate.offer(cmd(0, linear=(math.nan, 0.0, 0.0)), 0.0) is None
    gate.reject("malformed")
    gate.reject("malformed")
    assert gate.stats() == {
        "accepted": 0,
        "rejected": 3,
        "rejected_by_reason": {"non_finite": 1, "malformed": 2},
        "operator": None,
    }


@pytest.mark.parametrize("args", [(-1.0, 1.0), (1.0, math.nan), (1.0, 1.0, 0.0)])
def test_gate_rejects_bad_limits(args: tuple[float, ...]) -> None:
    with pytest.raises(ValueError):
        CommandGate(*args)


# --------------------------------------------------------------------------- rate limiting


def test_rate_limited_log(caplog: pytest.LogCaptureFixture) -> None:
    clock = [0.0]
    log = RateLimitedLog(logging.getLogger("test.protocol"), clock=lambda: clock[0])
    with caplog.at_level(logging.WARNING, logger="test.protocol"):
        assert log.log("malformed", "bad payload from %s", "x")
        assert not log.log("malformed", "bad payload from %s", "y")
        assert log.log("too_large", "70 KiB")
        clock[0] = 0.99
        assert not log.log("malformed", "again")
        clock[0] = 1.0
        assert log.log("malformed", "100% again")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == [
        "malformed: bad payload from x",
        "too_large: 70 KiB",
        "malformed: 100% again (2 similar suppressed)",
    ]


# ------------------------------------------------------------------------------ properties

finite = st.floats(allow_nan=False, allow_infinity=False)
numbers = st.one_of(st.floats(), st.integers(), st.booleans(), st.just(10**400))
json_values = st.recursive(
    st.none() | st.booleans() | numbers | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4)
    ),
    max_leaves=12,
)
field_values = st.one_of(
    json_values,
    st.lists(numbers, min_size=2, max_size=4),
    st.sampled_from([*FRAMES, "base"]),
)
command_like = st.dictionaries(
    st.sampled_from([*VALID, "assist", "operator", "v", "extra"]), field_values, max_size=10
).map(lambda d: {**VALID, **d})


def check_decoded(data: bytes) -> None:
    try:
        c = decode_command(data)
    except Rejected as exc:
        assert exc.reason in REJECTION_REASONS
        return
    assert isinstance(c, Command) and c.frame in FRAMES and isinstance(c.enable, bool)
    assert type(c.seq) is int and c.seq >= 0
    assert all(math.isfinite(v) for v in (c.stamp, *c.linear, *c.angular))
    assert c.assist is None or 0.0 <= c.assist <= 1.0


@given(st.binary(max_size=300))
def test_any_bytes_decode_or_reject(data: bytes) -> None:
    check_decoded(data)


@given(json_values)
def test_any_json_decode_or_reject(value: object) -> None:
    check_decoded(json.dumps(value).encode())


@given(command_like)
def test_command_like_objects_decode_or_reject(obj: dict) -> None:
    check_decoded(json.dumps(obj).encode())  # allow_nan: emits NaN/Infinity literals


@given(st.binary(max_size=80), st.sampled_from([b"", b"\x00\x01\x00\x00", b"\x00\x00\x00\x00"]))
def test_any_bytes_twist_decode_or_reject(data: bytes, header: bytes) -> None:
    try:
        c = decode_twist_cdr(header + data, seq=0, stamp=0.0)
    except Rejected:
        return
    assert all(math.isfinite(v) for v in (*c.linear, *c.angular))


vectors = st.tuples(finite, finite, finite)
offers = st.lists(
    st.tuples(
        st.sampled_from(["offer", "offer", "offer", "release"]),
        st.sampled_from(["alice", "bob", None]),  # None: a ROS Twist
        st.integers(0, 6),  # seq
        vectors,
        vectors,
        st.booleans(),  # enable
        st.floats(0.0, 0.3),  # time step
    ),
    max_size=40,
)


@given(offers, st.floats(0.0, 10.0), st.floats(0.0, 10.0), st.floats(0.05, 1.0))
def test_gate_invariants(
    ops: list, linear_limit: float, angular_limit: float, timeout: float
) -> None:
    gate = CommandGate(linear_limit, angular_limit, timeout)
    now, last_accept = 0.0, None
    for kind, who, seq, lin, ang, enable, dt in ops:
        now += dt
        if kind == "release":
            if (who or "ros") == gate.in_charge:
                last_accept = None
            gate.release(who or "ros")
        else:
            source = "json" if who else "ros"
            c = Command(seq, now, lin, ang, "world", enable or source == "ros", None, who, source)
            if gate.offer(c, now) is not None:
                last_accept = now
        for t in (now, now + timeout / 2, now + timeout * 1.01):
            active, hold = gate.active(t)
            assert (active is None) != (hold is None) and (hold is None or hold in HOLD_REASONS)
            if active is not None:
                assert math.hypot(*active.linear) <= linear_limit
                assert math.hypot(*active.angular) <= angular_limit
                assert active.enable and last_accept is not None and t - last_accept <= timeout
            if last_accept is not None and t - last_accept > timeout:
                assert hold == "timeout"
    stats = gate.stats()
    assert stats["rejected"] == sum(stats["rejected_by_reason"].values())


def test_a_command_times_out_on_whichever_clock_runs_out_first():
    """The station's clock (a simulation's) may run slower or faster than the wall's: a command
    older than the timeout on either is stale."""
    from teleop_vf.link.gate import CommandGate

    gate = CommandGate(0.5, 1.0, timeout=0.2)
    cmd = Command(
        seq=0,
        stamp=0.0,
        linear=(0.01, 0.0, 0.0),
        angular=(0.0, 0.0, 0.0),
        frame="world",
        enable=True,
    )
    assert gate.offer(cmd, now=10.0, wall=100.0) is not None
    assert gate.active(10.1, wall=100.1)[0] is not None
    assert gate.active(10.1, wall=100.3) == (None, "timeout")  # a slow simulation
    assert gate.active(10.3, wall=100.1) == (None, "timeout")  # a fast one
    assert gate.active(10.1)[0] is not None  # without a wall clock, the station's alone
