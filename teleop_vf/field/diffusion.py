"""Diffusion on a point cloud: steady Laplace and one backward-Euler heat step, with Dirichlet
values imposed by elimination and zero Neumann wherever the domain ends.

A :class:`DiffusionProblem` says *where* (domain, Dirichlet set) and *how long* (``time``: None
for the steady state L u = 0, else t for (M + tL) u = M u0); a :class:`DiffusionSolver` factors
the reduced matrix once and solves any number of right-hand sides (values and initial states).
Following the paper's eq. (2)–(4): Dirichlet values g on ∂Ω_D, zero Neumann on the rest of the
domain's border — obtained by restricting the operator to the domain's own subgraph, so no flux
leaves through the border.

Elimination, not row overwriting: the unknowns are the non-Dirichlet domain points U, and
A_UU u_U = b_U − A_UD g_D. Overwriting rows of L with identity rows does not impose a value in a
heat step, where M is left untouched.

Backends: A_UU is symmetric positive definite (a Dirichlet point in every component for the
steady problem, M > 0 for a heat step), so it is factored by CHOLMOD's supernodal Cholesky (the
library bundled by ``cvxopt``, called through :mod:`teleop_vf.field.cholmod` so that the fields of one
cloud factor on several cores at once; 2–4× faster than SuperLU per field on these matrices) with
SuperLU as the fallback where cvxopt is not installed or a matrix is not positive definite;
``TELEOP_VF_SOLVER=superlu`` (or the ``backend`` argument) forces SuperLU. Problems of one
:class:`SolverCache` whose unknowns are the same points (the Laplace and heat fields and the
target potential) share one analysis, from whichever thread gets there first.

Tangent vectors: given a connection's transport phases ρ (unit complex numbers on the operator's
edges, :mod:`teleop_vf.field.connection`), the same elimination poses the vector problem with the
connection Laplacian, (L∇ z)_i = Σ_j w_ij (z_i − ρ_ij z_j) (Sharp, Soliman & Crane 2019, "The
Vector Heat Method", §5), in place of L: A_UU is then Hermitian positive definite with the
pattern of the scalar A_UU, so it shares the scalar system's analysis and is factored by CHOLMOD's
complex Cholesky (SuperLU's complex LU as the fallback). :func:`heat_transport_response` carries
tangent data as :func:`heat_log_response` carries scalars. (A connection's matrix is not an
M-matrix, so the sign argument below does not carry over to it; its accuracy far away is
checked against exact transports in the tests.)

Relative accuracy: all weights are non-negative, so A_UU is an M-matrix; its Cholesky factor, and
its LU factors without pivoting, keep that sign structure (non-positive off-diagonals: each entry
is a non-positive one minus non-negative products, exactly so in floating point), and forward and
back substitution then add only non-negative terms for non-negative data. Tiny values (a heat step
decays like exp(−d/h)) therefore keep their relative accuracy down to the float64 underflow;
:func:`heat_log_response` continues beyond it.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp

from teleop_vf.errors import TeleopVFError
from teleop_vf.field import cholmod
from teleop_vf.field.cholmod import NotPositiveDefinite
from teleop_vf.field.laplacian import LaplaceBeltrami

#: Values below this are recomputed by continuation (far above the float64 underflow, 2.2e-308).
RELIABLE_FLOOR = 1e-200
#: Environment variable naming the default backend of :func:`factor`.
BACKEND_ENV = "TELEOP_VF_SOLVER"
#: "auto": CHOLMOD where it is installed and the matrix is positive definite, else SuperLU.
BACKENDS = ("auto", "cholmod", "superlu")
#: Phases of a diffusion solve timed by a :class:`SolverCache` (``timings``): the reduced system
#: from the weights, CHOLMOD's analysis (AMD ordering and symbolic factorization, once per
#: pattern), the numeric factorization (per matrix; SuperLU's whole factorization) and the solves.
PHASES = ("assembly", "analysis", "numeric", "solve")


class DiffusionError(TeleopVFError, ValueError):
    """A diffusion problem that has no solution as posed."""


@dataclass(frozen=True)
class DiffusionProblem:
    """Where and how long to diffuse.

    ``domain``: points where u is defined (bool, N). ``dirichlet``: points of the domain with
    prescribed values. ``time``: None for steady Laplace, else the backward-Euler step t.
    """

    domain: np.ndarray
    dirichlet: np.ndarray
    time: float | None = None

    def __post_init__(self) -> None:
        if self.domain.shape != self.dirichlet.shape:
            raise DiffusionError("domain and Dirichlet masks differ in length")
        if np.any(self.dirichlet & ~self.domain):
            raise DiffusionError("Dirichlet points must lie in the domain")
        if self.time is not None and not (np.isfinite(self.time) and self.time > 0):
            raise DiffusionError(f"diffusion time must be positive and finite, got {self.time}")

    def key(self) -> tuple:
        h = hashlib.blake2b(digest_size=16)
        h.update(np.packbits(self.domain).tobytes())
        h.update(np.packbits(self.dirichlet).tobytes())
        return (h.hexdigest(), len(self.domain), self.time)


@dataclass(frozen=True)
class DiffusionSolver:
    """A factored diffusion problem on one operator; solves many right-hand sides.

    ``unconstrained`` marks domain points in connected components without any Dirichlet point:
    for the steady problem their values are not determined (any constant solves L u = 0), so
    they are excluded from the solve and set to the caller's ``fallback`` value.
    """

    problem: DiffusionProblem
    unknown: np.ndarray  # indices U
    known: np.ndarray  # indices D
    coupling: sp.csr_matrix  # A_UD
    mass: np.ndarray  # M on U (for the heat step's right-hand side)
    unconstrained: np.ndarray  # (N,) bool
    _lu: CholmodFactor | SuperLUFactor | None = field(repr=False)

    @property
    def backend(self) -> str | None:
        """Who factored the matrix: "cholmod" or "superlu" (None: there are no unknowns)."""
        return None if self._lu is None else self._lu.backend

    @property
    def transported(self) -> bool:
        """Whether this is a connection's (complex, Hermitian) problem."""
        return self.coupling.dtype.kind == "c"

    def solve(
        self,
        values: np.ndarray | None = None,
        initial: np.ndarray | None = None,
        fallback: float | np.ndarray = 0.0,
        source: np.ndarray | None = None,
    ) -> np.ndarray:
        """u on the whole cloud (N,) or (N, m) for m right-hand sides.

        ``values`` (N[, m]) are read at the Dirichlet points, ``initial`` (N[, m]) is u(·, 0) for
        a heat step, ``source`` (N[, m]) an integrated right-hand side f (L u = f, a Poisson
        problem). Points outside the domain are 0; unconstrained points get ``fallback``. For a
        connection's problem (``transported``) all of them are complex tangent coordinates.
        """
        n = len(self.problem.domain)
        dtype = self.coupling.dtype
        given = (values, initial, source)
        vector = all(a is None or np.ndim(a) == 1 for a in given)
        cols = max([np.shape(a)[1] for a in given if a is not None and np.ndim(a) == 2] or [1])

        def columns(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
            a = np.asarray(a, dtype=dtype)
            a = a[:, None] if a.ndim == 1 else a
            return np.broadcast_to(a[rows], (len(rows), cols))

        g = (
            np.zeros((len(self.known), cols), dtype)
            if values is None
            else columns(values, self.known)
        )
        rhs = -(self.coupling @ g)
        if initial is not None:
            rhs = rhs + self.mass[:, None] * columns(initial, self.unknown)
        if source is not None:
            rhs = rhs + columns(source, self.unknown)
        out = np.zeros((n, cols), dtype)
        if len(self.unknown):
            out[self.unknown] = self._lu.solve(np.ascontiguousarray(rhs))
        out[self.known] = g
        out[self.unconstrained] = fallback
        return out[:, 0] if vector else out


class SuperLUFactor:
    """Sparse LU of a symmetric M-matrix: minimum-degree ordering on A + Aᵀ, symmetric mode and
    diagonal pivots (no row exchanges), which keeps the factors' sign structure. A Hermitian
    positive definite matrix (complex) is factored the same way: it needs no pivoting either."""

    backend = "superlu"

    def __init__(self, matrix: sp.spmatrix | LowerTriangle) -> None:
        from scipy.sparse.linalg import splu  # (imported where used: CHOLMOD needs none of it)

        if isinstance(matrix, LowerTriangle):
            matrix = matrix.full()
        self._lu = splu(
            sp.csc_matrix(matrix),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """A⁻¹ rhs for rhs (n,) or (n, m)."""
        return self._lu.solve(rhs)


@dataclass(frozen=True)
class LowerTriangle:
    """The lower triangle of a symmetric matrix of order ``n`` as triplets sorted by column
    (CHOLMOD's input), and a digest of its sparsity pattern."""

    n: int
    values: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    key: tuple | None = None  # the pattern's key when known without reading the indices

    @classmethod
    def of(cls, matrix: sp.spmatrix) -> LowerTriangle:
        """The lower triangle of a symmetric sparse matrix (row i of it is its column i)."""
        m = sp.csr_matrix(matrix)
        if not m.has_sorted_indices:
            m = m.sorted_indices()
        n = m.shape[0]
        cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(m.indptr))
        rows = m.indices.astype(np.int64)
        lower = rows >= cols
        return cls(n, m.data[lower], rows[lower], cols[lower])

    def pattern_key(self) -> tuple[int, int, str]:
        """Order, entry count and a digest of the row and column indices (or ``key``)."""
        if self.key is not None:
            return self.key
        digest = hashlib.blake2b(digest_size=16)
        digest.update(self.rows.astype(np.int32).tobytes())
        digest.update(self.cols.astype(np.int32).tobytes())
        return (self.n, len(self.rows), digest.hexdigest())

    def indptr(self) -> np.ndarray:
        """Column starts of the triplets (they are sorted by column): the CSC form's indptr."""
        return np.concatenate(([0], np.cumsum(np.bincount(self.cols, minlength=self.n))))

    def full(self) -> sp.csc_matrix:
        """The whole symmetric (real) or Hermitian (complex) matrix."""
        low = sp.csc_matrix((self.values, (self.rows, self.cols)), shape=(self.n, self.n))
        upper = low.T.conj() if np.iscomplexobj(self.values) else low.T
        return (low + sp.triu(upper, k=1)).tocsc()


class CholmodFactor:
    """Supernodal Cholesky P A Pᵀ = L Lᵀ of a symmetric positive definite matrix by CHOLMOD
    (:mod:`teleop_vf.field.cholmod`: the library cvxopt bundles, called without holding the GIL),
    reading its lower triangle.

    Matrices with one sparsity pattern share, through ``orderings``, CHOLMOD's analysis (the AMD
    ordering P and the supernodal structure of L); each matrix has its own numeric factor.
    Raises :class:`NotPositiveDefinite` if A is not positive definite."""

    backend = "cholmod"

    def __init__(
        self, matrix: sp.spmatrix | LowerTriangle, orderings: Orderings | None = None
    ) -> None:
        if not cholmod.available():
            raise ImportError("the CHOLMOD backend needs cvxopt (pip install 'teleop_vf[cholmod]')")
        low = matrix if isinstance(matrix, LowerTriangle) else LowerTriangle.of(matrix)
        orderings = orderings if orderings is not None else Orderings(capacity=0)
        self._timings = orderings
        indptr = low.indptr()
        start = time.perf_counter()
        symbolic = orderings.get(
            low.pattern_key(), lambda: cholmod.Symbolic(low.n, indptr, low.rows)
        )
        start = orderings.spent("analysis", start)
        self._factor = cholmod.Factor(symbolic, indptr, low.rows, low.values)
        orderings.spent("numeric", start)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """A⁻¹ rhs for rhs (n,) or (n, m)."""
        start = time.perf_counter()
        out = self._factor.solve(rhs)
        self._timings.spent("solve", start)
        return out


class _Pending:
    """An analysis that one thread is computing and others may wait for."""

    def __init__(self) -> None:
        self._done = threading.Event()
        self._value: object | None = None
        self._error: BaseException | None = None

    def set(self, value: object | None, error: BaseException | None = None) -> None:
        self._value, self._error = value, error
        self._done.set()

    def wait(self) -> object:
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value


class Orderings:
    """CHOLMOD's analyses (ordering and symbolic factor) by sparsity pattern, the ``capacity``
    most recent ones: matrices with the same pattern (the Laplace and heat systems on the same
    unknowns) share one. Safe across threads: a pattern is analysed once, by the first thread
    that asks; the others wait for it."""

    def __init__(self, capacity: int = 4) -> None:
        self.capacity = capacity
        self._entries: OrderedDict[tuple, _Pending] = OrderedDict()
        self._lock = threading.Lock()
        #: Seconds spent per phase by the systems of these patterns (see :data:`PHASES`),
        #: summed over the threads that built them.
        self.timings: dict[str, float] = dict.fromkeys(PHASES, 0.0)

    def spent(self, phase: str, since: float) -> float:
        """Add the seconds from ``since`` to ``phase``; returns the present time."""
        now = time.perf_counter()
        with self._lock:
            self.timings[phase] += now - since
        return now

    def get(self, key: tuple, compute: Callable[[], object]) -> object:
        """The analysis kept for the pattern ``key`` (see :meth:`LowerTriangle.pattern_key`),
        else ``compute()`` (then kept)."""
        if self.capacity <= 0:
            return compute()
        with self._lock:
            entry = self._entries.get(key)
            mine = entry is None
            if mine:
                entry = self._entries[key] = _Pending()
            else:
                self._entries.move_to_end(key)
        if mine:
            try:
                entry.set(compute())
            except BaseException as error:
                with self._lock:
                    self._entries.pop(key, None)
                entry.set(None, error)
                raise
            with self._lock:
                while len(self._entries) > self.capacity:
                    self._entries.popitem(last=False)
        return entry.wait()

    def __len__(self) -> int:
        return len(self._entries)


def resolve_backend(backend: str | None = None) -> str:
    """The backend to use: ``backend`` if given, else ``$TELEOP_VF_SOLVER``, else "auto"."""
    choice = backend if backend is not None else os.environ.get(BACKEND_ENV) or "auto"
    choice = choice.strip().lower()
    if choice not in BACKENDS:
        raise ValueError(f"unknown sparse backend '{choice}' (use one of {', '.join(BACKENDS)})")
    return choice


def cholmod_available() -> bool:
    """Whether the CHOLMOD backend can be used (cvxopt, which bundles it, is installed)."""
    return cholmod.available()


def factor(
    matrix: sp.spmatrix | LowerTriangle,
    backend: str | None = None,
    orderings: Orderings | None = None,
) -> CholmodFactor | SuperLUFactor:
    """Factor a symmetric M-matrix (positive definite as the problems here pose it).

    ``backend`` (see :func:`resolve_backend`): "cholmod" requires cvxopt and a positive definite
    matrix; "superlu" always uses SuperLU; "auto" tries CHOLMOD and falls back to SuperLU.
    ``orderings``: where CHOLMOD finds and keeps orderings by sparsity pattern."""
    choice = resolve_backend(backend)
    if choice == "superlu" or (choice == "auto" and not cholmod_available()):
        return SuperLUFactor(matrix)
    try:
        return CholmodFactor(matrix, orderings)
    except NotPositiveDefinite:
        if choice == "cholmod":
            raise
        return SuperLUFactor(matrix)


def build_solver(
    operator: LaplaceBeltrami,
    problem: DiffusionProblem,
    backend: str | None = None,
    orderings: Orderings | None = None,
    phase: np.ndarray | None = None,
) -> DiffusionSolver:
    """Factor the problem's reduced matrix (see module docstring); ``backend`` and ``orderings``
    as in :func:`factor`. ``phase``: a connection's transport ρ_pq (complex, unit) at each stored
    entry (p, q) of ``operator.weights`` (the turn that carries tangent coordinates at q into
    p's frame, with ρ_qp = conj(ρ_pq)); the problem is then the connection Laplacian's, on
    complex tangent coordinates."""
    start = time.perf_counter()
    domain = np.asarray(problem.domain, dtype=bool)
    dirichlet = np.asarray(problem.dirichlet, dtype=bool)
    n = len(domain)
    w = operator.weights if sp.isspmatrix_csr(operator.weights) else sp.csr_matrix(operator.weights)
    indptr, indices = w.indptr, w.indices
    unconstrained = np.zeros(n, dtype=bool)
    if problem.time is None:
        # Steady: points in components without a Dirichlet point are not determined.
        unconstrained = domain & ~_reached(indptr, indices, w.data, domain, dirichlet)
    free = domain & ~dirichlet & ~unconstrained
    unknown = np.flatnonzero(free)
    known = np.flatnonzero(dirichlet)
    low, coupling = _reduced_system(w, operator.mass, domain, unknown, known, problem.time, phase)
    orderings = orderings if orderings is not None else Orderings(capacity=0)
    start = orderings.spent("assembly", start)
    lu = factor(low, backend, orderings) if len(unknown) else None
    if lu is not None and lu.backend == "superlu":
        orderings.spent("numeric", start)
    return DiffusionSolver(
        problem=problem,
        unknown=unknown,
        known=known,
        coupling=coupling,
        mass=operator.mass[unknown],
        unconstrained=unconstrained,
        _lu=lu,
    )


def _reduced_system(
    weights_matrix: sp.csr_matrix,
    mass: np.ndarray,
    domain: np.ndarray,
    unknown: np.ndarray,
    known: np.ndarray,
    time: float | None,
    phase: np.ndarray | None = None,
) -> tuple[LowerTriangle, sp.csr_matrix]:
    """A_UU (lower triangle) and A_UD of A = L_Ω (steady) or M + t L_Ω (heat step), L_Ω the
    stiffness of the domain's subgraph (zero Neumann at its border), straight from the CSR
    arrays of the weights: no restricted copy of the operator, no submatrix slicing. With
    ``phase`` (see :func:`build_solver`) L_Ω is the connection Laplacian and A is complex."""
    n = len(domain)
    where_u = np.full(n, -1, dtype=np.int64)
    where_u[unknown] = np.arange(len(unknown))
    where_d = np.full(n, -1, dtype=np.int64)
    where_d[known] = np.arange(len(known))
    heat = time is not None
    indptr = weights_matrix.indptr
    cap = len(unknown) + int(np.sum(indptr[unknown + 1] - indptr[unknown]))
    if phase is not None:
        phase = np.ascontiguousarray(phase, dtype=np.complex128)
        if phase.shape != weights_matrix.data.shape:
            raise DiffusionError("transport phases must match the operator's stored weights")
    dtype = np.float64 if phase is None else np.complex128
    vals, rows, cols, c_ptr, c_idx, c_val = _assemble(
        indptr,
        weights_matrix.indices,
        weights_matrix.data,
        phase,
        mass,
        domain,
        unknown,
        where_u,
        where_d,
        float(time) if heat else 1.0,
        heat,
        np.empty(cap, dtype),
        np.empty(cap, dtype),
    )
    # The pattern is that of the weights' non-zero entries among the unknowns: a digest of the
    # weights' pattern (once per operator) and of the unknown set identifies it.
    digest = hashlib.blake2b(np.packbits(where_u >= 0).tobytes(), digest_size=16)
    key = (len(unknown), len(rows), _weights_digest(weights_matrix), digest.hexdigest())
    low = LowerTriangle(len(unknown), vals, rows, cols, key)
    coupling = sp.csr_matrix((c_val, c_idx, c_ptr), shape=(len(unknown), len(known)))
    return low, coupling


_WEIGHT_DIGESTS: OrderedDict[int, tuple[weakref.ref, str]] = OrderedDict()


def _weights_digest(weights: sp.csr_matrix) -> str:
    """A digest of the pattern of the non-zero weights, remembered per weights matrix (an
    operator's weights do not change, as :class:`SolverCache` assumes too)."""
    seen = _WEIGHT_DIGESTS.get(id(weights))
    if seen is not None and seen[0]() is weights:
        return seen[1]
    digest = hashlib.blake2b(digest_size=16)
    for part in (weights.indptr, weights.indices, np.packbits(weights.data == 0)):
        digest.update(np.ascontiguousarray(part).tobytes())
    _WEIGHT_DIGESTS[id(weights)] = (weakref.ref(weights), digest.hexdigest())
    while len(_WEIGHT_DIGESTS) > 8:
        _WEIGHT_DIGESTS.popitem(last=False)
    return digest.hexdigest()


@numba.njit(cache=True)
def _assemble(
    indptr, indices, weights, phase, mass, domain, unknown, where_u, where_d, t, heat, vals, c_val
):  # pragma: no cover - compiled
    """Row j of A for unknown point p: diagonal [m_p] + t Σ_{q∈Ω, q≠p} w_pq, off-diagonals
    −t w_pq; those to unknowns q after p (the lower triangle, column j) and those to Dirichlet
    points (the coupling A_UD, CSR), into ``vals`` and ``c_val`` (one slot per unknown and per
    stored weight of its row). With ``phase`` (not None) the off-diagonals carry the transport:
    A_pq = −t w_pq ρ_pq, so the lower triangle's A_qp is −t w_pq conj(ρ_pq)."""
    nu = len(unknown)
    cap = len(vals)
    rows = np.empty(cap, dtype=np.int64)
    cols = np.empty(cap, dtype=np.int64)
    c_ptr = np.zeros(nu + 1, dtype=np.int64)
    c_idx = np.empty(cap, dtype=np.int64)
    m = 0
    c = 0
    for j in range(nu):
        p = unknown[j]
        diag_at = m
        rows[m] = j
        cols[m] = j
        m += 1
        total = 0.0
        for e in range(indptr[p], indptr[p + 1]):
            q = indices[e]
            wq = weights[e]
            if q == p or not domain[q] or wq == 0.0:
                continue
            total += wq
            if where_u[q] > j:
                if phase is None:
                    vals[m] = -t * wq
                else:
                    vals[m] = -t * wq * np.conj(phase[e])
                rows[m] = where_u[q]
                cols[m] = j
                m += 1
            elif where_d[q] >= 0:
                c_idx[c] = where_d[q]
                if phase is None:
                    c_val[c] = -t * wq
                else:
                    c_val[c] = -t * wq * phase[e]
                c += 1
        vals[diag_at] = t * total + (mass[p] if heat else 0.0)
        c_ptr[j + 1] = c
    return vals[:m], rows[:m], cols[:m], c_ptr, c_idx[:c], c_val[:c]


@numba.njit(cache=True)
def _reached(indptr, indices, weights, domain, seeds):  # pragma: no cover - compiled
    """Domain points joined to a seed by edges of non-zero weight inside the domain (BFS)."""
    n = len(domain)
    seen = np.zeros(n, dtype=np.bool_)
    stack = np.empty(n, dtype=np.int64)
    top = 0
    for p in range(n):
        if seeds[p] and domain[p]:
            seen[p] = True
            stack[top] = p
            top += 1
    while top > 0:
        top -= 1
        p = stack[top]
        for e in range(indptr[p], indptr[p + 1]):
            q = indices[e]
            if domain[q] and not seen[q] and weights[e] != 0.0:
                seen[q] = True
                stack[top] = q
                top += 1
    return seen


class SolverCache:
    """Factorizations kept while the cloud (operator) and the boundary sets are unchanged.

    Keyed on the operator and a digest of the problem's masks and time; least recently used
    entries are dropped beyond ``capacity``. ``hits`` and ``misses`` count lookups. ``backend``
    is passed to :func:`build_solver` (None: ``$TELEOP_VF_SOLVER``, else "auto"); the cache also
    keeps the orderings of the last few sparsity patterns, which problems with the same unknowns
    share (a Laplace and a heat field with the same Dirichlet set, the target potential).
    """

    def __init__(self, capacity: int = 16, backend: str | None = None) -> None:
        self._entries: OrderedDict[tuple, tuple[tuple[weakref.ref, ...], DiffusionSolver]] = (
            OrderedDict()
        )
        self.capacity = capacity
        self.backend = None if backend is None else resolve_backend(backend)
        self.orderings = Orderings()
        self.hits = 0
        self.misses = 0

    @property
    def timings(self) -> dict[str, float]:
        """Seconds spent per phase (:data:`PHASES`) by the systems built through this cache (the
        solves of SuperLU factors are not counted)."""
        return self.orderings.timings

    def get(
        self,
        operator: LaplaceBeltrami,
        problem: DiffusionProblem,
        phase: np.ndarray | None = None,
    ) -> DiffusionSolver:
        """The solver of ``problem`` on ``operator`` (with a connection's ``phase``, see
        :func:`build_solver`), built on the first request."""
        owners = (operator,) if phase is None else (operator, phase)
        key = (*map(id, owners), *problem.key())
        entry = self._entries.get(key)
        if entry is not None and all(ref() is o for ref, o in zip(entry[0], owners)):
            self._entries.move_to_end(key)
            self.hits += 1
            return entry[1]
        self.misses += 1
        solver = build_solver(operator, problem, self.backend, self.orderings, phase)
        self._entries[key] = (tuple(weakref.ref(o) for o in owners), solver)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)
        return solver


