"""The gameplay filter: the switch filter's check plus a gated imagined game (π^shield vs a greedy opponent in Û)."""

import math

import pytest
import torch

from toolbox import scenarios
from toolbox.filters import (FilterStatus, GameplayFilter, GameplaySettings, MaxMinFallback, SwitchFilter,
                             make_filter)


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def batch(sc):
    """States near the boundary of the one-step check (where the game matters), and some that fail it."""
    z = sc.sample_initial_states(3000, 21).states
    u = sc.task_policy(z)
    worst = SwitchFilter(sc, sc.value, sc.fallback, online=False, early_exit=False)(z, u).value  # the enumerated min
    near = ((worst >= 0) & (worst < 0.3)).nonzero()[:, 0]
    below = (worst < 0).nonzero()[:, 0]
    rows = torch.cat([near[:60], below[:20], (worst >= 0.3).nonzero()[:20, 0]])
    return z[rows], u[rows]


def _switch(sc, shield, level=0.0):
    return SwitchFilter(sc, sc.value, shield, level=level, online=False, early_exit=False)  # value = the min


@pytest.mark.parametrize("settings", [GameplaySettings(horizon=3, gate_band=0.0),
                                      GameplaySettings(horizon=0, gate_band=math.inf)], ids=["band0", "H0"])
def test_reduces_to_the_switch_filter(sc, batch, settings):
    z, u = batch
    shield = make_filter(sc, "switch").fallback
    game = GameplayFilter(sc, sc.value, shield, bound=shield.bound, settings=settings)(z, u)
    switch = _switch(sc, shield)(z, u)
    assert int(switch.intervened.sum()) > 0
    assert torch.equal(game.status, switch.status)
    assert torch.equal(game.actions, switch.actions)
    assert torch.equal(game.value, switch.value)


def test_never_keeps_where_the_switch_filter_falls_back(sc, batch):
    z, u = batch
    gameplay = make_filter(sc, "gameplay", settings=GameplaySettings(horizon=2, gate_band=math.inf))
    game = gameplay(z, u)
    switch = _switch(sc, gameplay.fallback)(z, u)
    assert bool((game.intervened | ~switch.intervened).all())  # switch intervenes ⇒ gameplay intervenes
    assert bool((game.status == FilterStatus.GAME_FAILED).any())  # the game does more than the check here
    failed = game.status == FilterStatus.GAME_FAILED
    assert bool((switch.status[failed] == FilterStatus.TASK).all())
    assert torch.equal(game.actions[game.intervened], gameplay.fallback(z[game.intervened]))


def test_intervenes_where_the_one_step_check_passes_but_the_game_fails(sc):
    """A V that trusts everything (V ≡ 1): the switch filter keeps the task action at 20 m/s with the human
    10 m ahead; two imagined steps later the car has left the safe set, so the gameplay filter falls back."""
    beliefs = [0.5, 0.5] + [1 / 9] * 9
    z = torch.tensor([[50.0, 2.0, 20.0, 0.0, 0.0, 60.0, 2.0] + beliefs], dtype=sc.dtype)
    u = sc.task_policy(z)
    one = lambda s: torch.ones(s.shape[:-1], dtype=s.dtype)  # noqa: E731
    shield = MaxMinFallback(sc, one, sc.inferred_bound(), sc.fallback)
    assert float(sc.margin(z)[0]) > 0
    assert SwitchFilter(sc, one, shield, bound=shield.bound)(z, u).status.tolist() == [FilterStatus.TASK]
    short = GameplayFilter(sc, one, shield, bound=shield.bound, settings=GameplaySettings(horizon=1, gate_band=2.0))
    assert short(z, u).status.tolist() == [FilterStatus.TASK]  # g(s_0) ≥ 0 for every candidate
    out = GameplayFilter(sc, one, shield, bound=shield.bound, settings=GameplaySettings(horizon=3, gate_band=2.0))(z, u)
    assert out.status.tolist() == [FilterStatus.GAME_FAILED]
    assert out.intervened.tolist() == [True]
    torch.testing.assert_close(out.actions, shield(z))
    # outside the gate band (V ≡ 1 ≥ δ + band) the game is not played
    wide = GameplayFilter(sc, one, shield, bound=shield.bound, settings=GameplaySettings(horizon=3, gate_band=0.5))
    assert wide(z, u).status.tolist() == [FilterStatus.TASK]


def test_imagined_game_fails_closed_on_nan(sc, batch):
    z, u = batch
    z, u = z[:20], u[:20]
    nan_later = lambda s: torch.where(s[:, 0] > -1e9, math.nan, 0.0).to(s.dtype)  # noqa: E731
    flt = GameplayFilter(sc, sc.value, sc.fallback, settings=GameplaySettings(horizon=2, gate_band=math.inf))
    flt.value = nan_later  # NaN everywhere: every row is a NaN-value intervention
    out = flt(z, u)
    assert bool((out.status == FilterStatus.NAN_VALUE).all()) and bool(out.intervened.all())


