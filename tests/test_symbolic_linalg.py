"""The SX Cholesky, triangular solves and packed factors against numpy, and through the torch lowering."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox.symbolic.linalg import cholesky_lower, cholesky_solve, from_tril_entries, solve_lower, solve_upper, \
    tril_entries
from toolbox.symbolic.lowering import lower


def _spd(rng, n, condition):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Q * np.logspace(0, -np.log10(condition), n)) @ Q.T


@pytest.mark.parametrize("n,condition", [(1, 1.0), (3, 1e3), (5, 1e8)])
def test_cholesky_and_solves_equal_numpy(n, condition):
    rng = np.random.default_rng(n)
    A, B = _spd(rng, n, condition), rng.normal(size=(n, 2))
    a, b = ca.SX.sym("A", n, n), ca.SX.sym("B", n, 2)
    L = cholesky_lower(a)
    f = ca.Function("f", [a, b], [L, cholesky_solve(L, b), solve_lower(L, b), solve_upper(L.T, b)])
    L_ref = np.linalg.cholesky(A)
    outs = [np.array(v) for v in f(A, B)]
    np.testing.assert_allclose(outs[0], L_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(A @ outs[1], B, rtol=0, atol=1e-9)
    np.testing.assert_allclose(L_ref @ outs[2], B, rtol=0, atol=1e-9)
    np.testing.assert_allclose(L_ref.T @ outs[3], B, rtol=0, atol=1e-9)
    twin = lower(f, matrix_outputs=True)
    A_in = torch.tensor(A).reshape(1) if n == 1 else torch.tensor(A)  # a 1 × 1 input is a (1,) tensor
    torch_L = twin(A_in, torch.tensor(B))[0].numpy().reshape(n, n)
    np.testing.assert_allclose(torch_L, outs[0], rtol=0, atol=1e-13)


def test_packed_factor_round_trip_and_indefinite_gives_nan():
    v = ca.SX.sym("v", 6)
    f = ca.Function("f", [v], [tril_entries(from_tril_entries(v, 3))])
    x = np.arange(1.0, 7.0)
    np.testing.assert_array_equal(np.array(f(x)).ravel(), x)
    a = ca.SX.sym("A", 2, 2)
    chol = ca.Function("c", [a], [cholesky_lower(a)])
    assert np.isnan(np.array(chol(np.array([[1.0, 2.0], [2.0, 1.0]])))).any()
    with pytest.raises(ValueError, match="n \\(n \\+ 1\\) / 2"):
        from_tril_entries(ca.SX.sym("w", 5), 3)
