"""Sparse assembly kernels: the symmetric weights W = (A + Aᵀ)/2 of one-sided triplets and the
graph Laplacian L = diag(W·1) − W, merged row by row straight into CSR."""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp


def symmetric_laplacian(
    n: int, rows: np.ndarray, cols: np.ndarray, weights: np.ndarray
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """W = (A + Aᵀ)/2 of the one-sided weights A (triplets) and L = diag(W·1) − W, as CSR with
    sorted indices: A and Aᵀ bucketed by row (Aᵀ comes out sorted), then each row of W merged
    from the two (no COO conversion or sum of matrices)."""
    ap, ai, av, tp = _rows_of(n, rows, cols, weights)
    _sort_rows(ap, ai, av)
    ti, tv = _transpose(n, ap, ai, av, tp)
    wp, wi, wd, lp, li, ld = _merge_halves(n, ap, ai, av, tp, ti, tv)
    W = sp.csr_matrix((wd, wi, wp), shape=(n, n))
    L = sp.csr_matrix((ld, li, lp), shape=(n, n))
    W.has_sorted_indices = True
    L.has_sorted_indices = True
    return W, L


@numba.njit(cache=True)
def _rows_of(n, rows, cols, vals):  # pragma: no cover - compiled
    """CSR arrays of A from its triplets (rows not yet sorted), and the row starts of Aᵀ."""
    m = len(rows)
    ap = np.zeros(n + 1, np.int64)
    tp = np.zeros(n + 1, np.int64)
    for t in range(m):
        ap[rows[t] + 1] += 1
        tp[cols[t] + 1] += 1
    for i in range(n):
        ap[i + 1] += ap[i]
        tp[i + 1] += tp[i]
    ai = np.empty(m, np.int64)
    av = np.empty(m)
    fill = ap[:-1].copy()
    for t in range(m):
        a = fill[rows[t]]
        ai[a] = cols[t]
        av[a] = vals[t]
        fill[rows[t]] += 1
    return ap, ai, av, tp


@numba.njit(cache=True)
def _sort_rows(ap, ai, av):  # pragma: no cover - compiled
    """Each CSR row sorted by column in place (insertion sort: rows are short)."""
    for i in range(len(ap) - 1):
        a = ap[i]
        for t in range(a + 1, ap[i + 1]):
            c = ai[t]
            v = av[t]
            s = t
            while s > a and ai[s - 1] > c:
                ai[s] = ai[s - 1]
                av[s] = av[s - 1]
                s -= 1
            ai[s] = c
            av[s] = v


@numba.njit(cache=True)
def _transpose(n, ap, ai, av, tp):  # pragma: no cover - compiled
    """Columns and values of Aᵀ (row starts ``tp``); scanning A by row sorts each Aᵀ row."""
    ti = np.empty(len(ai), np.int64)
    tv = np.empty(len(ai))
    fill = tp[:-1].copy()
    for i in range(n):
        for t in range(ap[i], ap[i + 1]):
            c = ai[t]
            f = fill[c]
            ti[f] = i
            tv[f] = av[t]
            fill[c] += 1
    return ti, tv


@numba.njit(cache=True)
def _merge_halves(n, ap, ai, av, tp, ti, tv):  # pragma: no cover - compiled
    """CSR arrays of W = (A + Aᵀ)/2 and of L = diag(W·1) − W, each row the merge of the sorted
    rows of A and Aᵀ (an edge given from both sides summed). A point without weights (isolated)
    gets no diagonal entry either."""
    wp = np.zeros(n + 1, np.int64)
    for i in range(n):
        a, b, c, d = ap[i], ap[i + 1], tp[i], tp[i + 1]
        count = 0
        while a < b or c < d:
            if c >= d or (a < b and ai[a] < ti[c]):
                a += 1
            elif a >= b or ti[c] < ai[a]:
                c += 1
            else:
                a += 1
                c += 1
            count += 1
        wp[i + 1] = count
    lp = np.zeros(n + 1, np.int64)
    for i in range(n):
        lp[i + 1] = lp[i] + wp[i + 1] + (1 if wp[i + 1] > 0 else 0)
        wp[i + 1] += wp[i]
    wi = np.empty(wp[n], np.int64)
    wd = np.empty(wp[n])
    li = np.empty(lp[n], np.int64)
    ld = np.empty(lp[n])
    for i in range(n):
        a, b, c, d = ap[i], ap[i + 1], tp[i], tp[i + 1]
        o = wp[i]
        total = 0.0
        while a < b or c < d:
            if c >= d or (a < b and ai[a] < ti[c]):
                col = ai[a]
                v = 0.5 * av[a]
                a += 1
            elif a >= b or ti[c] < ai[a]:
                col = ti[c]
                v = 0.5 * tv[c]
                c += 1
            else:
                col = ai[a]
                v = 0.5 * (av[a] + tv[c])
                a += 1
                c += 1
            wi[o] = col
            wd[o] = v
            total += v
            o += 1
        q = lp[i]
        placed = o == wp[i]  # no weights: no diagonal entry
        for t in range(wp[i], o):
            if not placed and wi[t] > i:
                li[q] = i
                ld[q] = total
                q += 1
                placed = True
            li[q] = wi[t]
            ld[q] = -wd[t]
            q += 1
        if not placed:
            li[q] = i
            ld[q] = total
    return wp, wi, wd, lp, li, ld