def test_deterministic_and_single_state(sc, batch):
    z, u = batch
    z, u = z[40:90], u[40:90]
    settings = GameplaySettings(horizon=2, gate_band=math.inf)
    a = make_filter(sc, "gameplay", settings=settings)(z, u)
    b = make_filter(sc, "gameplay", settings=settings)(z, u)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.status, b.status)
    flt = make_filter(sc, "gameplay", settings=settings)
    rows = [int((a.status == s).nonzero()[0]) for s in (FilterStatus.TASK, FilterStatus.FALLBACK,
                                                         FilterStatus.GAME_FAILED) if bool((a.status == s).any())]
    for i in rows:
        one = flt(z[i], u[i])
        assert int(one.status) == int(a.status[i])
        assert torch.equal(one.actions, a.actions[i])


def test_settings_and_input_are_validated(sc, batch):
    z, u = batch
    for bad in (dict(horizon=-1), dict(horizon=1.5), dict(gate_band=-0.1), dict(gate_band=math.nan)):
        with pytest.raises(ValueError):
            GameplaySettings(**bad)
    flt = make_filter(sc, "gameplay")
    with pytest.raises(ValueError, match="task_actions"):
        flt(z[:3], u[:2])
    out = flt(z[:0], u[:0])
    assert out.actions.shape == (0, 2) and out.status.shape == (0,)
    assert flt.with_level(0.2).level == 0.2 and flt.with_settings(horizon=5).settings.horizon == 5
    assert "gameplay filter" in flt.describe() and "H=3" in flt.describe()


def test_verify_runs_with_the_gameplay_filter(sc):
    from toolbox.conformal import verify

    flt = make_filter(sc, "gameplay", level=0.1)
    for method in ("directcp", "jist"):
        cert = verify(sc, flt, method=method, n_samples=16, confidence=0.1, seed=3, horizon=10,
                      progress=False).certificate
        assert cert.n_samples == 16 and "gameplay filter" in cert.filter


def test_filters_with_the_exact_fallback_pickle(sc, batch):
    """Spawned rollout workers receive the filter by pickle: the copy decides the same."""
    import pickle

    z, u = batch
    z, u = z[50:70], u[50:70]
    for flt in (make_filter(sc, "switch"), make_filter(sc, "gameplay"), make_filter(sc, "qp", physical=True)):
        copy = pickle.loads(pickle.dumps(flt))
        a, b = flt(z, u), copy(z, u)
        assert torch.equal(a.actions, b.actions) and torch.equal(a.status, b.status)


def test_greedy_opponent_is_the_exact_fallbacks_attaining_candidate(sc, batch):
    """The imagined opponent: the same reply whether it comes from the exact fallback's table or is computed."""
    from toolbox.filters import greedy_opponent

    z = batch[0][:30]
    shield = make_filter(sc, "switch").fallback
    decision = shield.decide(z)
    reply = greedy_opponent(sc, sc.value, shield.bound, z, decision.actions)
    torch.testing.assert_close(reply, decision.opponent_actions)
    # with the network as π^shield the game uses the computed reply; it still never keeps more than switch
    z, u = batch
    gameplay = make_filter(sc, "gameplay", fallback="network", settings=GameplaySettings(horizon=2, gate_band=0.3))
    game, switch = gameplay(z[:40], u[:40]), _switch(sc, sc.fallback)(z[:40], u[:40])
    assert bool((game.intervened | ~switch.intervened).all())


def test_empty_opponent_set_at_z_fails_closed(sc, batch):
    from toolbox.scenarios.base import OpponentBound

    class EmptyOnFirstRow(OpponentBound):
        def __init__(self, inner):
            self.inner = inner

        def candidates(self, states):
            cands, mask = self.inner.candidates(states)
            mask = mask.clone()
            mask[0] = False
            return cands, mask

        def contains(self, states, actions):
            return self.inner.contains(states, actions)

    z, u = batch
    far = batch[0][80:83], batch[1][80:83]  # rows whose one-step worst value is ≥ 0.3: kept without a game
    flt = GameplayFilter(sc, sc.value, sc.fallback, bound=EmptyOnFirstRow(sc.inferred_bound()))
    out = flt(*far)
    assert out.status.tolist() == [FilterStatus.EMPTY_BOUND, FilterStatus.TASK, FilterStatus.TASK]
    torch.testing.assert_close(out.actions[0], sc.fallback(far[0][:1])[0])
