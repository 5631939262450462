"""The tool axis an orientation fixture commands: the field's lean, rate-limited relative to the
surface and kept within a cone about the inward normal (pure numpy/numba, no pydrake).

An orientation field gives, at the contact point, a tilt θ off −n toward a unit tangent t
(:class:`teleop_vf.control.fixture.FixtureSample`), the axis a* = −cos θ n + sin θ t of an
axisymmetric tool. The axis the controller is asked to track moves toward a* by at most
``max_step`` (rad) per call, the rate limit times the period, so a tilt that changes from one
region to the next turns the tool smoothly; and it leans at most ``max_tilt`` (rad, below 90°)
off −n.

The limit acts *relative to the surface*: the previous commanded axis is first carried along
with the surface normal, by the smallest rotation taking the previous normal to the current one
(what keeps its lean), then stepped. On a curved surface an upright tool so stays exactly
upright (its axis turns with −n, as the controller's orientation task turns it today) and
only the change of the lean is rate-limited. The cone about −n is a geodesically convex cap, so
a step from inside it toward a target inside it stays inside it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["lean_axis", "step_tool_axis", "transported"]


@numba.njit(cache=True)
def _unit3(v, out):  # pragma: no cover
    """out = v / |v|; returns |v| (out untouched when |v| is not a usable positive number)."""
    r = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if 1e-12 < r < math.inf:
        for a in range(3):
            out[a] = v[a] / r
    return r


@numba.njit(cache=True)
def _transport(v, m0, n1, out):  # pragma: no cover
    """out = R v with R the smallest rotation taking the unit m0 to the unit n1 (R = I + [k]× +
    [k]×² / (1 + c), k = m0 × n1, c = m0·n1); v itself when the normals are opposite."""
    kx = m0[1] * n1[2] - m0[2] * n1[1]
    ky = m0[2] * n1[0] - m0[0] * n1[2]
    kz = m0[0] * n1[1] - m0[1] * n1[0]
    c = m0[0] * n1[0] + m0[1] * n1[1] + m0[2] * n1[2]
    if not 1.0 + c > 1e-9:
        for a in range(3):
            out[a] = v[a]
        return
    # k × v and k × (k × v)
    ax = ky * v[2] - kz * v[1]
    ay = kz * v[0] - kx * v[2]
    az = kx * v[1] - ky * v[0]
    bx = ky * az - kz * ay
    by = kz * ax - kx * az
    bz = kx * ay - ky * ax
    s = 1.0 / (1.0 + c)
    out[0] = v[0] + ax + s * bx
    out[1] = v[1] + ay + s * by
    out[2] = v[2] + az + s * bz


@numba.njit(cache=True)
def _lean(n, tilt, lean, max_tilt, out):  # pragma: no cover
    """out = −cos θ n + sin θ t with θ = clip(tilt, 0, max_tilt) and t the unit tangent part of
    ``lean`` at the unit normal n (θ = 0 where it has none, or tilt is not finite)."""
    d = lean[0] * n[0] + lean[1] * n[1] + lean[2] * n[2]
    t = np.empty(3)
    for a in range(3):
        t[a] = lean[a] - d * n[a]
    theta = min(max(tilt, 0.0), max_tilt) if math.isfinite(tilt) else 0.0
    size = math.sqrt(lean[0] * lean[0] + lean[1] * lean[1] + lean[2] * lean[2])
    r = _unit3(t, t)
    # A tangent part below 1e-6 of the lean is rounding: no direction to lean toward.
    if not (1e-6 * size < r < math.inf and r > 1e-12 and math.isfinite(d)):
        theta = 0.0
    c, s = math.cos(theta), math.sin(theta)
    for a in range(3):
        out[a] = -c * n[a] + (s * t[a] if theta > 0.0 else 0.0)
    _unit3(out, out)


@numba.njit(cache=True)
def _axis_step(
    previous, previous_normal, normal, tilt, lean, max_step, max_tilt, out
):  # pragma: no cover
    """:func:`step_tool_axis` into out; returns False (out = previous) when the normal is not
    usable."""
    n = np.empty(3)
    if not 1e-9 < _unit3(normal, n) < math.inf:
        for a in range(3):
            out[a] = previous[a]
        return False
    target = np.empty(3)
    _lean(n, tilt, lean, max_tilt, target)
    # The previous axis, carried with the surface: −n where it or its normal is unusable.
    p = np.empty(3)
    m0 = np.empty(3)
    q = np.empty(3)
    ok = 1e-9 < _unit3(previous, q) < math.inf and 1e-9 < _unit3(previous_normal, m0) < math.inf
    if ok:
        _transport(q, m0, n, p)
        ok = 1e-9 < _unit3(p, p) < math.inf
    if not ok:
        for a in range(3):
            p[a] = -n[a]
    # Rotate p toward the target by at most max_step.
    cx = p[1] * target[2] - p[2] * target[1]
    cy = p[2] * target[0] - p[0] * target[2]
    cz = p[0] * target[1] - p[1] * target[0]
    sin_phi = math.sqrt(cx * cx + cy * cy + cz * cz)
    cos_phi = p[0] * target[0] + p[1] * target[1] + p[2] * target[2]
    phi = math.atan2(sin_phi, cos_phi)
    step = max(max_step, 0.0) if math.isfinite(max_step) else 0.0
    if phi <= step:
        for a in range(3):
            out[a] = target[a]
        return True
    u = np.empty(3)
    if sin_phi > 1e-12:
        u[0], u[1], u[2] = cx / sin_phi, cy / sin_phi, cz / sin_phi
    else:  # opposite: turn through the normal's side (p × n, else any perpendicular)
        u[0] = p[1] * n[2] - p[2] * n[1]
        u[1] = p[2] * n[0] - p[0] * n[2]
        u[2] = p[0] * n[1] - p[1] * n[0]
        if not _unit3(u, u) > 1e-6:
            e = np.zeros(3)
            e[int(np.argmin(np.abs(p)))] = 1.0
            u[0] = p[1] * e[2] - p[2] * e[1]
            u[1] = p[2] * e[0] - p[0] * e[2]
            u[2] = p[0] * e[1] - p[1] * e[0]
            _unit3(u, u)
    c, s = math.cos(step), math.sin(step)
    # u ⊥ p: the rotation of p about u by the step is p cos + (u × p) sin.
    wx = u[1] * p[2] - u[2] * p[1]
    wy = u[2] * p[0] - u[0] * p[2]
    wz = u[0] * p[1] - u[1] * p[0]
    out[0] = c * p[0] + s * wx
    out[1] = c * p[1] + s * wy
    out[2] = c * p[2] + s * wz
    _unit3(out, out)
    return True


def _vector(v) -> np.ndarray:
    """A writeable float64 copy of a 3-vector (one argument type for the kernels)."""
    return np.array(v, dtype=np.float64).reshape(3)


def lean_axis(normal, tilt: float, lean, max_tilt: float = math.pi / 2) -> np.ndarray:
    """The unit axis −cos θ n + sin θ t at the outward ``normal`` n (made unit), θ = ``tilt``
    (rad) clipped to [0, ``max_tilt``], t the unit tangent part of ``lean`` (upright, θ = 0,
    where it has none)."""
    n = _vector(normal)
    n = n / np.linalg.norm(n)
    out = np.empty(3)
    _lean(n, float(tilt), _vector(lean), float(max_tilt), out)
    return out


def transported(v, from_normal, to_normal) -> np.ndarray:
    """``v`` turned by the smallest rotation taking the unit ``from_normal`` to the unit
    ``to_normal`` (``v`` itself when they are opposite)."""
    out = np.empty(3)
    _transport(_vector(v), _vector(from_normal), _vector(to_normal), out)
    return out


def step_tool_axis(
    previous,
    previous_normal,
    normal,
    tilt: float,
    lean,
    max_step: float,
    max_tilt: float,
) -> np.ndarray:
    """The next commanded tool axis (unit): ``previous`` (the last commanded axis, against the
    unit outward normal ``previous_normal``) carried with the surface to ``normal`` and turned
    toward the target :func:`lean_axis` (``normal``, ``tilt``, ``lean``, ``max_tilt``; radians)
    by at most ``max_step`` (rad). An unusable previous axis or normal restarts at −n; an
    unusable ``normal`` keeps ``previous``. The step is at most ``max_step`` from the carried
    axis, and a carried axis within ``max_tilt`` of −n gives one within it (module docstring)."""
    out = np.empty(3)
    _axis_step(
        _vector(previous),
        _vector(previous_normal),
        _vector(normal),
        float(tilt),
        _vector(lean),
        float(max_step),
        float(max_tilt),
        out,
    )
    return out
