"""The operator protocol, version 1: key expressions, message codecs and the command gate.

Everything here is pure (no zenoh session, no threads): the station and the operator tools open
sessions elsewhere and use these names, codecs and the :class:`CommandGate` admission logic.

Keys live under ``teleop_vf/@v1/<station>/``. ``@v1`` is a zenoh *verbatim* chunk: a wildcard
such as ``teleop_vf/*/sim/cmd`` does not match it, so a client of another protocol version never
subscribes to version-1 traffic by accident.

Incoming commands are untrusted: :func:`decode_command` and :func:`decode_twist_cdr` either return
a :class:`Command` whose numbers are all finite or raise :class:`Rejected` with a short reason code
(one of :data:`REJECTION_REASONS`), never another exception.
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

from teleop_vf.errors import TeleopVFError

PROTOCOL_VERSION = 1
MAX_PAYLOAD = 64 * 1024
ROOT = "teleop_vf"
DEFAULT_STATION = "sim"
#: Where a station listens and operators connect by default.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_ROS_TWIST = "cmd_vel"
ROS_OPERATOR = "ros"  # the operator id of ROS 2 Twist commands, which carry none
ANONYMOUS_OPERATOR = "anonymous"  # the operator id of JSON commands without "operator"
RESERVED_OPERATORS = (ROS_OPERATOR, ANONYMOUS_OPERATOR)

# Reason codes of rejected commands (Rejected.reason and the diag counters).
REJECTION_REASONS = (
    "too_large",
    "malformed",
    "missing_field",
    "wrong_type",
    "non_finite",
    "unknown_frame",
    "out_of_range",
    "version",
    "bad_operator",
    "stale_seq",
    "not_in_charge",
)
# Why the station holds still instead of applying a command.
HOLD_REASONS = ("no_command", "timeout", "deadman", "operator_lost")

COMMAND_FIELDS = ("seq", "stamp", "linear", "angular", "frame", "enable")
STATE_FIELDS = (
    "t",
    "seq_applied",
    "tool_position",
    "tool_velocity",
    "contact",
    "normal_force",
    "force_setpoint",
    "speed_setpoint",
    "region",
    "guidance",
    "hold",
    "hold_reason",
)
FEEDBACK_FIELDS = ("t", "force", "torque")
DIAG_FIELDS = ("t", "accepted", "rejected", "rejected_by_reason", "operator")

MAX_SEQ = 2**63 - 1
MAX_NAME = 64
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
_KEY = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")

Vec3 = tuple[float, float, float]
#: The frame of a command's velocities.
Frame = Literal["world", "tool"]
FRAMES: tuple[Frame, ...] = get_args(Frame)
Source = Literal["json", "ros"]


class Rejected(TeleopVFError):
    """An incoming message that cannot be used; ``reason`` is a code from :data:`REJECTION_REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}" if self.detail else self.reason


# --------------------------------------------------------------------------------------------
# Key expressions


def is_valid_name(name: object) -> bool:
    """Whether ``name`` can be one key chunk (a station or operator id): letters, digits, ``_.-``."""
    return isinstance(name, str) and len(name) <= MAX_NAME and _NAME.fullmatch(name) is not None


def check_name(name: object, what: str = "station name") -> str:
    """Return ``name`` if it is a valid key chunk, else raise a one-line ValueError."""
    if not is_valid_name(name):
        raise ValueError(
            f"{what} {name!r} is not valid: use 1-{MAX_NAME} letters, digits, '_', '-' or '.', "
            "starting with a letter or digit (no '/', '*', '$', '#', '?', '@', spaces)"
        )
    return name  # type: ignore[return-value]


def _check_key(key: object) -> str:
    """Return ``key`` if it is a plain key expression (chunks of names, no wildcards)."""
    if not isinstance(key, str) or _KEY.fullmatch(key) is None:
        raise ValueError(
            f"key expression {key!r} is not valid: use '/'-separated chunks of letters, digits, "
            "'_', '-' or '.' (no wildcards, no leading or trailing '/')"
        )
    return key


@dataclass(frozen=True)
class Keys:
    """The key expressions of one station; ``ros_twist`` is the ROS 2 Twist topic (plain name)."""

    station: str = DEFAULT_STATION
    ros_twist: str = DEFAULT_ROS_TWIST

    def __post_init__(self) -> None:
        check_name(self.station)
        _check_key(self.ros_twist)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/@v{PROTOCOL_VERSION}/{self.station}"

    @property
    def cmd(self) -> str:
        return f"{self.prefix}/cmd"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def feedback(self) -> str:
        return f"{self.prefix}/feedback"

    @property
    def diag(self) -> str:
        return f"{self.prefix}/diag"

    @property
    def config(self) -> str:
        return f"{self.prefix}/config"

    @property
    def field(self) -> str:
        return f"{self.prefix}/field"

    @property
    def alive_station(self) -> str:
        return f"{self.prefix}/alive/station"

    @property
    def alive_operators(self) -> str:
        """Wildcard matching every operator's liveliness token."""
        return f"{self.prefix}/alive/operator/*"

    def alive_operator(self, operator_id: str) -> str:
        """The liveliness token key of one operator."""
        return f"{self.prefix}/alive/operator/{check_name(operator_id, 'operator id')}"

    def operator_of(self, key: str) -> str | None:
        """The operator id of a liveliness token key, or None if ``key`` is not one."""
        head = f"{self.prefix}/alive/operator/"
        rest = str(key)[len(head) :] if str(key).startswith(head) else ""
        return rest if is_valid_name(rest) else None

    def field_selector(self, point: Sequence[float]) -> str:
        """The selector of a ``field`` query at ``point``: ``…/field?x=..;y=..;z=..``."""
        return f"{self.field}?{encode_point_params(point)}"


# --------------------------------------------------------------------------------------------
# Commands


@dataclass(frozen=True)
class Command:
    """One velocity command, from JSON (``source="json"``) or a ROS 2 Twist (``"ros"``)."""

    seq: int
    stamp: float
    linear: Vec3
    angular: Vec3
    frame: Frame = "world"
    enable: bool = True
    assist: float | None = None
    operator: str | None = None
    source: Source = "json"


def operator_id(cmd: Command) -> str:
    """The operator a command counts for: its id, ``ros`` for a Twist, else ``anonymous``."""
    if cmd.operator is not None:
        return cmd.operator
    return ROS_OPERATOR if cmd.source == "ros" else ANONYMOUS_OPERATOR


def _brief(value: object) -> str:
    """A short repr for rejection details (never echo a whole payload)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _reject_constant(name: str) -> float:
    raise Rejected("non_finite", f"{name} literal")


def _as_bytes(payload: object) -> bytes:
    """The payload as bytes, rejecting what is not bytes-like or too large."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise Rejected("malformed", f"payload is {type(payload).__name__}, not bytes")
    data = bytes(payload)
    if len(data) > MAX_PAYLOAD:
        raise Rejected("too_large", f"{len(data)} bytes > {MAX_PAYLOAD}")
    return data


def _load_object(payload: object) -> dict[str, Any]:
    """Parse a JSON object, rejecting NaN/Infinity literals, bad UTF-8 and deep nesting."""
    data = _as_bytes(payload)
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError
        raise Rejected("malformed", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise Rejected("malformed", f"not a JSON object but {type(obj).__name__}")
    if "v" in obj and not (type(obj["v"]) is int and obj["v"] == PROTOCOL_VERSION):
        raise Rejected("version", f"v={_brief(obj['v'])}, this is version {PROTOCOL_VERSION}")
    return obj


def _require(obj: Mapping[str, Any], fields: Sequence[str]) -> None:
    missing = [name for name in fields if name not in obj]
    if missing:
        raise Rejected("missing_field", ", ".join(missing))


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: object, name: str) -> float:
    """A JSON number as a finite float (a huge int overflows to non_finite)."""
    if not _is_number(value):
        raise Rejected("wrong_type", f"{name} must be a number, got {_brief(value)}")
    try:
        number = float(value)  # type: ignore[arg-type]
    except OverflowError:
        raise Rejected("non_finite", f"{name} overflows a float") from None
    if not math.isfinite(number):
        raise Rejected("non_finite", f"{name} is {number}")
    return number


def _vec3(value: object, name: str) -> Vec3:
    if not isinstance(value, list) or len(value) != 3:
        raise Rejected("wrong_type", f"{name} must be a list of 3 numbers, got {_brief(value)}")
    x, y, z = (_finite(v, f"{name}[{i}]") for i, v in enumerate(value))
    return (x, y, z)


def _seq(value: object) -> int:
    if type(value) is not int:
        raise Rejected("wrong_type", f"seq must be an integer, got {_brief(value)}")
    if not 0 <= value <= MAX_SEQ:
        raise Rejected("out_of_range", f"seq {_brief(value)} outside [0, 2**63-1]")
    return value


def _frame(value: object) -> Frame:
    if not isinstance(value, str):
        raise Rejected("wrong_type", f"frame must be a string, got {_brief(value)}")
    if value not in FRAMES:
        raise Rejected("unknown_frame", f"{_brief(value)} is not one of {FRAMES}")
    return value  # type: ignore[return-value]


def _assist(value: object) -> float | None:
    if value is None:
        return None
    assist = _finite(value, "assist")
    if not 0.0 <= assist <= 1.0:
        raise Rejected("out_of_range", f"assist {assist} outside [0, 1]")
    return assist


def _operator(value: object) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise Rejected("wrong_type", f"operator must be a string, got {_brief(value)}")
    if not is_valid_name(value) or value in RESERVED_OPERATORS:
        raise Rejected("bad_operator", f"operator id {_brief(value)} is invalid or reserved")
    return value


def decode_command(payload: bytes) -> Command:
    """Decode a JSON ``cmd`` message; raise :class:`Rejected` if it cannot be used.

    Unknown keys are ignored (forward compatibility); ``"v"``, if present, must be 1.
    """
    obj = _load_object(payload)
    _require(obj, COMMAND_FIELDS)
    if not isinstance(obj["enable"], bool):
        raise Rejected("wrong_type", f"enable must be a boolean, got {_brief(obj['enable'])}")
    return Command(
        seq=_seq(obj["seq"]),
        stamp=_finite(obj["stamp"], "stamp"),
        linear=_vec3(obj["linear"], "linear"),
        angular=_vec3(obj["angular"], "angular"),
        frame=_frame(obj["frame"]),
        enable=obj["enable"],
        assist=_assist(obj.get("assist")),
        operator=_operator(obj.get("operator")),
        source="json",
    )


def _finite_or_raise(values: Sequence[float], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite, got {tuple(values)}")


def encode_command(cmd: Command) -> bytes:
    """Encode a command as compact JSON (with ``"v": 1``); ValueError if a number is not finite."""
    _finite_or_raise((cmd.stamp, *cmd.linear, *cmd.angular), "command numbers")
    obj: dict[str, Any] = {
        "v": PROTOCOL_VERSION,
        "seq": cmd.seq,
        "stamp": cmd.stamp,
        "linear": list(cmd.linear),
        "angular": list(cmd.angular),
        "frame": cmd.frame,
        "enable": cmd.enable,
    }
    if cmd.assist is not None:
        obj["assist"] = cmd.assist
    if cmd.operator is not None:
        obj["operator"] = cmd.operator
    return _dumps(obj)


# --------------------------------------------------------------------------------------------
# ROS 2 geometry_msgs/Twist in CDR

CDR_LE = b"\x00\x01\x00\x00"
CDR_BE = b"\x00\x00\x00\x00"
TWIST_CDR_SIZE = 4 + 6 * 8


def decode_twist_cdr(payload: bytes, seq: int, stamp: float) -> Command:
    """Decode a CDR ``geometry_msgs/Twist`` (52 bytes) into an enabled world-frame command.

    A Twist has no deadman, sequence number or operator: ``seq`` and ``stamp`` are assigned by the
    receiver (arrival order and time) and the command counts for operator ``ros``.
    """
    data = _as_bytes(payload)
    if len(data) != TWIST_CDR_SIZE:
        raise Rejected("malformed", f"Twist is {TWIST_CDR_SIZE} bytes, got {len(data)}")
    header = data[:4]
    if header not in (CDR_LE, CDR_BE):
        raise Rejected("malformed", f"unknown CDR encapsulation {header.hex(' ')}")
    values = struct.unpack("<6d" if header == CDR_LE else ">6d", data[4:])
    if not all(math.isfinite(v) for v in values):
        raise Rejected("non_finite", f"Twist {values}")
    return Command(
        seq=seq,
        stamp=float(stamp),
        linear=values[:3],
        angular=values[3:],
        frame="world",
        enable=True,
        source="ros",
    )


def encode_twist_cdr(
    linear: Sequence[float], angular: Sequence[float], big_endian: bool = False
) -> bytes:
    """Encode a ``geometry_msgs/Twist`` as CDR (little endian unless ``big_endian``)."""
    if len(linear) != 3 or len(angular) != 3:
        raise ValueError("linear and angular must have 3 components each")
    header, fmt = (CDR_BE, ">6d") if big_endian else (CDR_LE, "<6d")
    return header + struct.pack(fmt, *linear, *angular)


# --------------------------------------------------------------------------------------------
# Station → operator messages (state, feedback, diag) and generic JSON replies


def _sanitize(value: Any) -> Any:
    """JSON-ready copy: NaN/inf become None, tuples and arrays lists (numpy via ``tolist``)."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): _sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_sanitize(v) for v in value]
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def encode_json(obj: Mapping[str, Any]) -> bytes:
    """Compact JSON of a mapping with finite numbers only (NaN/inf become null)."""
    return _dumps(_sanitize(obj))


def decode_json(payload: bytes) -> dict[str, Any]:
    """Decode a JSON object (``config`` and ``field`` replies); raise :class:`Rejected`."""
    return _load_object(payload)


def _encode_message(message: Mapping[str, Any], fields: Sequence[str], what: str) -> bytes:
    missing = [name for name in fields if name not in message]
    if missing:
        raise ValueError(f"{what} message lacks {', '.join(missing)}")
    return encode_json({"v": PROTOCOL_VERSION, **message})


def _decode_message(payload: bytes, fields: Sequence[str]) -> dict[str, Any]:
    obj = _load_object(payload)
    _require(obj, fields)
    return obj


def encode_state(state: Mapping[str, Any]) -> bytes:
    """Encode a ``state`` message (needs every field of :data:`STATE_FIELDS`; extras kept)."""
    return _encode_message(state, STATE_FIELDS, "state")


def decode_state(payload: bytes) -> dict[str, Any]:
    """Decode a ``state`` message; raise :class:`Rejected` if malformed or incomplete."""
    return _decode_message(payload, STATE_FIELDS)


def encode_feedback(feedback: Mapping[str, Any]) -> bytes:
    """Encode a ``feedback`` message: ``t``, ``force`` [3], ``torque`` [3]."""
    return _encode_message(feedback, FEEDBACK_FIELDS, "feedback")


def decode_feedback(payload: bytes) -> dict[str, Any]:
    """Decode a ``feedback`` message; raise :class:`Rejected` if malformed or incomplete."""
    return _decode_message(payload, FEEDBACK_FIELDS)


def encode_diag(diag: Mapping[str, Any]) -> bytes:
    """Encode a ``diag`` message, e.g. ``{"t": t, **gate.stats()}``."""
    return _encode_message(diag, DIAG_FIELDS, "diag")


def decode_diag(payload: bytes) -> dict[str, Any]:
    """Decode a ``diag`` message; raise :class:`Rejected` if malformed or incomplete."""
    return _decode_message(payload, DIAG_FIELDS)


def encode_point_params(point: Sequence[float]) -> str:
    """Selector parameters of a point: ``x=0.6;y=0.0;z=0.2``."""
    x, y, z = (float(v) for v in point)
    _finite_or_raise((x, y, z), "point")
    return f"x={x!r};y={y!r};z={z!r}"


def decode_point_params(params: str) -> Vec3:
    """The point of ``field`` query parameters ``x=..;y=..;z=..``; raise :class:`Rejected`."""
    pairs = dict(item.partition("=")[::2] for item in str(params).split(";") if item)
    _require(pairs, ("x", "y", "z"))
    point = []
    for name in ("x", "y", "z"):
        try:
            value = float(pairs[name])
        except ValueError:
            raise Rejected("wrong_type", f"{name}={_brief(pairs[name])} is not a number") from None
        point.append(_finite(value, name))
    return (point[0], point[1], point[2])


# --------------------------------------------------------------------------------------------
# Station-side admission


# --------------------------------------------------------------------------------------------
# Logging
