"""CHOLMOD's supernodal sparse Cholesky (Chen, Davis, Hager & Rajamanickam 2008), called through
ctypes so that analysis, factorization and solves release the GIL.

The library is the one cvxopt's wheels bundle (SuiteSparse built with its BLAS): cvxopt's own
Python interface holds the GIL for the whole factorization, which serialises the fields of one
cloud on a 2-core machine; through ctypes two factorizations run on two cores at once, and no
matrix is converted to cvxopt's types. Only the public C API is used: ``cholmod_start``,
``cholmod_analyze`` (AMD ordering and symbolic factorization), ``cholmod_copy_factor``,
``cholmod_factorize``, ``cholmod_solve`` and the matching ``free`` calls, with the sparse and
dense structs of ``cholmod.h``; of ``cholmod_common`` only its first fields are set (the choice of
a supernodal factor and no printing), after checking that the library put its documented
defaults at those offsets.

A :class:`Symbolic` analysis is read-only once made and is shared by every matrix of its pattern;
each :class:`Factor` owns a copy with its numbers and its own ``cholmod_common`` (CHOLMOD's
workspace), so factors can be made and used from different threads.

Real symmetric and complex Hermitian matrices take the same calls: the analysis is of the pattern
alone, and the sparse and dense structs say by their ``xtype`` whether the values are real or
complex (interleaved real and imaginary parts, CHOLMOD_COMPLEX), so a Hermitian matrix of a real
matrix's pattern shares its analysis.
"""

from __future__ import annotations

import ctypes
import glob
import os
import threading
import weakref

import numpy as np

from teleop_vf.errors import TeleopVFError

__all__ = ["CholmodError", "Factor", "NotPositiveDefinite", "Symbolic", "available", "library"]

_INT, _DOUBLE = 0, 0  # itype CHOLMOD_INT, dtype CHOLMOD_DOUBLE
_REAL, _COMPLEX = 1, 2  # xtype CHOLMOD_REAL, CHOLMOD_COMPLEX (interleaved re, im)
_SOLVE_A = 0  # CHOLMOD_A: solve A x = b
_SUPERNODAL = 2  # CHOLMOD_SUPERNODAL
_COMMON_BYTES = 1 << 16  # more than any version's cholmod_common


class CholmodError(TeleopVFError, RuntimeError):
    """CHOLMOD could not be loaded or failed (out of memory, a malformed matrix)."""


class NotPositiveDefinite(TeleopVFError, ArithmeticError):
    """CHOLMOD found a matrix that is not positive definite."""


class _Sparse(ctypes.Structure):
    _fields_ = [
        ("nrow", ctypes.c_size_t),
        ("ncol", ctypes.c_size_t),
        ("nzmax", ctypes.c_size_t),
        ("p", ctypes.c_void_p),
        ("i", ctypes.c_void_p),
        ("nz", ctypes.c_void_p),
        ("x", ctypes.c_void_p),
        ("z", ctypes.c_void_p),
        ("stype", ctypes.c_int),
        ("itype", ctypes.c_int),
        ("xtype", ctypes.c_int),
        ("dtype", ctypes.c_int),
        ("sorted", ctypes.c_int),
        ("packed", ctypes.c_int),
    ]


class _Dense(ctypes.Structure):
    _fields_ = [
        ("nrow", ctypes.c_size_t),
        ("ncol", ctypes.c_size_t),
        ("nzmax", ctypes.c_size_t),
        ("d", ctypes.c_size_t),
        ("x", ctypes.c_void_p),
        ("z", ctypes.c_void_p),
        ("xtype", ctypes.c_int),
        ("dtype", ctypes.c_int),
    ]


class _FactorHead(ctypes.Structure):
    """The first fields of ``cholmod_factor``: its order and the column where it stopped."""

    _fields_ = [("n", ctypes.c_size_t), ("minor", ctypes.c_size_t)]


