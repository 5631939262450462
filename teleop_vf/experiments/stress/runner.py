"""One stress run: a station in a process of its own, one operator over the real zenoh link, and
the station's ``state`` stream recorded.

:func:`run_one` starts ``teleop-vf sim --config C --operator zenoh --no-meshcat --listen
tcp/127.0.0.1:<free port>``, opens a zenoh session to it, holds still (deadman held, zero
velocity) until the station has reported contact for half a second of its clock, maps the
targets of the adversarial operators from the station's ``field`` queries on a grid above the
tool, then plays the operator for ``seconds`` of the station's clock, keeps the deadman
released for ``closing_hold`` seconds of it (every run ends with a hold to measure), waits for
the next ``diag`` and stops the station with SIGINT, as Ctrl-C would (it writes its summary and
exits). Every ``state`` and ``diag`` message is recorded (a FIFO
callback: none is dropped) and written with the station's log into the run's folder.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from teleop_vf.link.client import OperatorLink
from teleop_vf.link.protocol import (
    Command,
    Keys,
    Rejected,
    decode_diag,
    decode_json,
    decode_state,
    encode_command,
)
from teleop_vf.link.session import SessionOptions, free_port, open_session

from .operators import (
    Intrude,
    Message,
    Raw,
    Replay,
    Send,
    StressOperator,
    Targets,
    make_operator,
    targets_from_samples,
)
from .promises import CREASE, SCAN_EDGE, Limits

__all__ = ["RunRecord", "RunSettings", "run_one", "run_seed"]

#: The operator's wall-clock tick (s): it is asked for messages this often.
TICK = 0.005
#: The grid of ``field`` queries that maps the targets: half its side (m), its step (m) and
#: its height above the tool (m).
MAP_HALF_SIDE = 0.12
MAP_STEP = 0.012
MAP_HEIGHT = 0.03
#: Queries in flight at once (the station keeps 16 pending and answers 8 a poll).
MAP_BATCH = 12


class StationFailed(RuntimeError):
    """The station did not start, reach contact or keep running; ``log`` its last lines."""


@dataclass(frozen=True)
class RunSettings:
    """How long to wait (wall seconds) for the station to appear, to reach contact, for a state,
    for the station to stop; the station's simulated seconds beyond the run (``spare``: its
    ``--duration`` is the run's seconds plus that), its own options (``extra`` arguments of
    ``teleop-vf sim``) and the closing hold."""

    start_timeout: float = 300.0
    contact_timeout: float = 180.0
    steady: float = 0.5
    stale_timeout: float = 60.0
    stop_timeout: float = 90.0
    spare: float = 300.0
    extra: tuple[str, ...] = ()
    #: Station seconds the deadman stays released after the operator's run: every run ends
    #: with a hold long enough to measure (its drift and speed count after ``hold_settle``).
    closing_hold: float = 1.0


@dataclass(frozen=True)
class RunRecord:
    """What one run recorded: the station's states and diagnostics (decoded), when the operator
    began (station time), the rejections it provoked by reason, the targets it had, the
    station's exit status and the wall-clock seconds of the run."""

    config: str
    operator: str
    run: int
    seed: int
    seconds: float
    states: tuple[dict[str, Any], ...]
    diags: tuple[dict[str, Any], ...]
    t_start: float
    t_end: float
    provoked: Mapping[str, int]
    targets: Mapping[str, int]
    exit_code: int | None
    station_alive: bool
    wall: float
    sent: int
    error: str | None = None
    command: str = ""


def run_seed(seed: int, run: int, operator: str, config: str) -> list[int]:
    """The generator seed of one run: the same for the same run everywhere."""
    return [seed, run, zlib.crc32(operator.encode()), zlib.crc32(Path(config).name.encode())]


