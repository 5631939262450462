"""A scripted operator in a process of its own, commanding a station over zenoh.

The demo's experiments drive the station through the real link, as a person at another machine
would: :class:`RemoteOperator` starts a process (``spawn``: no state shared with the simulation)
that opens its own zenoh session, declares its liveliness token and plays *jobs* sent from the
parent, one at a time:

- :class:`ScriptJob` plays an operator script (:func:`teleop_vf.link.script.play_script`)
  once the station has been in contact for a moment of its own clock;
- :class:`PushJob` is a closed-loop operator: at ``rate_hz`` it reads the station's newest
  ``state``; it holds still (deadman held, zero velocity, no assistance) until the station
  reports contact, then commands ``speed`` toward a point (``toward``; e.g. an obstacle it is
  not supposed to enter) with the given assistance level.

Each job first waits for the station, ends when its time is up or :meth:`RemoteOperator.stop` is
called, and always finishes with one disabled command (the station holds at once). The parent
gets a :class:`JobReport` back. A job's times are on the station's clock (the newest state's
``t``, :class:`teleop_vf.link.client.StationClock`), as the simulation's run limits are, so a
station slower than real time gets its whole script or push.
"""

from __future__ import annotations

import math
import multiprocessing
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from teleop_vf.link.client import OperatorLink, StationClock
from teleop_vf.link.protocol import Keys
from teleop_vf.link.script import OperatorScript, play_script
from teleop_vf.link.session import SessionOptions, open_session
from teleop_vf.processes import exit_with_parent

__all__ = ["JobReport", "PushJob", "RemoteOperator", "ScriptJob"]


@dataclass(frozen=True)
class ScriptJob:
    """Play ``script`` in real time once the station has reported contact for ``steady``
    seconds of its own clock (holding still, deadman held, for at most ``settle`` wall seconds
    until then), as an operator watching the station would: a script is a sweep over the
    surface, and a station slower than real time is still approaching, or still settling from
    the touch, when the wall clock says the sweep begins."""

    script: OperatorScript
    settle: float = 30.0
    steady: float = 0.5


@dataclass(frozen=True)
class PushJob:
    """Once the station reports contact (at most ``settle`` s of waiting, holding still), command
    ``speed`` (m/s) toward ``toward`` (world, m) from the tool's reported position, at
    ``rate_hz``, with assistance ``assist`` and the deadman held, for ``duration`` s of the
    station's clock.
    ``speed`` 0 sends zero velocity (an operator who only holds the deadman)."""

    toward: tuple[float, float, float]
    speed: float
    assist: float
    duration: float
    rate_hz: float = 50.0
    settle: float = 3.0


@dataclass(frozen=True)
class JobReport:
    """What a job did: commands sent, seconds taken, states received, and an error (or None)."""

    sent: int
    seconds: float
    states: int
    error: str | None = None


def _settle(link: OperatorLink, settle: float, rate_hz: float, stop, steady: float) -> int:
    """Hold still (deadman held, zero velocity, no assistance) until the station has reported
    contact for ``steady`` seconds of its own clock (the state's ``t``: a station slower than
    real time settles in more wall time), or ``settle`` wall seconds have passed."""
    period = 1.0 / rate_hz
    start = time.monotonic()
    sent = 0
    since = None
    while not stop.is_set() and time.monotonic() - start < settle:
        state = link.latest_state()
        if state is not None and state.get("contact"):
            since = state["t"] if since is None else since
            if state["t"] - since >= steady:
                break
        else:
            since = None
        link.send((0.0, 0.0, 0.0), enable=True, assist=0.0)
        sent += 1
        stop.wait(max(0.0, start + sent * period - time.monotonic()))
    return sent


def _clock(link: OperatorLink, stop) -> Callable[[], float]:
    """The station's clock, which jumps to infinity once the job is asked to stop (a script
    ends at once, the station's last state notwithstanding)."""
    clock = StationClock(link)
    return lambda: math.inf if stop.is_set() else clock()


def _push(link: OperatorLink, job: PushJob, stop) -> int:
    sent = _settle(link, min(job.settle, job.duration), job.rate_hz, stop, steady=0.0)
    clock = _clock(link, stop)
    start = clock()
    period = 1.0 / job.rate_hz
    begin, pushed = time.monotonic(), 0
    goal = [float(v) for v in job.toward]
    while not stop.is_set() and clock() - start < job.duration:
        linear = (0.0, 0.0, 0.0)
        state = link.latest_state()
        if job.speed > 0 and state is not None:
            p = state["tool_position"]
            d = [goal[i] - float(p[i]) for i in range(3)]
            norm = math.sqrt(sum(x * x for x in d))
            if norm > 1e-9:
                linear = tuple(job.speed * x / norm for x in d)
        link.send(linear, enable=True, assist=job.assist)
        pushed += 1
        stop.wait(max(0.0, begin + pushed * period - time.monotonic()))
    return sent + pushed


