"""Interval bounds through the MLPs (IBP and the CROWN-style linear bounds): sound by dense sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from toolbox.networks import MLP, mlp_interval, network_interval
from toolbox.networks.bounds import mlp_linear_bounds, mlp_lower_bound_cascade


def sample_in(lo: torch.Tensor, hi: torch.Tensor, per_box: int, generator: torch.Generator) -> torch.Tensor:
    u = torch.rand(lo.shape[0], per_box, lo.shape[1], generator=generator, dtype=lo.dtype)
    u[:, 0], u[:, 1] = 0.0, 1.0  # the two extreme corners
    return lo[:, None] + u * (hi - lo)[:, None]


@pytest.mark.parametrize("activation", ["relu", "tanh", "silu"])
def test_ibp_is_sound_on_random_boxes(activation):
    torch.manual_seed(0)
    net = MLP(6, 3, width=32, depth=3, activation=activation).double().requires_grad_(False)
    g = torch.Generator().manual_seed(1)
    centre = torch.randn(200, 6, generator=g, dtype=torch.float64) * 2
    radius = torch.rand(200, 6, generator=g, dtype=torch.float64) * 10.0 ** torch.empty(200, 1).uniform_(-3, 0.5)
    lo, hi = mlp_interval(net, centre - radius, centre + radius)
    values = net(sample_in(centre - radius, centre + radius, 500, g))
    assert (values >= lo[:, None] - 1e-12).all() and (values <= hi[:, None] + 1e-12).all()
    assert torch.isfinite(lo).all() and (hi - lo >= 0).all()


def test_crown_is_sound_never_looser_than_ibp_and_often_tighter():
    torch.manual_seed(0)
    net = MLP(6, 1, width=64, depth=3).double().requires_grad_(False)
    g = torch.Generator().manual_seed(2)
    centre = torch.randn(300, 6, generator=g, dtype=torch.float64)
    radius = 10.0 ** torch.empty(300, 1, dtype=torch.float64).uniform_(-3, 0) * torch.ones(300, 6, dtype=torch.float64)
    lo, hi = centre - radius, centre + radius
    c_lo, c_hi = mlp_linear_bounds(net, lo, hi)
    i_lo, i_hi = mlp_interval(net, lo, hi)
    values = net(sample_in(lo, hi, 500, g))
    assert (values >= c_lo[:, None] - 1e-12).all() and (values <= c_hi[:, None] + 1e-12).all()
    assert (c_lo >= i_lo).all() and (c_hi <= i_hi).all()
    assert float((c_hi - c_lo).sum()) < 0.8 * float((i_hi - i_lo).sum())
    only_lower = mlp_linear_bounds(net, lo, hi, lower_only=True)
    assert torch.equal(only_lower[0], c_lo) and torch.equal(only_lower[1], i_hi)
    threshold = float(i_lo.median())
    cascade_lo, cascade_hi = mlp_lower_bound_cascade(net, lo, hi, threshold)
    refined = i_lo[:, 0] < threshold
    torch.testing.assert_close(cascade_lo[refined], c_lo[refined], rtol=0, atol=1e-12)
    assert torch.equal(cascade_lo[~refined], i_lo[~refined]) and torch.equal(cascade_hi, i_hi)


def test_bounds_shrink_to_the_point_value():
    torch.manual_seed(0)
    net = MLP(5, 1, width=32, depth=2).double().requires_grad_(False)
    x = torch.randn(50, 5, dtype=torch.float64)
    for bound in (mlp_interval, mlp_linear_bounds):
        lo, hi = bound(net, x - 1e-9, x + 1e-9)
        torch.testing.assert_close(lo, net(x), rtol=0, atol=1e-7)
        torch.testing.assert_close(hi, net(x), rtol=0, atol=1e-7)


def test_bad_layers_and_boxes_are_rejected():
    net = MLP(2, 1, width=4, depth=1, activation="tanh").double()
    with pytest.raises(TypeError, match="Linear and ReLU"):
        mlp_linear_bounds(net, torch.zeros(1, 2, dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="lo > hi"):
        mlp_interval(net, torch.ones(1, 2, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(TypeError, match="no interval rule"):
        mlp_interval(nn.Sequential(nn.Softplus()), torch.zeros(1, 2), torch.ones(1, 2))


@pytest.mark.parametrize("method", ["ibp", "crown"])
def test_the_shipped_value_network_is_bounded_soundly_over_state_boxes(method):
    from toolbox import scenarios

    sc = scenarios.get("vehicle_pedestrian")
    V = sc.value
    rng = np.random.default_rng(0)
    states = sc.sample_initial_states(200, rng).states
    radius = torch.from_numpy(10.0 ** rng.uniform(-3, -0.5, size=(200, 1))).float() * torch.tensor(
        [1.0, 0.5, 0.5, 0.05, 0.02, 0.5, 0.5] + [0.01] * 11)
    lo, hi = states - radius, states + radius
    lo[:, 7:], hi[:, 7:] = lo[:, 7:].clamp(min=1e-6), hi[:, 7:].clamp(max=1.0)
    v_lo, v_hi = network_interval(V, lo, hi, method=method)
    g = torch.Generator().manual_seed(0)
    values = V(sample_in(lo, hi, 400, g))
    slack = 1e-4 * (1 + values.abs())  # float32 rounding
    assert (values >= v_lo[:, None] - slack).all() and (values <= v_hi[:, None] + slack).all()
