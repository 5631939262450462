"""Read-only arrays, so that a computed result can be handed across threads or ports
without anyone changing it in place."""

from __future__ import annotations

from typing import Any

import numpy as np


def readonly(a: Any) -> Any:
    """A read-only view of an array (the caller's array keeps its own flags); other values
    pass through unchanged."""
    if isinstance(a, np.ndarray):
        v = a.view()
        v.setflags(write=False)
        return v
    return a


def readonly_contiguous(a: Any, dtype: Any = None) -> np.ndarray:
    """``a`` as a read-only C-contiguous array (of ``dtype`` when given), copied only when it is
    not one already: what the compiled kernels read. numba compiles one version of a kernel per
    argument type and types read-only and writeable arrays apart, so inputs handed over this
    way compile once whoever passes them."""
    return readonly(np.ascontiguousarray(a, dtype=dtype))


def readonly_copy(a: Any, dtype: Any = None) -> np.ndarray:
    """A contiguous, read-only copy of ``a`` (as ``dtype`` when given) that nobody else holds."""
    out = np.array(a, dtype=dtype, copy=True, order="C")
    out.setflags(write=False)
    return out


def set_state_readonly(obj: Any, state: dict[str, Any]) -> None:
    """``__setstate__`` of an immutable object: its attributes from ``state``, arrays read-only
    again. Unpickled arrays come back writeable (a field computed in a worker process and sent
    to the control loop would otherwise be writeable there, and its kernels compiled anew)."""
    for name, value in state.items():
        object.__setattr__(obj, name, readonly(value))


def freeze_fields(obj: Any) -> None:
    """Replace every writeable ndarray attribute of a frozen dataclass by a read-only view (call
    from ``__post_init__``); read-only ones are kept as they are (a per-step sample builds its
    arrays read-only, and a view of each would cost more than the rest of its construction)."""
    for name, value in vars(obj).items():
        if isinstance(value, np.ndarray) and value.flags.writeable:
            object.__setattr__(obj, name, readonly(value))