class _CommonHead(ctypes.Structure):
    """The first fields of ``cholmod_common``, the same in every CHOLMOD release since 1.0."""

    _fields_ = [
        ("dbound", ctypes.c_double),
        ("grow0", ctypes.c_double),
        ("grow1", ctypes.c_double),
        ("grow2", ctypes.c_size_t),
        ("maxrank", ctypes.c_size_t),
        ("supernodal_switch", ctypes.c_double),
        ("supernodal", ctypes.c_int),
        ("final_asis", ctypes.c_int),
        ("final_super", ctypes.c_int),
        ("final_ll", ctypes.c_int),
        ("final_pack", ctypes.c_int),
        ("final_monotonic", ctypes.c_int),
        ("final_resymbol", ctypes.c_int),
        ("zrelax", ctypes.c_double * 3),
        ("nrelax", ctypes.c_size_t * 3),
        ("prefer_zomplex", ctypes.c_int),
        ("prefer_upper", ctypes.c_int),
        ("quick_return_if_not_posdef", ctypes.c_int),
        ("prefer_binary", ctypes.c_int),
        ("print", ctypes.c_int),
    ]

    def has_defaults(self) -> bool:
        """Whether these are cholmod_start's documented defaults (so the offsets are right)."""
        return (
            (self.dbound, self.grow0, self.grow1, self.grow2, self.maxrank) == (0.0, 1.2, 1.2, 5, 8)
            and self.supernodal_switch == 40.0
            and self.supernodal == 1  # CHOLMOD_AUTO
            and (self.final_asis, self.final_super, self.final_ll) == (1, 1, 0)
            and tuple(self.zrelax) == (0.8, 0.1, 0.05)
            and tuple(self.nrelax) == (4, 16, 48)
            and (self.prefer_zomplex, self.prefer_upper) == (0, 1)
        )


_P = ctypes.c_void_p
_LOCK = threading.Lock()
_LIBRARY: list[ctypes.CDLL | None] = []  # [] until looked for


def _library_path() -> str | None:
    """The libcholmod that cvxopt loaded (as its process maps show), else one beside cvxopt."""
    import cvxopt  # raises ImportError where cvxopt is missing
    import cvxopt.cholmod  # loads the bundled SuiteSparse and its BLAS

    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.split()[-1] if line.strip() else ""
                if "libcholmod" in os.path.basename(path) and os.path.exists(path):
                    return path
    except OSError:
        pass
    here = os.path.dirname(cvxopt.__file__)
    found = sorted(glob.glob(os.path.join(here, os.pardir, "cvxopt.libs", "libcholmod*.so*")))
    return found[0] if found else None


def _load() -> ctypes.CDLL | None:
    path = _library_path()
    if path is None:
        return None
    lib = ctypes.CDLL(path)  # ctypes.CDLL releases the GIL during each call
    lib.cholmod_start.argtypes = [_P]
    lib.cholmod_finish.argtypes = [_P]
    lib.cholmod_analyze.argtypes = [ctypes.POINTER(_Sparse), _P]
    lib.cholmod_analyze.restype = _P
    lib.cholmod_copy_factor.argtypes = [_P, _P]
    lib.cholmod_copy_factor.restype = _P
    lib.cholmod_factorize.argtypes = [ctypes.POINTER(_Sparse), _P, _P]
    lib.cholmod_factorize.restype = ctypes.c_int
    lib.cholmod_solve.argtypes = [ctypes.c_int, _P, ctypes.POINTER(_Dense), _P]
    lib.cholmod_solve.restype = ctypes.POINTER(_Dense)
    lib.cholmod_free_factor.argtypes = [ctypes.POINTER(_P), _P]
    lib.cholmod_free_dense.argtypes = [ctypes.POINTER(ctypes.POINTER(_Dense)), _P]
    probe = ctypes.create_string_buffer(_COMMON_BYTES)
    lib.cholmod_start(probe)
    ok = _CommonHead.from_buffer(probe).has_defaults()
    lib.cholmod_finish(probe)
    return lib if ok else None


def library() -> ctypes.CDLL | None:
    """The loaded CHOLMOD library, or None where cvxopt (which bundles it) is not installed or
    its ``cholmod_common`` is laid out differently."""
    try:
        import cvxopt.cholmod  # noqa: F401 — ask each time: None in sys.modules hides it
    except ImportError:
        return None
    with _LOCK:
        if not _LIBRARY:
            try:
                _LIBRARY.append(_load())
            except (ImportError, OSError, AttributeError):
                _LIBRARY.append(None)
        return _LIBRARY[0]


def available() -> bool:
    """Whether CHOLMOD can be used here."""
    return library() is not None