def heat_log_response(
    operator: LaplaceBeltrami,
    domain: np.ndarray,
    dirichlet: np.ndarray,
    values: np.ndarray,
    time: float,
    cache: SolverCache | None = None,
) -> np.ndarray:
    """log u (N, m) for one heat step with non-negative Dirichlet data ``values`` (N, m) on
    ``dirichlet``, u(·,0) = 0, zero Neumann at the domain's border — finite at every point the
    heat reaches, however far. All m columns share one factorization.

    One step with t = h² decays like exp(−d/h) and underflows float64 beyond about 700 spacings.
    Each column is scaled to a maximum of 1 first; where it then falls below
    :data:`RELIABLE_FLOOR`, the same equations are solved again on the remaining points with
    Dirichlet data from the reliable layer next to them, rescaled to 1: by linearity and
    uniqueness that is the same field times a known factor. Points the heat never reaches (no
    path to a positive Dirichlet value) get −inf.
    """
    cache = cache if cache is not None else SolverCache(capacity=4)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    dirichlet = dirichlet & domain
    data = values[dirichlet]
    if np.any(data < 0) or not np.all(np.isfinite(data)):
        raise DiffusionError("heat responses need finite, non-negative Dirichlet data")
    n, m = values.shape
    scale = data.max(axis=0) if len(data) else np.zeros(m)
    live = scale > 0
    log_u = np.full((n, m), -np.inf)
    if not live.any():
        return log_u
    solver = cache.get(operator, DiffusionProblem(domain, dirichlet, time))
    scaled = values[:, live] / scale[live]
    u = solver.solve(values=scaled)
    if u.ndim == 1:
        u = u[:, None]
    with np.errstate(divide="ignore"):
        for c, col in enumerate(np.flatnonzero(live)):
            zero_data = dirichlet & (scaled[:, c] == 0)
            log_u[:, col] = _continued_log(
                operator, domain, zero_data, u[:, c], time, cache.backend
            )
            log_u[:, col] += np.log(scale[col])
    return log_u


