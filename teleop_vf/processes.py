"""The lifetime of the worker processes the station starts (standard library only).

A ``multiprocessing`` worker is not ended with its parent: a parent stopped by SIGKILL (or any
way that skips its clean-up) leaves the worker running, orphaned, and with it the resource
tracker that waits for the worker. :func:`exit_with_parent`, called in the worker, ends it as
soon as its parent is gone.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import threading

__all__ = ["exit_with_parent"]


def exit_with_parent() -> bool:
    """In a process started by ``multiprocessing``, start a daemon thread that waits on the
    parent's sentinel (a pipe end that the parent's death closes,
    :func:`multiprocessing.parent_process`) and then ends this process at once. Event-driven
    (no polling) and also fired by a SIGKILL of the parent. False, and nothing done, in a
    process without a ``multiprocessing`` parent."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return False

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(0)  # no clean-up: whoever would receive results is gone

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
    return True