class _Common:
    """One ``cholmod_common``: CHOLMOD's parameters and workspace, for one thread at a time."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        self.buffer = ctypes.create_string_buffer(_COMMON_BYTES)
        lib.cholmod_start(self.buffer)
        head = _CommonHead.from_buffer(self.buffer)
        head.supernodal = _SUPERNODAL
        head.print = 0
        self.address = ctypes.addressof(self.buffer)
        self._finalizer = weakref.finalize(self, lib.cholmod_finish, self.buffer)


def _xtype(values: np.ndarray) -> tuple[np.dtype, int]:
    """The numpy type and CHOLMOD xtype for values: complex ones stay complex, others are real."""
    if np.iscomplexobj(values):
        return np.dtype(np.complex128), _COMPLEX
    return np.dtype(np.float64), _REAL


class _Lower:
    """The lower triangle of a symmetric (real) or Hermitian (complex) matrix as a
    ``cholmod_sparse`` (stype −1) over arrays that it keeps alive."""

    def __init__(self, n: int, indptr: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
        dtype, xtype = _xtype(values)
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int32)
        self.rows = np.ascontiguousarray(rows, dtype=np.int32)
        self.values = np.ascontiguousarray(values, dtype=dtype)
        self.struct = _Sparse(
            n, n, len(self.values),
            self.indptr.ctypes.data, self.rows.ctypes.data, None, self.values.ctypes.data, None,
            -1, _INT, xtype, _DOUBLE, 1, 1,
        )  # fmt: skip


def _free_factor(lib: ctypes.CDLL, pointer: int, common: _Common) -> None:
    lib.cholmod_free_factor(ctypes.byref(_P(pointer)), common.address)


class Symbolic:
    """CHOLMOD's analysis of a sparsity pattern: the AMD ordering and the supernodal structure of
    L. Read-only once made; :class:`Factor` copies it."""

    def __init__(self, n: int, indptr: np.ndarray, rows: np.ndarray) -> None:
        lib = library()
        if lib is None:
            raise ImportError("the CHOLMOD backend needs cvxopt (pip install cvxopt)")
        self._lib = lib
        self.n = n
        self._common = _Common(lib)
        pattern = _Lower(n, indptr, rows, np.ones(len(rows)))
        pointer = lib.cholmod_analyze(ctypes.byref(pattern.struct), self._common.address)
        if not pointer:
            raise CholmodError(f"CHOLMOD could not analyse a matrix of order {n}")
        self.pointer = pointer
        self._finalizer = weakref.finalize(self, _free_factor, lib, pointer, self._common)


class Factor:
    """The numeric Cholesky factor of one matrix of a :class:`Symbolic` pattern (its lower
    triangle in CSC: ``indptr``, sorted ``rows``, ``values``; complex values for a Hermitian
    matrix, factored as L Lᴴ). Raises :class:`NotPositiveDefinite` where the matrix is not
    positive definite."""

    def __init__(
        self, symbolic: Symbolic, indptr: np.ndarray, rows: np.ndarray, values: np.ndarray
    ) -> None:
        lib = symbolic._lib
        self._lib = lib
        self.n = n = symbolic.n
        self._common = common = _Common(lib)
        self._lock = threading.Lock()
        self._symbolic = symbolic  # keeps the analysis alive while this copy exists
        pointer = lib.cholmod_copy_factor(symbolic.pointer, common.address)
        if not pointer:
            raise CholmodError(f"CHOLMOD could not copy the analysis of order {n}")
        self._pointer = pointer
        self._finalizer = weakref.finalize(self, _free_factor, lib, pointer, common)
        matrix = _Lower(n, indptr, rows, values)
        self.dtype, self._xtype = _xtype(matrix.values)
        ok = lib.cholmod_factorize(ctypes.byref(matrix.struct), pointer, common.address)
        minor = _FactorHead.from_address(pointer).minor
        if minor < n:
            raise NotPositiveDefinite(
                f"matrix of order {n} is not positive definite (CHOLMOD stopped at column {minor})"
            )
        if not ok:
            raise CholmodError(f"CHOLMOD could not factor a matrix of order {n}")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """A⁻¹ rhs for rhs (n,) or (n, m); complex for a Hermitian factor."""
        b = np.asfortranarray(np.asarray(rhs, dtype=self.dtype).reshape(self.n, -1))
        m = b.shape[1]
        dense = _Dense(self.n, m, self.n * m, self.n, b.ctypes.data, None, self._xtype, _DOUBLE)
        with self._lock:
            x = self._lib.cholmod_solve(
                _SOLVE_A, self._pointer, ctypes.byref(dense), self._common.address
            )
            if not x:
                raise CholmodError(f"CHOLMOD could not solve with a factor of order {self.n}")
            try:
                if x.contents.xtype != self._xtype:
                    raise CholmodError(f"CHOLMOD solved into xtype {x.contents.xtype}")
                values = ctypes.cast(x.contents.x, ctypes.POINTER(ctypes.c_double))
                if self._xtype == _REAL:
                    out = np.ctypeslib.as_array(values, (m, self.n)).T.copy()
                else:
                    flat = np.ctypeslib.as_array(values, (m, 2 * self.n))
                    out = flat.view(np.complex128).T.copy()
            finally:
                self._lib.cholmod_free_dense(ctypes.byref(x), self._common.address)
        return out.reshape(np.shape(rhs))
