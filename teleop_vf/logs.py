"""Logging that a flood cannot turn into a flood of log lines (:class:`RateLimitedLog`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable


class RateLimitedLog:
    """Log at most one message per ``interval`` seconds per reason, counting the ones dropped."""

    def __init__(
        self,
        logger: logging.Logger | None = None,
        interval: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.logger = logger or logging.getLogger(__name__)
        self.interval = interval
        self.clock = clock
        self._last: dict[str, float] = {}
        self._dropped: dict[str, int] = {}

    def log(self, reason: str, message: str, *args: object, level: int = logging.WARNING) -> bool:
        """Log ``message % args`` unless ``reason`` was logged within the interval; True if logged."""
        now = self.clock()
        last = self._last.get(reason)
        if last is not None and now - last < self.interval:
            self._dropped[reason] = self._dropped.get(reason, 0) + 1
            return False
        dropped = self._dropped.pop(reason, 0)
        suffix = f" ({dropped} similar suppressed)" if dropped else ""
        text = message % args if args else message
        self.logger.log(level, "%s: %s%s", reason, text, suffix)
        self._last[reason] = now
        return True
