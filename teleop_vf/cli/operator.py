"""The operator's subcommands: ``operator keyboard``, ``operator script FILE`` and ``monitor``.

:func:`add_operator_commands` adds them to the ``teleop-vf`` parser. Every tool takes
``--station NAME`` (default ``sim``), ``--connect ENDPOINT`` (repeatable; default
``tcp/127.0.0.1:7447`` when neither an endpoint nor ``--zenoh-config`` is given), ``--listen
ENDPOINT`` (repeatable) and ``--zenoh-config FILE`` (a json5 zenoh configuration, e.g.
``configs/zenoh_mtls_operator.json5``). Bad input (a missing or malformed file, a bad endpoint
or name) is one line on stderr and exit status 2 (the tool functions raise it as a ValueError);
a station that does not answer is reported on stderr with exit status 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from teleop_vf.errors import first_line
from teleop_vf.link.protocol import DEFAULT_ENDPOINT as DEFAULT_CONNECT
from teleop_vf.link.protocol import Keys, check_name

# The tools import zenoh (and PyYAML) when they run, not when the parser is built.
if TYPE_CHECKING:
    from teleop_vf.link.client import StationClient
    from teleop_vf.link.session import LinkError, SessionOptions


def _session_options(args: argparse.Namespace) -> SessionOptions:
    from teleop_vf.link.session import SessionOptions

    connect = tuple(args.connect or ())
    listen = tuple(args.listen or ())
    config = Path(args.zenoh_config) if args.zenoh_config else None
    if not connect and not listen and config is None:
        connect = (DEFAULT_CONNECT,)
    return SessionOptions(listen=listen, connect=connect, config_file=config, lease_ms=1000)


def _operator_id(args: argparse.Namespace, tool: str) -> str:
    return check_name(args.id or f"{tool}-{os.getpid()}", "operator id")


def _link_failed(exc: LinkError) -> int:
    print(f"error: {exc}", file=sys.stderr)
    return 1


def _wait(client: StationClient, seconds: float) -> None:
    from teleop_vf.link.session import LinkError

    if seconds > 0 and not client.wait_for_station(seconds):
        raise LinkError(f"station {client.keys.station!r} not seen within {seconds:g} s")


def run_script(args: argparse.Namespace) -> int:
    """``teleop-vf operator script FILE``."""
    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.script import load_script, play_script
    from teleop_vf.link.session import LinkError, open_session

    script = load_script(args.file)
    keys = Keys(args.station)
    options = _session_options(args)
    operator = _operator_id(args, "script")
    try:
        with open_session(options) as session, OperatorLink(session, keys, operator) as link:
            _wait(link, args.wait)
            report = play_script(link, script)
            diag = link.latest_diag()
    except LinkError as exc:
        return _link_failed(exc)
    tail = (
        f"; station's last diag: accepted {diag.get('accepted')}, rejected {diag.get('rejected')}"
        if diag
        else ""
    )
    print(
        f"{Path(args.file).name}: sent {report.sent} commands in {report.duration:.2f} s "
        f"({script.rate_hz:g} Hz) to station {keys.station} as {operator}{tail}",
        flush=True,
    )
    return 0


def run_monitor(args: argparse.Namespace) -> int:
    """``teleop-vf monitor``."""
    from teleop_vf.link.client import StationClient
    from teleop_vf.link.operator_tools import monitor_loop
    from teleop_vf.link.session import LinkError, open_session

    if not 0.0 < args.rate <= 100.0:
        raise ValueError(f"--rate must be in (0, 100] Hz, got {args.rate:g}")
    keys = Keys(args.station)
    options = _session_options(args)
    try:
        with open_session(options) as session, StationClient(session, keys) as client:
            monitor_loop(
                client,
                sys.stdout,
                once=args.once,
                as_json=args.json,
                rate_hz=args.rate,
                timeout=args.timeout,
            )
    except LinkError as exc:
        return _link_failed(exc)
    return 0


def run_keyboard(args: argparse.Namespace) -> int:
    """``teleop-vf operator keyboard``."""
    import curses

    from teleop_vf.link.client import OperatorLink
    from teleop_vf.link.operator_tools import keyboard_loop
    from teleop_vf.link.session import LinkError, open_session

    keys = Keys(args.station)
    options = _session_options(args)
    operator = _operator_id(args, "keyboard")
    if not sys.stdin.isatty():
        raise ValueError("operator keyboard needs a terminal (stdin is not a tty)")
    try:
        with open_session(options) as session, OperatorLink(session, keys, operator) as link:
            _wait(link, args.wait)
            title = f"teleop-vf keyboard: station {keys.station}, operator {operator}"
            curses.wrapper(lambda screen: keyboard_loop(link, screen, title=title))
    except LinkError as exc:
        return _link_failed(exc)
    return 0


def _exit_2_on_bad_input(tool: Callable[[argparse.Namespace], int]) -> Callable[..., int]:
    """``tool`` for a CLI: a ValueError (bad input) becomes one line on stderr and status 2."""

    def run(args: argparse.Namespace) -> int:
        try:
            return tool(args)
        except ValueError as exc:
            print(f"error: {first_line(exc)}", file=sys.stderr)
            return 2

    run.__doc__ = tool.__doc__
    return run


def _common_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--station", default="sim", help="station name (default sim)")
    common.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT})",
    )
    common.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="zenoh endpoint to listen on"
    )
    common.add_argument(
        "--zenoh-config", metavar="FILE", help="json5 zenoh configuration (TLS, routers, ACL)"
    )
    return common


def add_operator_commands(subparsers: Any) -> None:
    """Add ``operator keyboard``, ``operator script FILE`` and ``monitor`` to ``subparsers``
    (the object ``add_subparsers`` returned). Each leaf parser sets ``run(args) -> status``, which
    prints bad input (a ValueError) as one line and returns 2, and ``tool``, the same function
    letting the ValueError through."""
    common = _common_options()
    operator = subparsers.add_parser("operator", help="drive a station over zenoh")
    tools = operator.add_subparsers(dest="operator_command", required=True)

    def operator_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--id", help="operator id (default <tool>-<pid>)")
        p.add_argument(
            "--wait",
            type=float,
            default=5.0,
            metavar="SECONDS",
            help="wait this long for the station first (default 5; 0: don't)",
        )

    kb = tools.add_parser(
        "keyboard", parents=[common], help="drive from the terminal (curses; arrows/WASD)"
    )
    operator_options(kb)
    kb.set_defaults(run=_exit_2_on_bad_input(run_keyboard), tool=run_keyboard)

    sc = tools.add_parser("script", parents=[common], help="play a scripted operator (YAML)")
    sc.add_argument("file", metavar="FILE", help="script: {rate_hz, steps: [...]}")
    operator_options(sc)
    sc.set_defaults(run=_exit_2_on_bad_input(run_script), tool=run_script)

    mon = subparsers.add_parser(
        "monitor", parents=[common], help="print a station's state and diagnostics"
    )
    mon.add_argument("--once", action="store_true", help="print one state and exit")
    mon.add_argument("--json", action="store_true", help="print JSON lines")
    mon.add_argument("--rate", type=float, default=5.0, help="lines per second (default 5)")
    mon.add_argument(
        "--timeout", type=float, default=5.0, help="--once: seconds to wait for a state"
    )
    mon.set_defaults(run=_exit_2_on_bad_input(run_monitor), tool=run_monitor)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m teleop_vf.cli.operator operator|monitor ...`` (the CLI's subcommands)."""
    parser = argparse.ArgumentParser(prog="teleop-vf")
    add_operator_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
