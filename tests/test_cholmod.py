"""CHOLMOD through ctypes: factors and solves like scipy, refuses indefinite matrices, releases
the GIL while it factors, and shares one analysis per pattern across threads."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import random_sphere

from teleop_vf.field import cholmod
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.diffusion import Orderings, SolverCache
from teleop_vf.field.regions import SphereSelector, segment
from teleop_vf.field.scalar_fields import behaviour_field, guidance_field
from teleop_vf.field.surface import build_surface

pytestmark = pytest.mark.skipif(not cholmod.available(), reason="cvxopt is a dependency")


def grid_matrix(n: int, dims: int = 2, shift: float = 0.1) -> sp.csc_matrix:
    """The (n^dims)-point grid Laplacian plus ``shift`` I: symmetric positive definite."""
    one = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    eye = sp.identity(n)
    a = one
    for _ in range(dims - 1):
        a = sp.kron(a, eye) + sp.kron(sp.identity(a.shape[0]), one)
    return (a + shift * sp.identity(a.shape[0])).tocsc()


def lower(a: sp.spmatrix) -> sp.csc_matrix:
    low = sp.tril(a).tocsc()
    low.sort_indices()
    return low


def factor_of(a: sp.spmatrix) -> cholmod.Factor:
    low = lower(a)
    symbolic = cholmod.Symbolic(a.shape[0], low.indptr, low.indices)
    return cholmod.Factor(symbolic, low.indptr, low.indices, low.data)


def test_solves_one_and_many_right_hand_sides_like_scipy():
    a = grid_matrix(30)
    f = factor_of(a)
    rng = np.random.default_rng(0)
    for b in (rng.normal(size=900), rng.normal(size=(900, 3))):
        x = f.solve(b)
        assert x.shape == b.shape
        assert np.abs(a @ x - b).max() <= 1e-12 * np.abs(b).max() * 1e3


def test_one_analysis_serves_matrices_of_its_pattern():
    a = grid_matrix(20)
    low = lower(a)
    symbolic = cholmod.Symbolic(400, low.indptr, low.indices)
    b = np.ones(400)
    for scale in (1.0, 3.0, 0.5):
        f = cholmod.Factor(symbolic, low.indptr, low.indices, low.data * scale)
        assert np.abs(scale * (a @ f.solve(b)) - b).max() < 1e-10


def test_an_indefinite_matrix_is_refused():
    a = sp.csc_matrix(np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 3.0]]))
    with pytest.raises(cholmod.NotPositiveDefinite, match="not positive definite"):
        factor_of(a)


def test_the_gil_is_released_while_a_matrix_is_factored():
    """Another Python thread runs during a factorization: with the GIL held (as through
    cvxopt's own interface) it could run only before and after."""
    a = grid_matrix(28, dims=3)  # a 3-D grid: a factorization of a few tenths of a second
    low = lower(a)
    symbolic = cholmod.Symbolic(a.shape[0], low.indptr, low.indices)
    window: list[float] = []

    def factor() -> None:
        window.append(time.perf_counter())
        cholmod.Factor(symbolic, low.indptr, low.indices, low.data)
        window.append(time.perf_counter())

    worker = threading.Thread(target=factor)
    ticks = []
    worker.start()
    while worker.is_alive():
        ticks.append(time.perf_counter())
    worker.join()
    start, end = window
    ticks = np.asarray(ticks)
    middle = (ticks > start + 0.25 * (end - start)) & (ticks < end - 0.25 * (end - start))
    assert end - start > 0.05, f"the factorization took only {end - start:.3f} s"
    assert middle.sum() > 0, "no Python ran in the middle of the factorization: GIL held"


def test_a_pattern_is_analysed_once_by_threads_that_ask_together():
    orderings = Orderings(capacity=4)
    calls = []

    def compute() -> object:
        calls.append(threading.get_ident())
        time.sleep(0.2)
        return object()

    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda _: orderings.get(("k",), compute), range(4)))
    assert len(calls) == 1 and all(g is got[0] for g in got)

    def fail() -> object:
        raise RuntimeError("analysis failed")

    with pytest.raises(RuntimeError, match="analysis failed"):
        orderings.get(("bad",), fail)
    assert orderings.get(("bad",), compute) is not None  # a failure is not kept


def test_fields_computed_at_once_on_threads_equal_those_computed_one_by_one():
    cloud = random_sphere(4000, seed=5)
    surface = build_surface(cloud.points)
    regions = [
        ("obstacle", SphereSelector(center=(0.0, 0.0, 1.0), radius=0.5)),
        ("target", SphereSelector(center=(0.0, 0.0, -1.0), radius=0.5)),
    ]
    seg = segment(PointCloud(cloud.points), regions)

    def jobs(cache: SolverCache) -> list:
        return [
            lambda: behaviour_field(surface, seg, (5.0, 20.0), method="laplace", cache=cache),
            lambda: behaviour_field(surface, seg, (5.0, 20.0), method="heat", cache=cache),
            lambda: guidance_field(surface, seg, ["obstacle", "target"], cache=cache),
        ]

    alone = [job() for job in jobs(SolverCache())]
    shared = SolverCache()
    with ThreadPoolExecutor(3) as pool:
        together = [f.result() for f in [pool.submit(job) for job in jobs(shared)]]
    for a, b in zip(alone[:2], together[:2], strict=True):
        assert np.array_equal(a.value, b.value) and np.array_equal(a.gradient, b.gradient)
    assert np.array_equal(alone[2].flow, together[2].flow)
    assert np.array_equal(alone[2].target_log_potential, together[2].target_log_potential)
    assert len(shared.orderings) == 2  # the free points' systems share one analysis


def test_a_hermitian_matrix_is_factored_with_the_analysis_of_its_pattern():
    """Complex values make a Hermitian factor L Lᴴ; the analysis of the real matrix of the same
    pattern serves it."""
    a = grid_matrix(20)
    low = lower(a)
    symbolic = cholmod.Symbolic(400, low.indptr, low.indices)
    rng = np.random.default_rng(3)
    turn = np.exp(1j * rng.uniform(-np.pi, np.pi, size=low.nnz))
    turn[low.indices == np.repeat(np.arange(400), np.diff(low.indptr))] = 1.0  # real diagonal
    values = low.data * turn
    h = sp.csc_matrix((values, low.indices, low.indptr), shape=(400, 400))
    h = h + sp.triu(h.conj().T, k=1)
    f = cholmod.Factor(symbolic, low.indptr, low.indices, values)
    b = rng.normal(size=(400, 2)) + 1j * rng.normal(size=(400, 2))
    x = f.solve(b)
    assert x.dtype == np.complex128 and x.shape == b.shape
    assert np.abs(h @ x - b).max() <= 1e-12 * np.abs(b).max()
    real = cholmod.Factor(symbolic, low.indptr, low.indices, low.data)
    assert real.solve(b.real).dtype == np.float64
