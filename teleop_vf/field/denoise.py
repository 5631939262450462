"""Depth noise on a camera's cloud: its level against the spacing, and the moving-least-squares
projection that removes it (:func:`denoise`).

Noise level. At a few thousand evenly spread points, a weighted least-squares quadric height
z = f(x, y) is fitted to the point's :data:`NOISE_NEIGHBORS` nearest (curvature does not bias
the residual to second order); σ_n is the median weighted residual, corrected for the fit's six
parameters, and h the mean distance to the 6 nearest over the same points.

Projection. Where σ_n / h exceeds :data:`NOISE_RATIO_THRESHOLD`, every point is moved onto the
quadric fitted to its k nearest (moving least squares with a quadric, as APSS: Levin 2003,
Alexa et al. 2003, Guennebaud and Gross 2007): along its camera ray where the view is given
and the ray is within arccos(:data:`RAY_COS`) of the local normal (depth noise lies along the
ray, which meets the fitted surface where the noise-free point was), else along the normal.
The support grows with the noise (:func:`support_for`); two passes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal, get_args

import numba
import numpy as np

from teleop_vf.arrays import readonly_contiguous
from teleop_vf.field.neighbors import Search, knn_of, search_index

#: How a spec denoises: ``auto`` measures the noise and projects when it matters.
DenoiseMethod = Literal["auto", "none", "mls"]
DENOISE_METHODS: tuple[DenoiseMethod, ...] = get_args(DenoiseMethod)
#: Neighbours of the noise estimate's quadric fit.
NOISE_NEIGHBORS = 32
#: Points the noise estimate fits at (evenly spread over the cloud's order).
NOISE_SAMPLES = 4096
#: ``auto`` projects where σ_n / h exceeds this.
NOISE_RATIO_THRESHOLD = 0.15
#: Projection passes by default.
PASSES = 2
#: A point moves along its ray where |cos(ray, normal)| exceeds this (about 72.5°).
RAY_COS = 0.3
#: Ridge on the projection's second-order terms (scale-free: coordinates in units of the
#: neighbourhood's RMS radius); 0 fits a full quadric, large values a plane. 5 (a weak
#: quadric) guides best on the bunny's views at σ = 2–3 mm (docs/accuracy.md).
RIDGE = 5.0
#: A pass moves a point by at most this many σ_n (a point at the scan's edge or an outlier
#: fits badly; the noise itself is within a few σ_n).
MAX_SHIFT_SIGMAS = 6.0
#: The support's bounds (neighbours).
MIN_SUPPORT, MAX_SUPPORT = 24, 64


def support_for(ratio: float) -> int:
    """The projection's neighbours for a noise ratio σ_n / h: 80·ratio within 24..64 (a larger
    support for noisier data; 32–48 suit σ = 1–2 mm at h ≈ 1.3 mm, 48–64 suit 3 mm)."""
    return int(min(max(round(80.0 * ratio), MIN_SUPPORT), MAX_SUPPORT))


@dataclass(frozen=True)
class NoiseLevel:
    """The cloud's noise: σ_n (m), the spacing h (m) and their ratio."""

    sigma: float
    spacing: float

    @property
    def ratio(self) -> float:
        return self.sigma / self.spacing if self.spacing > 0 else 0.0


@dataclass(frozen=True)
class Denoising:
    """What :func:`denoise` did: the method applied (``none`` or ``mls``), its support and
    passes, whether points moved along their rays, the noise it measured (None when it was
    not asked to denoise) and the seconds it took."""

    method: Literal["none", "mls"]
    neighbors: int = 0
    passes: int = 0
    along_ray: bool = False
    noise: NoiseLevel | None = None
    seconds: float = 0.0

    def describe(self) -> str:
        """One line, e.g. ``mls k=52 x2 ray (noise 0.86 mm, 0.65 h)``."""
        text = "none"
        if self.method == "mls":
            text = f"mls k={self.neighbors} x{self.passes} {'ray' if self.along_ray else 'normal'}"
        if self.noise is not None:
            text += f" (noise {1e3 * self.noise.sigma:.2f} mm, {self.noise.ratio:.2f} h)"
        return text