def _continued_log(
    operator: LaplaceBeltrami,
    domain: np.ndarray,
    zero_data: np.ndarray,
    u: np.ndarray,
    time: float,
    backend: str | None = None,
) -> np.ndarray:
    """log u of one heat response, continued where u is below the reliable floor (see
    :func:`heat_log_response`); ``zero_data`` are Dirichlet points held at 0."""
    log_u = np.full(len(u), -np.inf)
    good = domain & (u >= RELIABLE_FLOOR)
    log_u[good] = np.log(u[good])
    remaining = domain & ~good & ~zero_data
    while remaining.any():
        # The reliable points next to the remaining ones become the next Dirichlet layer.
        near = operator.weights @ remaining.astype(np.float64) > 0
        layer = near & domain & ~remaining & np.isfinite(log_u)
        if not layer.any():
            break
        shift = float(np.max(log_u[layer]))
        data = np.zeros(len(u))
        data[layer] = np.exp(log_u[layer] - shift)
        sub = remaining | layer | (zero_data & near)
        solver = build_solver(operator, DiffusionProblem(sub, sub & ~remaining, time), backend)
        v = solver.solve(values=data)
        good = remaining & (v >= RELIABLE_FLOOR)
        if not good.any():
            break
        log_u[good] = np.log(v[good]) + shift
        remaining &= ~good
    return log_u


