"""Small dense linear algebra in elementary SX operations: Cholesky, triangular solves, packed factors.

Every function here unrolls to scalar SX operations (``+ − × ÷ √``) for a fixed, small dimension, so the
results lower to torch with :func:`toolbox.symbolic.lowering.lower` like any other expression. There is
no pivoting: the matrices are symmetric positive definite (covariances) or triangular with a nonzero
diagonal.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = [
    "as_sx",
    "cholesky_lower",
    "solve_lower",
    "solve_upper",
    "cholesky_solve",
    "tril_entries",
    "from_tril_entries",
    "tril_size",
    "symmetrize",
]


def as_sx(matrix) -> ca.SX:
    """A matrix as SX: itself if it is one, else a constant (its entries as float64)."""
    return matrix if isinstance(matrix, ca.SX) else ca.SX(ca.DM(np.asarray(matrix, dtype=np.float64)))


def tril_size(n: int) -> int:
    """n (n + 1) / 2, the number of entries on and below the diagonal of an n × n matrix."""
    return n * (n + 1) // 2


def cholesky_lower(A: ca.SX) -> ca.SX:
    """The lower-triangular L with L Lᵀ = A (Cholesky–Banachiewicz, row by row); reads A's lower triangle.

    An indefinite A gives √ of a negative number, i.e. NaN, which is never hidden.
    """
    n = A.shape[0]
    if A.shape[1] != n:
        raise ValueError(f"A must be square, got shape {A.shape}")
    L = [[ca.SX(0.0) for _ in range(n)] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0.0))
            # L_jj = √(A_jj − Σ_k L_jk²);  L_ij = (A_ij − Σ_k L_ik L_jk) / L_jj
            L[i][j] = ca.sqrt(s) if i == j else s / L[j][j]
    return ca.vertcat(*[ca.horzcat(*row) for row in L])


def solve_lower(L: ca.SX, B: ca.SX) -> ca.SX:
    """X with L X = B, L lower triangular (forward substitution, column by column of B)."""
    n = L.shape[0]
    columns = []
    for c in range(B.shape[1]):
        x: list[ca.SX] = []
        for i in range(n):
            x.append((B[i, c] - sum((L[i, k] * x[k] for k in range(i)), ca.SX(0.0))) / L[i, i])
        columns.append(ca.vertcat(*x))
    return ca.horzcat(*columns)


def solve_upper(U: ca.SX, B: ca.SX) -> ca.SX:
    """X with U X = B, U upper triangular (back substitution, column by column of B)."""
    n = U.shape[0]
    columns = []
    for c in range(B.shape[1]):
        x: list[ca.SX] = [ca.SX(0.0)] * n
        for i in reversed(range(n)):
            x[i] = (B[i, c] - sum((U[i, k] * x[k] for k in range(i + 1, n)), ca.SX(0.0))) / U[i, i]
        columns.append(ca.vertcat(*x))
    return ca.horzcat(*columns)


def cholesky_solve(L: ca.SX, B: ca.SX) -> ca.SX:
    """X with (L Lᵀ) X = B: two triangular solves."""
    return solve_upper(L.T, solve_lower(L, B))


def tril_entries(L: ca.SX) -> ca.SX:
    """The entries of L on and below the diagonal, row by row: (L₀₀, L₁₀, L₁₁, L₂₀, …) as a column."""
    n = L.shape[0]
    return ca.vertcat(*[L[i, j] for i in range(n) for j in range(i + 1)])


def from_tril_entries(entries: ca.SX, n: int) -> ca.SX:
    """The lower-triangular n × n matrix whose entries, row by row, are ``entries`` (inverse of tril_entries)."""
    if entries.numel() != tril_size(n):
        raise ValueError(f"entries must have n (n + 1) / 2 = {tril_size(n)} elements, got {entries.numel()}")
    rows, k = [], 0
    for i in range(n):
        row = []
        for j in range(n):
            if j <= i:
                row.append(entries[k])
                k += 1
            else:
                row.append(ca.SX(0.0))
        rows.append(ca.horzcat(*row))
    return ca.vertcat(*rows)


def symmetrize(A: ca.SX) -> ca.SX:
    """(A + Aᵀ) / 2."""
    return 0.5 * (A + A.T)