#: What a cloud that was not denoised records.
NO_DENOISING = Denoising("none")


@numba.njit(cache=True, inline="always")
def _solve6(A, b, x):  # pragma: no cover - compiled
    """x = A⁻¹ b for a symmetric positive definite 6 × 6 A (Cholesky in place, A overwritten)."""
    for j in range(6):
        s = A[j, j]
        for t in range(j):
            s -= A[j, t] * A[j, t]
        s = np.sqrt(max(s, 1e-300))
        A[j, j] = s
        for r in range(j + 1, 6):
            v = A[r, j]
            for t in range(j):
                v -= A[r, t] * A[j, t]
            A[r, j] = v / s
    for r in range(6):
        v = b[r]
        for t in range(r):
            v -= A[r, t] * x[t]
        x[r] = v / A[r, r]
    for r in range(5, -1, -1):
        v = x[r]
        for t in range(r + 1, 6):
            v -= A[t, r] * x[t]
        x[r] = v / A[r, r]


@numba.njit(cache=True, parallel=True)
def _quadric_fit(
    points, rows, index, viewpoint, along_ray, ray_cos, ridge, max_shift
):  # pragma: no cover
    """Per row r (point i = rows[r], neighbours index[r]): a weighted PCA frame of i and its
    neighbours (weights e^{-d²/s²}, s² their mean squared distance), a weighted quadric height
    fit in that frame centred at p_i (a ridge of ``ridge`` on its second-order terms, in units
    of the neighbourhood's size), and p_i moved onto it (along its ray from ``viewpoint``
    where ``along_ray`` and the ray is steep enough, else along the frame's normal). Returns
    the moved points (by at most ``max_shift``) and the fit's weighted residual RMS."""
    n, k = index.shape
    out = np.empty((n, 3))
    resid = np.empty(n)
    have_view = viewpoint.shape[0] == 3
    chunk = 128
    for c0 in numba.prange((n + chunk - 1) // chunk):
        w = np.empty(k + 1)
        d = np.empty((k + 1, 3))
        loc = np.empty((k + 1, 3))
        C = np.empty((3, 3))
        A = np.empty((6, 6))
        b = np.empty(6)
        a = np.empty(6)
        for r0 in range(c0 * chunk, min(n, (c0 + 1) * chunk)):
            me = rows[r0]
            px, py, pz = points[me, 0], points[me, 1], points[me, 2]
            s2 = 0.0
            for j in range(k + 1):
                q = index[r0, j] if j < k else me
                for c in range(3):
                    d[j, c] = points[q, c] - points[me, c]
                s2 += d[j, 0] ** 2 + d[j, 1] ** 2 + d[j, 2] ** 2
            s2 = s2 / k
            if not s2 > 0:
                s2 = 1e-30
            wsum = 0.0
            cx = 0.0
            cy = 0.0
            cz = 0.0
            for j in range(k + 1):
                wj = np.exp(-(d[j, 0] ** 2 + d[j, 1] ** 2 + d[j, 2] ** 2) / s2)
                w[j] = wj
                wsum += wj
                cx += wj * d[j, 0]
                cy += wj * d[j, 1]
                cz += wj * d[j, 2]
            cx /= wsum
            cy /= wsum
            cz /= wsum
            for r in range(3):
                for c in range(3):
                    C[r, c] = 0.0
            for j in range(k + 1):
                a0 = d[j, 0] - cx
                a1 = d[j, 1] - cy
                a2 = d[j, 2] - cz
                C[0, 0] += w[j] * a0 * a0
                C[0, 1] += w[j] * a0 * a1
                C[0, 2] += w[j] * a0 * a2
                C[1, 1] += w[j] * a1 * a1
                C[1, 2] += w[j] * a1 * a2
                C[2, 2] += w[j] * a2 * a2
            C[1, 0] = C[0, 1]
            C[2, 0] = C[0, 2]
            C[2, 1] = C[1, 2]
            _, vecs = np.linalg.eigh(C)
            nx, ny, nz = vecs[0, 0], vecs[1, 0], vecs[2, 0]
            if abs(nx) <= abs(ny) and abs(nx) <= abs(nz):
                ax, ay, az = 1.0, 0.0, 0.0
            elif abs(ny) <= abs(nz):
                ax, ay, az = 0.0, 1.0, 0.0
            else:
                ax, ay, az = 0.0, 0.0, 1.0
            e1x = ny * az - nz * ay
            e1y = nz * ax - nx * az
            e1z = nx * ay - ny * ax
            e1n = np.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
            e1x /= e1n
            e1y /= e1n
            e1z /= e1n
            e2x = ny * e1z - nz * e1y
            e2y = nz * e1x - nx * e1z
            e2z = nx * e1y - ny * e1x
            for r in range(6):
                b[r] = 0.0
                for c in range(6):
                    A[r, c] = 0.0
            # The fit in coordinates scaled by the neighbourhood's size (scale-free).
            scale = np.sqrt(s2)
            for j in range(k + 1):
                x = (d[j, 0] * e1x + d[j, 1] * e1y + d[j, 2] * e1z) / scale
                y = (d[j, 0] * e2x + d[j, 1] * e2y + d[j, 2] * e2z) / scale
                z = (d[j, 0] * nx + d[j, 1] * ny + d[j, 2] * nz) / scale
                loc[j, 0] = x
                loc[j, 1] = y
                loc[j, 2] = z
                phi = (1.0, x, y, x * x, x * y, y * y)
                for r in range(6):
                    wr = w[j] * phi[r]
                    b[r] += wr * z
                    for c in range(r + 1):
                        A[r, c] += wr * phi[c]
            tr = 0.0
            for r in range(6):
                tr += A[r, r]
            for r in range(6):
                A[r, r] += 1e-9 * tr + 1e-300
            for r in range(3, 6):
                A[r, r] += ridge * wsum
            _solve6(A, b, a)
            r2 = 0.0
            for j in range(k + 1):
                x = loc[j, 0]
                y = loc[j, 1]
                f = a[0] + a[1] * x + a[2] * y + a[3] * x * x + a[4] * x * y + a[5] * y * y
                r2 += w[j] * (loc[j, 2] - f) ** 2
            resid[r0] = scale * np.sqrt(r2 / wsum)
            a[0] *= scale
            for r in range(3, 6):
                a[r] /= scale
            sx, sy, sz = a[0] * nx, a[0] * ny, a[0] * nz
            if along_ray and have_view:
                rx, ry, rz = px - viewpoint[0], py - viewpoint[1], pz - viewpoint[2]
                rn = np.sqrt(rx * rx + ry * ry + rz * rz)
                if rn > 0:
                    rx /= rn
                    ry /= rn
                    rz /= rn
                ux = rx * e1x + ry * e1y + rz * e1z
                uy = rx * e2x + ry * e2y + rz * e2z
                uz = rx * nx + ry * ny + rz * nz
                den = uz - a[1] * ux - a[2] * uy
                if abs(uz) > ray_cos and abs(den) > 0.5 * ray_cos:
                    t = a[0] / den
                    for _ in range(3):  # Newton on t·uz − f(t·ux, t·uy) = 0
                        x = t * ux
                        y = t * uy
                        g = t * uz - (
                            a[0] + a[1] * x + a[2] * y + a[3] * x * x + a[4] * x * y + a[5] * y * y
                        )
                        dg = uz - (
                            a[1] * ux
                            + a[2] * uy
                            + 2 * a[3] * x * ux
                            + a[4] * (x * uy + y * ux)
                            + 2 * a[5] * y * uy
                        )
                        if dg == 0.0:
                            break
                        t -= g / dg
                    if abs(t) <= 4.0 * abs(a[0]):
                        sx, sy, sz = t * rx, t * ry, t * rz
            shift = np.sqrt(sx * sx + sy * sy + sz * sz)
            if shift > max_shift:
                sx *= max_shift / shift
                sy *= max_shift / shift
                sz *= max_shift / shift
            out[r0, 0] = px + sx
            out[r0, 1] = py + sy
            out[r0, 2] = pz + sz
    return out, resid


def _fit(points, rows, index, viewpoint, along_ray, ridge=0.0, max_shift=np.inf):
    """The compiled fit on read-only contiguous inputs (one signature whoever calls)."""
    vp = np.zeros(0) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    return _quadric_fit(
        readonly_contiguous(points, np.float64),
        readonly_contiguous(rows, np.int64),
        readonly_contiguous(index, np.int64),
        readonly_contiguous(vp, np.float64),
        bool(along_ray),
        float(RAY_COS),
        float(ridge),
        float(max_shift),
    )


def noise_level(points: np.ndarray, *, search: Search | None = None) -> NoiseLevel:
    """σ_n and h of a cloud at :data:`NOISE_SAMPLES` evenly spread points (module docstring)."""
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n < NOISE_NEIGHBORS + 2:
        return NoiseLevel(0.0, 0.0)
    rows = np.unique(np.linspace(0, n - 1, min(NOISE_SAMPLES, n)).astype(np.int64))
    search = search_index(points) if search is None else search
    nb = knn_of(search, points, rows, NOISE_NEIGHBORS)
    _, resid = _fit(points, rows, nb.index, None, False)
    # Under the Gaussian weights about half of the k + 1 points carry the fit.
    k_eff = 0.5 * (NOISE_NEIGHBORS + 1)
    sigma = float(np.median(resid) * np.sqrt(k_eff / (k_eff - 6)))
    return NoiseLevel(sigma, float(nb.distance[:, :6].mean()))


def denoise(
    points: np.ndarray,
    viewpoint: np.ndarray | None = None,
    *,
    method: DenoiseMethod = "auto",
    neighbors: int | None = None,
    passes: int = PASSES,
    ridge: float = RIDGE,
) -> tuple[np.ndarray, Denoising]:
    """The points with their depth noise removed, and what was done (module docstring).

    ``auto`` measures the noise and projects where σ_n / h > :data:`NOISE_RATIO_THRESHOLD`;
    ``mls`` always projects; ``none`` leaves the points. ``neighbors`` fixes the support
    (default: :func:`support_for` the measured ratio). Points keep their order and count; a
    pass moves a point by at most :data:`MAX_SHIFT_SIGMAS` σ_n."""
    start = time.perf_counter()
    points = np.asarray(points, dtype=np.float64)
    if method not in DENOISE_METHODS:
        raise ValueError(f"denoise: unknown method {method!r} (use {', '.join(DENOISE_METHODS)})")
    if method == "none" or len(points) < MIN_SUPPORT + 2:
        return points, Denoising("none", seconds=time.perf_counter() - start)
    search = search_index(points)
    noise = noise_level(points, search=search)
    if method == "auto" and not noise.ratio > NOISE_RATIO_THRESHOLD:
        return points, Denoising("none", noise=noise, seconds=time.perf_counter() - start)
    k = int(neighbors) if neighbors is not None else support_for(noise.ratio)
    k = min(k, len(points) - 1)
    index = knn_of(search, points, np.arange(len(points)), k).index
    rows = np.arange(len(points), dtype=np.int64)
    moved = points
    for _ in range(passes):
        moved, _ = _fit(
            moved,
            rows,
            index,
            viewpoint,
            viewpoint is not None,
            ridge,
            MAX_SHIFT_SIGMAS * noise.sigma,
        )
    return moved, Denoising(
        "mls", k, passes, viewpoint is not None, noise, time.perf_counter() - start
    )
