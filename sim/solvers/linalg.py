"""Small dense LU factorisation for the fixed-step solver (numba, no LAPACK call overhead).

A 10 x 10 system is solved in well under a microsecond this way; np.linalg.solve's
per-call overhead would dominate the real-time budget.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def lu_factor(a: np.ndarray, piv: np.ndarray) -> None:
    """In-place LU with partial pivoting (rows swapped as LAPACK getrf does)."""
    n = a.shape[0]
    for k in range(n):
        m = k
        amax = abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > amax:
                amax = abs(a[i, k])
                m = i
        piv[k] = m
        if m != k:
            for j in range(n):
                tmp = a[k, j]
                a[k, j] = a[m, j]
                a[m, j] = tmp
        inv = 1.0 / a[k, k]
        for i in range(k + 1, n):
            a[i, k] *= inv
            f = a[i, k]
            if f != 0.0:
                for j in range(k + 1, n):
                    a[i, j] -= f * a[k, j]


@njit(cache=True)
def lu_solve(lu: np.ndarray, piv: np.ndarray, b: np.ndarray) -> None:
    """Solve in place: b <- A^-1 b with the factors from :func:`lu_factor`."""
    n = lu.shape[0]
    for k in range(n):
        m = piv[k]
        if m != k:
            tmp = b[k]
            b[k] = b[m]
            b[m] = tmp
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= lu[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= lu[i, j] * b[j]
        b[i] = s / lu[i, i]


@njit(cache=True)
def lu_inverse(lu: np.ndarray, piv: np.ndarray, inv: np.ndarray) -> None:
    """inv <- A^-1 from the factors (once per refactorisation): each later solve is then
    one matrix-vector product, cheaper than two triangular solves with pivoting."""
    n = lu.shape[0]
    e = np.empty(n)
    for j in range(n):
        for i in range(n):
            e[i] = 0.0
        e[j] = 1.0
        lu_solve(lu, piv, e)
        for i in range(n):
            inv[i, j] = e[i]


@njit(cache=True, inline="always")
def mat_vec(a: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out <- a x (out must not alias x)."""
    n = a.shape[0]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += a[i, j] * x[j]
        out[i] = s
