"""A timed setpoint schedule: piecewise-constant tool velocities and a piecewise-linear force
setpoint (:class:`SetpointSchedule`), played by the scripted sources of the simulation."""

from dataclasses import dataclass

import numpy as np

from teleop_vf.arrays import readonly_copy


@dataclass(frozen=True)
class SetpointSchedule:
    """Timed setpoints: a piecewise-constant tangential velocity and a piecewise-linear
    force setpoint (held constant before the first and after the last knot).

    ``twist_times`` (K,) increasing, ``twists`` (K, 3): velocity ``twists[i]`` from
    ``twist_times[i]`` until the next time (zero before the first); ``force_times`` (M,)
    increasing with ``forces`` (M,).
    """

    twist_times: np.ndarray
    twists: np.ndarray
    force_times: np.ndarray
    forces: np.ndarray

    def __post_init__(self) -> None:
        tt = np.asarray(self.twist_times, float).reshape(-1)
        tw = np.asarray(self.twists, float).reshape(-1, 3)
        ft = np.asarray(self.force_times, float).reshape(-1)
        fv = np.asarray(self.forces, float).reshape(-1)
        if len(tt) != len(tw) or len(ft) != len(fv) or len(fv) == 0:
            raise ValueError("times and values must pair up, with at least one force knot")
        for times in (tt, ft):
            if np.any(np.diff(times) <= 0) or not np.isfinite(times).all():
                raise ValueError("script times must be finite and strictly increasing")
        if not (np.isfinite(tw).all() and np.isfinite(fv).all()):
            raise ValueError("script values must be finite")
        for name, value in zip(
            ("twist_times", "twists", "force_times", "forces"), (tt, tw, ft, fv)
        ):
            object.__setattr__(self, name, readonly_copy(value))

    def velocity(self, t: float) -> np.ndarray:
        i = int(np.searchsorted(self.twist_times, t, side="right")) - 1
        return self.twists[i] if i >= 0 else _ZERO3

    def force(self, t: float) -> float:
        return float(np.interp(t, self.force_times, self.forces))


_ZERO3 = np.zeros(3)


_ZERO3.setflags(write=False)