def _serve(options: SessionOptions, station: str, operator: str, jobs, reports, stop) -> None:
    """The operator process: play jobs until a ``None`` job arrives (or the parent is gone)."""
    exit_with_parent()
    with open_session(options) as session:
        link = OperatorLink(session, Keys(station), operator)
        reports.put("ready")
        try:
            while (job := jobs.get()) is not None:
                t0 = time.monotonic()
                before = link.received()["state"]
                try:
                    if not link.wait_for_station(10.0):
                        raise TimeoutError(f"station {station!r} did not appear within 10 s")
                    if isinstance(job, ScriptJob):
                        sent = _settle(link, job.settle, job.script.rate_hz, stop, job.steady)
                        sent += play_script(link, job.script, clock=_clock(link, stop)).sent
                    else:
                        sent = _push(link, job, stop) + 1
                        link.send((0.0, 0.0, 0.0), enable=False)
                    error = None
                except Exception as exc:  # reported to the parent, which decides
                    sent, error = 0, f"{type(exc).__name__}: {exc}"
                reports.put(
                    JobReport(sent, time.monotonic() - t0, link.received()["state"] - before, error)
                )
        finally:
            link.close()


class RemoteOperator:
    """The operator process (see the module docstring); a context manager.

    ``options`` is the operator's zenoh session (e.g. ``connect=("tcp/127.0.0.1:PORT",)`` to a
    station listening there); ``station`` the station's name.
    """

    def __init__(
        self,
        options: SessionOptions,
        station: str = "sim",
        operator: str = "demo",
        start_timeout: float = 30.0,
    ) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._jobs = ctx.Queue()
        self._reports = ctx.Queue()
        self._stop = ctx.Event()
        self._process = ctx.Process(
            target=_serve,
            args=(options, station, operator, self._jobs, self._reports, self._stop),
            name="remote-operator",
            daemon=True,
        )
        self._process.start()
        self._busy = False
        self._done: JobReport | None = None
        try:
            ready = self._reports.get(timeout=start_timeout)
        except queue.Empty:
            self.close()
            raise RuntimeError("the operator process did not start") from None
        if ready != "ready":
            self.close()
            raise RuntimeError(f"the operator process failed to start: {ready}")

    def start(self, job: ScriptJob | PushJob) -> None:
        """Begin ``job`` (the previous one must have finished: see :meth:`finish`)."""
        if self._busy:
            raise RuntimeError("a job is still running")
        self._stop.clear()
        self._busy = True
        self._jobs.put(job)

    def stop(self) -> None:
        """Ask the running job to end now (it still sends its final disabled command)."""
        self._stop.set()

    def finish(self, timeout: float = 30.0) -> JobReport:
        """Wait for the running job's report."""
        if not self._busy:
            raise RuntimeError("no job is running")
        if self._done is not None:
            report, self._done, self._busy = self._done, None, False
            return report
        try:
            report = self._reports.get(timeout=timeout)
        except queue.Empty:
            raise RuntimeError(f"the operator's job did not finish within {timeout:g} s") from None
        self._busy = False
        return report

    def done(self) -> bool:
        """Whether the running job has finished (non-blocking; :meth:`finish` gives its report)."""
        if self._done is None and self._busy:
            try:
                self._done = self._reports.get_nowait()
            except queue.Empty:
                return False
        return self._done is not None

    @property
    def busy(self) -> bool:
        """Whether a job was started and its report not yet taken."""
        return self._busy

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def close(self) -> None:
        """End the process (after the running job, if any, is stopped)."""
        if self._process.is_alive():
            self._stop.set()
            self._jobs.put(None)
            self._process.join(timeout=10.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5.0)

    def __enter__(self) -> RemoteOperator:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def push_toward(point: Sequence[float], speed: float, assist: float, duration: float) -> PushJob:
    """A :class:`PushJob` from plain numbers (validated)."""
    if not (len(point) == 3 and all(math.isfinite(float(v)) for v in point)):
        raise ValueError("point must be 3 finite numbers")
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError("speed must be finite and non-negative")
    if not 0.0 <= assist <= 1.0:
        raise ValueError("assist must be in [0, 1]")
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError("duration must be positive")
    return PushJob(tuple(float(v) for v in point), float(speed), float(assist), float(duration))
