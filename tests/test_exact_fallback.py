"""The exact fallback π^shield = argmax over E(z) ∪ {π_net(z)} of min over the bound of V(F(z, u_e, u_o)),
held to a brute-force max–min written with explicit loops over the candidates and ``scenario.step``."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.filters import (FallbackChoice, FilterStatus, MaxMinFallback, SwitchFilter, make_fallback,
                             make_filter)
from toolbox.scenarios.base import OpponentBound


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def states(sc):
    return sc.sample_initial_states(4, 11).states


def brute_force(sc, value, bound, network, states):
    """(best action, best worst-case value, second-best value) per state, by explicit loops."""
    results = []
    for b in range(states.shape[0]):
        z = states[b:b + 1]
        cands, mask = bound.candidates(z)
        opponents = [cands[0, k] for k in range(mask.shape[1]) if bool(mask[0, k])]
        egos = [u for u in sc.ego_action_candidates(z)[0]] + [network(z)[0]]
        scores = []
        for u_e in egos:
            worst = math.inf
            for u_o in opponents:
                v = float(value(sc.step(z, u_e[None], u_o[None]))[0])
                worst = math.nan if math.isnan(v) else min(worst, v)
                if math.isnan(worst):
                    break
            scores.append(worst)
        order = sorted((s for s in scores if not math.isnan(s)), reverse=True)
        best = next(i for i, s in enumerate(scores) if s == order[0])
        results.append((egos[best], order[0], order[1] if len(order) > 1 else -math.inf))
    return results


@pytest.mark.parametrize("physical", [False, True], ids=["belief", "physical"])
def test_matches_brute_force_maxmin(sc, states, physical):
    value = sc.physical_value if physical else sc.value
    network = sc.physical_fallback if physical else sc.fallback
    bound = sc.full_bound() if physical else sc.inferred_bound()
    shield = MaxMinFallback(sc, value, bound, network)
    decision = shield.decide(states)
    for b, (action, best, second) in enumerate(brute_force(sc, value, bound, network, states)):
        assert float(decision.value[b]) == pytest.approx(best, abs=2e-5)
        if best - second > 1e-4:  # a clear winner: the same action
            torch.testing.assert_close(decision.actions[b], action, atol=1e-6, rtol=0)
    assert bool((decision.value >= decision.network_value).all())  # never worse than the network


def test_network_action_is_a_candidate_and_can_win(sc, states):
    """V rewards the ego speed the network's acceleration reaches; no grid candidate reaches it."""
    z = states[:1]
    target_action = torch.tensor([[1.3, 0.7]], dtype=sc.dtype)  # not on the 3×3 grid, not brake or coast
    network = lambda s: target_action.expand(s.shape[0], 2)  # noqa: E731
    speed = float(sc.step(z, target_action, torch.zeros(1, 2, dtype=sc.dtype))[0, 2])
    value = lambda s: -(s[:, 2] - speed) ** 2  # noqa: E731
    decision = MaxMinFallback(sc, value, sc.inferred_bound(), network).decide(z)
    assert decision.status.tolist() == [FallbackChoice.NETWORK]
    assert int(decision.index[0]) == sc.ego_action_candidates(z).shape[1]
    torch.testing.assert_close(decision.actions, target_action)
    # and with a network action far from that speed, a grid candidate wins
    far = lambda s: torch.tensor([[-6.0, 0.0]], dtype=sc.dtype).expand(s.shape[0], 2)  # noqa: E731
    value_high = lambda s: -(s[:, 2] - 25.0) ** 2  # noqa: E731
    assert MaxMinFallback(sc, value_high, sc.inferred_bound(), far).decide(z).status.tolist() == [FallbackChoice.GRID]


def test_nan_candidate_is_never_chosen(sc, states):
    """V is NaN wherever the successor speed exceeds the speed of braking: only braking candidates remain."""
    z = states[:2]
    for b in range(2):
        zb = z[b:b + 1]
        assert float(zb[0, 2]) > 1.0  # braking and coasting reach different speeds
        brake = sc.step(zb, torch.tensor([[-6.0, 0.0]], dtype=sc.dtype), torch.zeros(1, 2, dtype=sc.dtype))[0, 2]
        limit = float(brake) + 1e-3
        value = lambda s: torch.where(s[:, 2] > limit, math.nan, sc.value(s))  # noqa: E731
        decision = MaxMinFallback(sc, value, sc.inferred_bound(), sc.fallback).decide(zb)
        assert not bool(torch.isnan(decision.value).any())
        assert float(decision.actions[0, 0]) == -6.0  # a braking candidate
    all_nan = lambda s: torch.full(s.shape[:1], math.nan, dtype=s.dtype)  # noqa: E731
    decision = MaxMinFallback(sc, all_nan, sc.inferred_bound(), sc.fallback).decide(z)
    assert decision.status.tolist() == [FallbackChoice.ALL_NAN] * 2
    assert bool(torch.isnan(decision.value).all())
    torch.testing.assert_close(decision.actions, sc.fallback(z))