def heat_transport_response(
    operator: LaplaceBeltrami,
    domain: np.ndarray,
    dirichlet: np.ndarray,
    data: np.ndarray,
    time: float,
    phase: np.ndarray,
    cache: SolverCache | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One heat step of tangent data and one of their indicator: ``(ratio, log_phi)``.

    X solves the connection's heat step ((M + t L∇) X = 0 on the unknowns, ``phase`` as in
    :func:`build_solver`) with the complex tangent coordinates ``data`` (N,) on ``dirichlet``;
    φ solves the scalar step on the same edges with 1 there. ``ratio`` = X/φ (complex; |ratio| ≤ 1
    by the discrete Kato inequality: the transport only turns what the scalar step carries) and
    ``log_phi`` = log φ are finite at every point the heat reaches, however far: where φ falls
    below :data:`RELIABLE_FLOOR` both steps are solved again on the remaining points, from the
    reliable layer next to them with data φ and X rescaled by one factor, as in
    :func:`heat_log_response`; the ratio is unchanged by the factor. Points the heat never
    reaches get ratio 0 and log φ = −inf.
    """
    cache = cache if cache is not None else SolverCache(capacity=4)
    dirichlet = dirichlet & domain
    data = np.asarray(data, dtype=np.complex128)
    n = len(domain)
    ratio = np.zeros(n, dtype=np.complex128)
    log_phi = np.full(n, -np.inf)
    if not dirichlet.any():
        return ratio, log_phi
    problem = DiffusionProblem(domain, dirichlet, time)
    phi = cache.get(operator, problem).solve(values=dirichlet.astype(np.float64))
    x = cache.get(operator, problem, phase).solve(values=data)
    good = domain & (phi >= RELIABLE_FLOOR)
    with np.errstate(divide="ignore"):
        log_phi[good] = np.log(phi[good])
    ratio[good] = x[good] / phi[good]
    remaining = domain & ~good
    while remaining.any():
        # The reliable points next to the remaining ones become the next Dirichlet layer.
        near = operator.weights @ remaining.astype(np.float64) > 0
        layer = near & domain & ~remaining & np.isfinite(log_phi)
        if not layer.any():
            break
        shift = float(np.max(log_phi[layer]))
        scale = np.zeros(n)
        scale[layer] = np.exp(log_phi[layer] - shift)
        sub = DiffusionProblem(remaining | layer, layer, time)
        v = build_solver(operator, sub, cache.backend).solve(values=scale)
        y = build_solver(operator, sub, cache.backend, phase=phase).solve(values=ratio * scale)
        good = remaining & (v >= RELIABLE_FLOOR)
        if not good.any():
            break
        log_phi[good] = np.log(v[good]) + shift
        ratio[good] = y[good] / v[good]
        remaining &= ~good
    return ratio, log_phi
