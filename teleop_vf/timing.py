"""A stopwatch for the stages of a computation (benchmarks and progress reports)."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["Stopwatch"]


class Stopwatch:
    """Seconds between consecutive :meth:`lap` calls, summed by stage name in :attr:`stages`.

    ``clock`` is any monotonic clock in seconds (``time.perf_counter`` by default); ``stages``
    a dictionary to add the laps to (a new one by default).
    """

    def __init__(
        self,
        clock: Callable[[], float] = time.perf_counter,
        stages: dict[str, float] | None = None,
    ) -> None:
        self.clock = clock
        self.stages: dict[str, float] = {} if stages is None else stages
        self.started = self._last = clock()

    def lap(self, name: str) -> float:
        """Add the seconds since the previous lap (or the start) to stage ``name``; returns them."""
        now = self.clock()
        spent = now - self._last
        self.stages[name] = self.stages.get(name, 0.0) + spent
        self._last = now
        return spent

    @property
    def elapsed(self) -> float:
        """Seconds since the stopwatch started."""
        return self.clock() - self.started