class _Recorder:
    """Every ``state`` and ``diag`` of the station (FIFO callbacks on zenoh's thread)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.states: list[dict[str, Any]] = []
        self.diags: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._arrival = time.monotonic()
        self._subs = [
            session.declare_subscriber(keys.state, self._on(decode_state, self.states)),
            session.declare_subscriber(keys.diag, self._on(decode_diag, self.diags)),
        ]

    def _on(self, decode: Callable[[bytes], dict], into: list) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
            except Rejected:
                return
            with self._lock:
                into.append(msg)
                if into is self.states:
                    self._arrival = time.monotonic()

        return callback

    def latest(self) -> dict[str, Any] | None:
        with self._lock:
            return self.states[-1] if self.states else None

    def latest_diag(self) -> dict[str, Any] | None:
        with self._lock:
            return self.diags[-1] if self.diags else None

    def state_age(self) -> float:
        with self._lock:
            return time.monotonic() - self._arrival

    def snapshot(self) -> tuple[tuple[dict, ...], tuple[dict, ...]]:
        with self._lock:
            return tuple(self.states), tuple(self.diags)

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


class _Station:
    """The station process (its output in ``log``)."""

    def __init__(
        self, config: str, endpoint: str, folder: Path, duration: float, extra: tuple[str, ...]
    ) -> None:
        self.log_path = folder / "station.log"
        self.argv = [
            sys.executable, "-m", "teleop_vf", "sim", "--config", config, "--operator", "zenoh",
            "--no-meshcat", "--listen", endpoint, "--duration", f"{duration:g}", *extra,
        ]  # fmt: skip
        self._log = open(self.log_path, "w")
        # A session of its own: Ctrl-C reaches the harness, which stops the station once.
        self.process = subprocess.Popen(
            self.argv, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def check(self, what: str) -> None:
        if self.process.poll() is not None:
            raise StationFailed(
                f"the station exited ({self.process.returncode}) {what}: {_tail(self.log_path)}"
            )

    def stop(self, timeout: float) -> int | None:
        """SIGINT (as Ctrl-C), then SIGKILL after ``timeout`` s; the exit status."""
        try:
            if self.process.poll() is None:
                self.process.send_signal(signal.SIGINT)
                try:
                    self.process.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait(timeout=30.0)
                except KeyboardInterrupt:  # a second Ctrl-C: no waiting
                    self.process.kill()
                    self.process.wait(timeout=30.0)
                    raise
            return self.process.returncode
        finally:
            self._log.close()


def _wait(
    station: _Station,
    recorder: _Recorder,
    link: OperatorLink,
    timeout: float,
    steady: float,
    stop: threading.Event,
) -> dict[str, Any]:
    """Hold still (deadman held, zero velocity) until the station has reported contact for
    ``steady`` s of its clock; the state then."""
    start, since, k = time.monotonic(), None, 0
    while time.monotonic() - start < timeout and not stop.is_set():
        station.check("before contact")
        s = recorder.latest()
        if s is not None and s.get("contact"):
            since = s["t"] if since is None else since
            if s["t"] - since >= steady:
                return s
        else:
            since = None
        link.send((0.0, 0.0, 0.0), enable=True, assist=0.0)
        k += 1
        time.sleep(max(0.0, start + 0.02 * k - time.monotonic()))
    if stop.is_set():
        raise KeyboardInterrupt
    raise StationFailed(f"no steady contact within {timeout:g} s: {_tail(station.log_path)}")


def map_targets(
    session: zenoh.Session, keys: Keys, link: OperatorLink, center: np.ndarray, limits: Limits
) -> Targets:
    """:class:`Targets` from ``field`` queries on a horizontal grid :data:`MAP_HEIGHT` above
    ``center`` (holding still meanwhile)."""
    axis = np.arange(-MAP_HALF_SIDE, MAP_HALF_SIDE + 1e-9, MAP_STEP)
    gx, gy = np.meshgrid(center[0] + axis, center[1] + axis, indexing="ij")
    queries = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, center[2] + MAP_HEIGHT)], axis=1)
    points, regions = [], []
    for a in range(0, len(queries), MAP_BATCH):
        link.send((0.0, 0.0, 0.0), enable=True, assist=0.0)
        batch = queries[a : a + MAP_BATCH]
        pending = [session.get(keys.field_selector(q), timeout=5.0) for q in batch]
        for replies in pending:
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    got = decode_json(reply.ok.payload.to_bytes())
                    point = np.asarray(got["point"], float).reshape(3)
                except (Rejected, KeyError, TypeError, ValueError):
                    continue
                points.append(point)
                regions.append(got.get("region") if isinstance(got.get("region"), str) else None)
    obstacles = [r for r in limits.forbidden if r not in (CREASE, SCAN_EDGE)]
    return targets_from_samples(
        np.array(points).reshape(-1, 3),
        regions,
        creases=(CREASE,),
        obstacles=obstacles,
        edge_regions=(SCAN_EDGE,),
    )


class _Sender:
    """Publishes an operator's messages: commands through its link, raw payloads and replays on
    a plain publisher, intrusions through a second operator's link; counts what each must be
    rejected as."""

    def __init__(self, session: zenoh.Session, keys: Keys, link: OperatorLink) -> None:
        self.session, self.keys, self.link = session, keys, link
        self.raw = session.declare_publisher(keys.cmd)
        self.intruder: OperatorLink | None = None
        self.provoked: dict[str, int] = {}
        self.sent = 0
        self.last: Send = Send((0.0, 0.0, 0.0))

    def _provoke(self, reason: str) -> None:
        self.provoked[reason] = self.provoked.get(reason, 0) + 1

    def send(self, messages: list[Message]) -> None:
        for m in messages:
            self.sent += 1
            if isinstance(m, Send):
                self.link.send(m.linear, m.angular, m.enable, m.assist, m.frame)
                self.last = m
            elif isinstance(m, Raw):
                self.raw.put(m.payload)
                self._provoke(m.reason)
            elif isinstance(m, Replay):
                if self.link.seq == 0:
                    continue
                seq = max(0, self.link.seq - 1 - m.back)
                cmd = Command(
                    seq, time.time(), self.last.linear, self.last.angular, self.last.frame,
                    self.last.enable, self.last.assist, self.link.operator,
                )  # fmt: skip
                self.raw.put(encode_command(cmd))
                self._provoke("stale_seq")
            elif isinstance(m, Intrude):
                if self.intruder is None:
                    self.intruder = OperatorLink(self.session, self.keys, "intruder")
                self.intruder.send(m.linear, enable=True)
                self._provoke("not_in_charge")

    def close(self) -> None:
        if self.intruder is not None:
            self.intruder.close()
        try:
            self.raw.undeclare()
        except zenoh.ZError:
            pass


def _play(
    station: _Station,
    recorder: _Recorder,
    sender: _Sender,
    operator: StressOperator,
    seconds: float,
    settings: RunSettings,
    stop: threading.Event,
) -> tuple[float, float]:
    """Play ``operator`` for ``seconds`` of the station's clock; its first and last times."""
    first = recorder.latest()
    assert first is not None
    t_start = float(first["t"])
    tick = time.monotonic()
    while not stop.is_set():
        state = recorder.latest()
        assert state is not None
        t = float(state["t"]) - t_start
        if t >= seconds:
            break
        if recorder.state_age() > settings.stale_timeout:
            raise StationFailed(f"no state for {settings.stale_timeout:g} s")
        station.check("mid-run")
        sender.send(operator.messages(t, state, time.monotonic()))
        tick += TICK
        stop.wait(max(0.0, tick - time.monotonic()))
    if stop.is_set():
        raise KeyboardInterrupt
    return t_start, t_start + seconds


