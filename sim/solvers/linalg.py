"""Small dense linear algebra for the fixed-step solver (numba, no LAPACK call overhead).

The solver needs W^-1 once per refactorisation and two products with it every step, so
W's inverse is kept rather than its LU factors (a matrix-vector product is cheaper than
two triangular solves with pivoting). The inverse is kept transposed: the product then
runs down its contiguous rows, ten independent sums the compiler vectorises, in the same
order of summation (so the same rounding) as the row-by-row product. Sizes are the
circuit's state count, fixed at compile time so every loop unrolls.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sim.circuit import N_STATE as N


@njit(cache=True)
def invert(a: np.ndarray, inv: np.ndarray) -> None:
    """inv <- a^-1 by Gauss-Jordan elimination with partial pivoting; ``a`` is destroyed.

    One pass over [a | I] (n^3 multiply-adds), 2.5x cheaper here than an LU followed by n
    solves for the columns of the inverse. Invert a's transpose to get the inverse
    transposed, as :func:`mat_vec_t` takes it."""
    for i in range(N):
        for j in range(N):
            inv[i, j] = 0.0
        inv[i, i] = 1.0
    for k in range(N):
        m = k
        amax = abs(a[k, k])
        for i in range(k + 1, N):
            if abs(a[i, k]) > amax:
                amax = abs(a[i, k])
                m = i
        if m != k:
            for j in range(N):
                tmp = a[k, j]
                a[k, j] = a[m, j]
                a[m, j] = tmp
                tmp = inv[k, j]
                inv[k, j] = inv[m, j]
                inv[m, j] = tmp
        d = 1.0 / a[k, k]
        for j in range(N):
            a[k, j] *= d
            inv[k, j] *= d
        for i in range(N):
            if i != k:
                f = a[i, k]
                if f != 0.0:
                    for j in range(N):
                        a[i, j] -= f * a[k, j]
                        inv[i, j] -= f * inv[k, j]


@njit(cache=True, inline="always")
def mat_vec_t(a_t: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out <- a x, given a_t = a's transpose (out must not alias x)."""
    for i in range(N):
        out[i] = 0.0
    for j in range(N):
        xj = x[j]
        for i in range(N):
            out[i] += a_t[j, i] * xj