class _EmptyOnFirstRow(OpponentBound):
    def __init__(self, bound):
        self.inner = bound

    def candidates(self, states):
        cands, mask = self.inner.candidates(states)
        mask = mask.clone()
        mask[0] = False
        return cands, mask

    def contains(self, states, actions):
        return self.inner.contains(states, actions)


def test_empty_opponent_set_fails_closed_to_the_network(sc, states):
    decision = MaxMinFallback(sc, sc.value, _EmptyOnFirstRow(sc.inferred_bound()), sc.fallback).decide(states[:3])
    assert decision.status[0] == FallbackChoice.EMPTY_BOUND and math.isnan(decision.value[0])
    assert bool(torch.isnan(decision.opponent_actions[0]).all())
    torch.testing.assert_close(decision.actions[0], sc.fallback(states[:1])[0])
    assert not bool(torch.isnan(decision.value[1:]).any())


def test_empty_batch_and_bad_input(sc, states):
    shield = make_fallback(sc)
    decision = shield.decide(states[:0])
    assert decision.actions.shape == (0, 2) and decision.value.shape == (0,) and decision.status.shape == (0,)
    with pytest.raises(ValueError, match="states"):
        shield(torch.zeros(3, 5, dtype=sc.dtype))
    with pytest.raises(ValueError, match="fallback"):
        make_filter(sc, "switch", fallback="grid")


def test_single_state_equals_batch_row(sc):
    z = sc.sample_initial_states(64, 5).states
    shield = make_fallback(sc)
    batch = shield(z)
    for i in (0, 17, 63):
        assert torch.equal(shield(z[i]), batch[i])
        assert torch.equal(shield(z[i:i + 1])[0], batch[i])


def test_switch_filter_single_state_path_applies_the_same_fallback_action(sc):
    """The switch filter's one-row call (CasADi fast path for the check) applies the batched path's action."""
    z = sc.sample_initial_states(400, 3).states
    u = sc.task_policy(z)
    flt = make_filter(sc, "switch")
    assert isinstance(flt.fallback, MaxMinFallback)
    out = flt(z, u)
    rows = (out.status == FilterStatus.FALLBACK).nonzero()[:3, 0].tolist()
    assert rows
    for i in rows:
        one = flt(z[i], u[i])
        assert int(one.status) == FilterStatus.FALLBACK
        assert torch.equal(one.actions, out.actions[i])


def test_make_filter_default_is_exact_and_network_stays_available(sc):
    assert isinstance(make_filter(sc, "switch").fallback, MaxMinFallback)
    assert isinstance(make_filter(sc, "qp", physical=True).fallback, MaxMinFallback)
    assert make_filter(sc, "switch", fallback="network").fallback is sc.fallback
    flt = make_filter(sc, "switch", online=False)  # options reach the constructor
    assert isinstance(flt, SwitchFilter) and flt.online is False
    assert "exact max–min" in make_filter(sc, "switch").describe()


def test_filters_layer_does_not_import_synthesis():
    code = ("import sys, toolbox.filters; "
            "bad = [m for m in sys.modules if m.startswith(('toolbox.synthesis', 'toolbox.study'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_deterministic(sc, states):
    a = make_fallback(sc).decide(states)
    b = make_fallback(sc).decide(states)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.index, b.index)
    np.testing.assert_array_equal(a.value.numpy(), b.value.numpy())


@pytest.mark.parametrize("argv", [["simulate"], ["evaluate"], ["study", "--out", "x"],
                                  ["verify", "--method", "jist", "--level", "0", "--n-samples", "5", "--confidence", "0.1",
                                   "--seed", "0"]])
def test_cli_takes_fallback_and_gameplay(argv):
    from toolbox.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(argv).fallback == "exact"
    args = parser.parse_args(argv + ["--fallback", "network", "--filter", "gameplay"])
    assert args.fallback == "network" and args.filter == "gameplay"
    with pytest.raises(SystemExit):
        parser.parse_args(argv + ["--fallback", "grid"])