def _closing_hold(
    station: _Station,
    recorder: _Recorder,
    link: OperatorLink,
    until: float,
    settings: RunSettings,
    stop: threading.Event,
) -> None:
    """Keep the deadman released until station time ``until`` (the closing hold)."""
    while not stop.is_set():
        state = recorder.latest()
        if state is not None and float(state["t"]) >= until:
            return
        if recorder.state_age() > settings.stale_timeout:
            raise StationFailed(f"no state for {settings.stale_timeout:g} s")
        station.check("in the closing hold")
        link.send((0.0, 0.0, 0.0), enable=False)
        stop.wait(0.02)
    raise KeyboardInterrupt


def _final_diag(recorder: _Recorder, station: _Station, after: float, timeout: float) -> None:
    """Wait for a ``diag`` newer than station time ``after`` (its counters include the run)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        d = recorder.latest_diag()
        if d is not None and float(d.get("t", -1.0)) > after:
            return
        if station.process.poll() is not None:
            return
        time.sleep(0.02)


def run_one(
    config: str,
    operator: str,
    run: int,
    seed: int,
    seconds: float,
    limits: Limits,
    folder: Path,
    settings: RunSettings = RunSettings(),
    stop: threading.Event | None = None,
) -> RunRecord:
    """One run (see the module docstring); its record, also written to ``folder``.

    A station that fails (does not start, never touches, dies) gives a record with ``error``.
    ``stop`` (set from another thread) ends the run early with KeyboardInterrupt; Ctrl-C does
    too; either way the station is stopped first.
    """
    stop = stop or threading.Event()
    folder.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    wall0 = time.monotonic()
    # Bounded, so that a station whose harness was killed ends by itself.
    duration = seconds + settings.spare
    station = _Station(config, endpoint, folder, duration, settings.extra)
    states: tuple = ()
    diags: tuple = ()
    provoked: dict[str, int] = {}
    targets: dict[str, int] = {}
    t_start = t_end = math.nan
    error = None
    sent = 0
    alive = False
    exit_code = None
    try:
        with open_session(SessionOptions(connect=(endpoint,), lease_ms=1000)) as session:
            recorder = _Recorder(session, keys)
            link = OperatorLink(session, keys, "stress")
            sender = _Sender(session, keys, link)
            try:
                deadline = time.monotonic() + settings.start_timeout
                while not link.wait_for_station(min(5.0, settings.start_timeout)):
                    station.check("before it listened")
                    if time.monotonic() > deadline or stop.is_set():
                        raise StationFailed(
                            f"the station did not appear within {settings.start_timeout:g} s"
                        )
                touch = _wait(station, recorder, link, settings.contact_timeout, settings.steady,
                              stop)  # fmt: skip
                found = map_targets(
                    session, keys, link, np.asarray(touch["tool_position"], float), limits
                )
                targets = found.counts()
                (folder / "targets.json").write_text(
                    json.dumps({k: getattr(found, k).tolist() for k in targets}) + "\n"
                )
                rng = np.random.default_rng(run_seed(seed, run, operator, config))
                op = make_operator(operator, rng, seconds, limits.max_speed, found)
                t_start, t_end = _play(station, recorder, sender, op, seconds, settings, stop)
                _closing_hold(station, recorder, link, t_end + settings.closing_hold, settings,
                              stop)  # fmt: skip
                _final_diag(recorder, station, t_end + settings.closing_hold + 0.05, 30.0)
                alive = station.process.poll() is None
            except StationFailed as e:
                error = str(e)
            finally:
                provoked, sent = dict(sender.provoked), sender.sent
                sender.close()
                link.close()
                recorder.close()
                states, diags = recorder.snapshot()
    finally:
        exit_code = station.stop(settings.stop_timeout)
    record = RunRecord(
        config=config,
        operator=operator,
        run=run,
        seed=seed,
        seconds=seconds,
        states=states,
        diags=diags,
        t_start=t_start,
        t_end=t_end,
        provoked=provoked,
        targets=targets,
        exit_code=exit_code,
        station_alive=alive,
        wall=time.monotonic() - wall0,
        sent=sent,
        error=error,
        command=" ".join(station.argv[1:]),
    )
    write_record(record, folder)
    return record


def write_record(record: RunRecord, folder: Path) -> None:
    """``states.jsonl``, ``diag.jsonl`` and ``run.json`` (everything else) in ``folder``
    (beside ``station.log`` and ``targets.json``, the points the operator had, written as the
    run goes)."""
    with open(folder / "states.jsonl", "w") as fh:
        for s in record.states:
            fh.write(json.dumps(s) + "\n")
    with open(folder / "diag.jsonl", "w") as fh:
        for d in record.diags:
            fh.write(json.dumps(d) + "\n")
    meta = {k: v for k, v in record.__dict__.items() if k not in ("states", "diags")}
    meta = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in meta.items()
    }
    (folder / "run.json").write_text(json.dumps(meta, indent=1, default=list) + "\n")
