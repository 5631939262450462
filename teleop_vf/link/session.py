"""zenoh sessions for both ends of the link: :class:`SessionOptions`, :func:`make_config` and
:func:`open_session` build one from endpoints, an optional json5 configuration file (routers,
TLS, access control) and a few overrides. Multicast scouting is off by default: peers meet
through explicit endpoints. :class:`LinkError` is a link failure reported as one line."""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from teleop_vf.errors import TeleopVFError, first_line

MODES = ("peer", "client", "router")


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")


_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9\-]*)/(?P<addr>[^?#]+)(\?[^#]*)?(#.*)?")


_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[A-Za-z0-9.\-_]+):(?P<port>[0-9]{1,5})")


class LinkError(TeleopVFError, RuntimeError):
    """A link failure reported as one line: no reply, an error reply, a session that won't open."""


def zenoh_error_line(exc: BaseException) -> str:
    """The first line of a (zenoh) error, without the Rust source location."""
    return re.sub(r" at /\S+\.rs:\d+\.?", "", first_line(exc))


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
        raise ValueError(f"zenoh config {options.config_file}: {zenoh_error_line(exc)}") from None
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
            raise ValueError(f"zenoh config {key}={value!r}: {zenoh_error_line(exc)}") from None
    return conf


@contextmanager
def open_session(options: SessionOptions) -> Iterator[zenoh.Session]:
    """Open a zenoh session and close it on exit (an unclosed session can hang the process)."""
    conf = make_config(options)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ValueError(f"cannot open the zenoh session: {zenoh_error_line(exc)}") from None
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
