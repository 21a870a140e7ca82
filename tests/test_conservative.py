"""The conservative options of value iteration (toolbox.synthesis.conservative, issue 21 §3).

Each option is off by default and the defaults are today's value iteration (the plain network, the squared
error, γ's schedule, the discounted targets); switched on, each does what it says: a bounded head keeps V ≤ g_s
at every state, the asymmetric loss costs over-estimation more, the ensemble is the minimum of its heads, the
time-to-go targets are the undiscounted k-step Bellman operator, and Bellman-inconsistent states enter the data
first.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from toolbox.networks.modules import NetworkSpec, ValueNetwork
from toolbox.synthesis.conservative import (ConservativeValue, bellman_inconsistent, build_value, horizon_targets,
                                            needs_conservative_network, value_loss)
from toolbox.synthesis.value_iteration import (ValueIterationSettings, _iteration_data, _new_learner, bellman_targets,
                                               shaped_margin)

ROOT = Path(__file__).resolve().parent.parent


def _games():
    if "oracle_games" in sys.modules:
        return sys.modules["oracle_games"]
    spec = importlib.util.spec_from_file_location("oracle_games", ROOT / "examples" / "oracle_games.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["oracle_games"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def pursuit():
    games = _games()
    game = games.pursuit_game()
    return game, game.scenario(torch.float32)


def _states(scenario, n=256, seed=0):
    rng = np.random.default_rng(seed)
    return torch.cat([scenario.sample_initial_states(n, rng).states, scenario.draw_training_states(n, rng)])


def _network(scenario, settings, seed=0):
    torch.manual_seed(seed)
    return _new_learner(scenario, scenario, settings).value


# ---- defaults are today's behaviour -------------------------------------------------------------------------------
def test_defaults_are_off_in_every_preset_but_conservative():
    """Every option is off by default and in every preset but ``conservative``, whose two values (BeliefSF's and
    the physical baseline's) have exactly the asymmetric loss and counterexample replay on and keep a plain MLP
    (interval bounds, export, early exit)."""
    from toolbox.synthesis.pipeline import PRESETS

    assert not ValueIterationSettings().conservative
    for preset in PRESETS.values():
        if preset.name == "conservative":
            continue
        for settings in (preset.value, preset.physical_value):
            assert not settings.conservative and not needs_conservative_network(settings), preset.name
    conservative = PRESETS["conservative"]
    for stage in ("value", "physical_value"):
        value = getattr(conservative, stage)
        assert value.loss == "asymmetric" and value.counterexample_replay > 0, stage
        assert not needs_conservative_network(value), stage
        assert dataclasses.replace(value, loss="mse", over_weight=1.0, asymmetric_band=None,
                                   counterexample_replay=0) == getattr(PRESETS["full"], stage), stage
    for stage in ("fallback", "physical_fallback", "adversary", "inference_score"):
        assert getattr(conservative, stage) == getattr(PRESETS["full"], stage), stage


def test_default_network_is_the_plain_value_network(pursuit):
    _, sc = pursuit
    value = _network(sc, ValueIterationSettings(width=16, depth=2))
    assert type(value) is ValueNetwork


def test_default_gamma_schedule_unchanged():
    base = ValueIterationSettings(max_iterations=80, gamma_mid_iteration=40, gamma_end_iteration=80)
    for k in (0, 1, 39, 40, 41, 79, 80, 200):
        if k < 40:
            expect = 0.8 + (0.99 - 0.8) * k / 40
        else:
            expect = 0.99 + (0.995 - 0.99) * min(1.0, (k - 40) / 40)
        assert base.gamma(k) == expect


def test_mse_loss_is_torch_mse_bit_for_bit():
    gen = torch.Generator().manual_seed(0)
    v, y = torch.randn(512, generator=gen), torch.randn(512, generator=gen)
    assert torch.equal(value_loss(v, y, ValueIterationSettings()), torch.nn.functional.mse_loss(v, y))


def test_one_free_head_equals_the_plain_network(pursuit):
    """A ConservativeValue with one free head is the plain network (same weights, same values)."""
    _, sc = pursuit
    settings = ValueIterationSettings(width=16, depth=2)
    plain = _network(sc, settings)
    wrapped = ConservativeValue(plain.spec, plain.feature_map, lambda s: sc.margin(s, check=False))
    wrapped.load_state_dict(plain.state_dict())
    z = _states(sc)
    assert torch.equal(wrapped(z), plain(z))


@pytest.mark.parametrize("field, value", [("value_head", "max"), ("value_heads", 0), ("horizon_heads", -1),
                                          ("loss", "huber"), ("over_weight", 0.5), ("asymmetric_band", 0.0),
                                          ("counterexample_replay", -1), ("undiscounted_from_iteration", -2)])
def test_bad_options_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        ValueIterationSettings(**{field: value})


def test_horizon_heads_and_ensemble_do_not_combine():
    with pytest.raises(ValueError, match="horizon_heads"):
        ValueIterationSettings(horizon_heads=10, value_heads=3)


# ---- (a) V ≤ g_s by construction ---------------------------------------------------------------------------------
@pytest.mark.parametrize("head", ["min_margin", "softplus_margin"])
def test_bounded_head_keeps_v_below_shaped_margin(pursuit, head):
    _, sc = pursuit
    value = _network(sc, ValueIterationSettings(width=16, depth=2, value_head=head, value_heads=3))
    assert isinstance(value, ConservativeValue)
    with torch.no_grad():  # push the raw outputs far above g_s
        value.body.output_layer.bias.fill_(5.0)
    z = _states(sc, 2000, seed=3)
    g_s = shaped_margin(sc.margin(z, check=False))
    assert bool((value(z) <= g_s).all()) and bool((value.all_heads(z) <= g_s[:, None]).all())
    free = _network(sc, ValueIterationSettings(width=16, depth=2, value_heads=3))
    with torch.no_grad():
        free.body.output_layer.bias.fill_(5.0)
    assert bool((free(z) > g_s).any())  # the free head does not


def test_min_head_fits_its_raw_output_where_it_is_above_g_s(pursuit):
    """min(raw, g_s) has no gradient where raw > g_s; the loss reads raw, so a raw output above g_s comes down."""
    _, sc = pursuit
    settings = ValueIterationSettings(width=16, depth=2, value_head="min_margin")
    value = _network(sc, settings)
    with torch.no_grad():
        value.body.output_layer.bias.fill_(5.0)
    z = _states(sc, 64)
    y = shaped_margin(sc.margin(z, check=False)) - 0.5
    loss = value_loss(value.fitted_heads(z), y, settings)
    loss.backward()
    assert float(value.body.output_layer.bias.grad.abs().sum()) > 0
    value.zero_grad()
    value_loss(value.all_heads(z), y, settings).backward()  # the clamped value alone gives no gradient
    assert float(value.body.output_layer.bias.grad.abs().sum()) == 0


# ---- (d) the ensemble ------------------------------------------------------------------------------------------
def test_ensemble_is_the_minimum_of_its_heads(pursuit):
    _, sc = pursuit
    value = _network(sc, ValueIterationSettings(width=16, depth=2, value_heads=4))
    z = _states(sc, 100)
    with torch.no_grad():
        heads = value.all_heads(z)
    assert heads.shape == (200, 4) and value(z).shape == (200,)
    assert torch.equal(value(z), heads.amin(dim=1))
    assert float((heads.amax(dim=1) - heads.amin(dim=1)).min()) > 0  # the heads differ (separate output rows)


# ---- (c) the asymmetric loss ---------------------------------------------------------------------------------
def test_asymmetric_loss_costs_over_estimation_more():
    s = ValueIterationSettings(loss="asymmetric", over_weight=10.0, asymmetric_band=0.25)
    y = torch.zeros(4)
    over, under = value_loss(y + 0.1, y, s), value_loss(y - 0.1, y, s)
    assert torch.isclose(over, 10.0 * under)
    far = torch.full((4,), 0.8)  # outside the band: symmetric
    assert torch.isclose(value_loss(far + 0.1, far, s), value_loss(far - 0.1, far, s))
    # with one weight it is the squared error
    one = dataclasses.replace(s, over_weight=1.0)
    v = torch.randn(64, generator=torch.Generator().manual_seed(1))
    assert torch.isclose(value_loss(v, y.new_zeros(64), one), torch.nn.functional.mse_loss(v, y.new_zeros(64)))


def test_loss_over_heads_broadcasts_the_target():
    s = ValueIterationSettings(loss="asymmetric", over_weight=3.0)
    pred = torch.tensor([[0.2, -0.1], [0.0, 0.3]])
    y = torch.tensor([0.0, 0.1])
    expect = (3 * 0.2 ** 2 + 0.1 ** 2 + 0.1 ** 2 + 3 * 0.2 ** 2) / 4
    assert abs(float(value_loss(pred, y, s)) - expect) < 1e-7


# ---- (b) γ = 1 and the time-to-go value ------------------------------------------------------------------------
def test_gamma_one_from_the_stated_iteration():
    base = ValueIterationSettings(max_iterations=80, gamma_mid_iteration=40, gamma_end_iteration=80)
    one = dataclasses.replace(base, undiscounted_from_iteration=30)
    assert [one.gamma(k) for k in range(30)] == [base.gamma(k) for k in range(30)]
    assert all(one.gamma(k) == 1.0 for k in (30, 31, 79, 500))


def test_horizon_targets_are_the_undiscounted_k_step_operator(pursuit):
    """Head 1's target is min{g_s, max min g_s(F)} (bellman_targets of V = g_s at γ = 1); head k's is
    bellman_targets of head k − 1 at γ = 1; every target is ≤ g_s."""
    _, sc = pursuit
    settings = ValueIterationSettings(width=16, depth=2, horizon_heads=4, value_head="min_margin")
    value = _network(sc, settings)
    z = _states(sc, 64)
    bound = sc.inferred_bound()
    y = horizon_targets(sc, value, bound, z, 4096, 1.0)
    assert y.shape == (128, 4)
    g_s = shaped_margin(sc.margin(z, check=False))
    y1, _ = bellman_targets(sc, lambda s: shaped_margin(sc.margin(s, check=False)), bound, z, 1.0, 4096)
    assert torch.allclose(y[:, 0], y1)
    for k in (1, 2, 3):
        yk, _ = bellman_targets(sc, lambda s, k=k: value.all_heads(s)[:, k - 1].to(s.dtype), bound, z, 1.0, 4096)
        assert torch.allclose(y[:, k], yk)
    assert bool((y <= g_s[:, None]).all())
    assert torch.equal(value(z), value.all_heads(z)[:, -1])  # V is the T-step head


# ---- (e) counterexample replay ---------------------------------------------------------------------------------
def test_bellman_inconsistent_flags_optimistic_states_only():
    v = torch.tensor([0.5, 0.5, -0.2, 0.0])
    y = torch.tensor([-0.1, 0.3, -0.5, -1e-3])
    assert bellman_inconsistent(v, y).tolist() == [True, False, False, True]
    assert bellman_inconsistent(v, torch.stack([y, y], 1)).tolist() == [True, False, False, True]


def test_counterexamples_enter_the_next_iteration_first(pursuit):
    _, sc = pursuit
    settings = ValueIterationSettings(width=16, depth=2, fresh_states=64, broad_states=64, replay_states=64,
                                      rollouts=4, rollout_horizon=5, counterexample_replay=32)
    learner = _new_learner(sc, sc, settings)
    with torch.no_grad():  # an optimistic V: +1 everywhere, so every state with a negative target is flagged
        learner.target.body.output_layer.bias.add_(1.0)
    bound = sc.inferred_bound()
    states, y = _iteration_data(learner, sc, sc, bound, None, settings, 0.9)
    bank = learner.counterexamples
    assert bank is not None and bank.shape[0] == int(bellman_inconsistent(learner.target(states), y).sum()) > 0
    states2, _ = _iteration_data(learner, sc, sc, bound, None, settings, 0.9)
    roll = states2.shape[0] - (64 + 64 + 64 + min(32, bank.shape[0]))
    first = states2[roll:roll + min(32, bank.shape[0])]
    assert all(bool((bank == row).all(dim=1).any()) for row in first)
    off = _new_learner(sc, sc, dataclasses.replace(settings, counterexample_replay=0))
    _iteration_data(off, sc, sc, bound, None, dataclasses.replace(settings, counterexample_replay=0), 0.9)
    assert off.counterexamples is None


def test_train_value_runs_and_resumes_with_every_option(pursuit, tmp_path):
    """train_value end to end with a bounded time-to-go value, the asymmetric loss and counterexample replay:
    the checkpoint keeps the counterexample buffer, a rerun resumes from it, and V ≤ g_s holds."""
    from toolbox.synthesis.value_iteration import train_value

    _, sc = pursuit
    settings = ValueIterationSettings(width=16, depth=2, fresh_states=32, broad_states=32, replay_states=32,
                                      rollouts=2, rollout_horizon=3, fit_steps=2, batch_size=64, warmup_steps=2,
                                      evaluate_every=1, evaluation_trials=4, max_iterations=2, gamma_mid_iteration=1,
                                      gamma_end_iteration=2, value_head="softplus_margin", horizon_heads=3,
                                      loss="asymmetric", over_weight=5.0, counterexample_replay=16)
    ckpt = tmp_path / "v.pt"
    result = train_value(sc, settings, checkpoint=ckpt, progress=False, log=lambda s: None)
    assert isinstance(result.value, ConservativeValue) and result.iterations == 2
    assert "counterexamples" in torch.load(ckpt, weights_only=True)
    z = _states(sc, 128)
    assert bool((result.value(z) <= shaped_margin(sc.margin(z, check=False))).all())
    lines: list[str] = []
    more = train_value(sc, dataclasses.replace(settings, max_iterations=3), checkpoint=ckpt, progress=False,
                       log=lines.append)
    assert more.iterations == 3 and lines[0].startswith("resumed")


def test_build_value_head_count():
    spec = NetworkSpec(kind="value", features="belief_features", input_dim=3, output_dim=1, width=8, depth=1)
    feats = lambda z: z  # noqa: E731
    margin = lambda z: z[..., 0]  # noqa: E731
    assert build_value(spec, feats, margin, ValueIterationSettings(value_heads=5)).spec.output_dim == 5
    net = build_value(spec, feats, margin, ValueIterationSettings(horizon_heads=7))
    assert net.spec.output_dim == 7 and net.combine == "last"
    with pytest.raises(NotImplementedError):
        net.head(torch.zeros(2, 3))


# ---- regression on the oracle game: the chosen combination meets issue 21's targets ------------------------------
# optimistic ≤ 0.5 % on P_0 and ≤ 3 % on the boundary band, pessimistic ≤ 5 % on P_0 (as tests/test_oracle.py)
OPTIMISTIC_P0, OPTIMISTIC_BAND, PESSIMISTIC_P0 = 0.005, 0.03, 0.05

# chosen on the selection stream of examples/conservative_ablation.py (docs/concepts/oracle.md, "Ablation"): the
# asymmetric loss, counterexample replay and the time-to-go value (T heads, a target copy often enough for T)
CHOSEN = {"loss": "asymmetric", "over_weight": 10.0, "asymmetric_band": 0.25, "counterexample_replay": 256}
TIME_TO_GO = {"pursuit": {"horizon_heads": 10, "target_sync_steps": 100},
              "corridor": {"horizon_heads": 20, "target_sync_steps": 50}}
ITERATIONS = 80


def _ablation():
    _games()
    if "conservative_ablation" in sys.modules:
        return sys.modules["conservative_ablation"]
    spec = importlib.util.spec_from_file_location("conservative_ablation", ROOT / "examples" / "conservative_ablation.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["conservative_ablation"] = module
    spec.loader.exec_module(module)
    return module


def _meets(p0, band) -> bool:
    return (p0.optimistic_rate <= OPTIMISTIC_P0 and band.optimistic_rate <= OPTIMISTIC_BAND
            and p0.pessimistic_rate <= PESSIMISTIC_P0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pursuit", "corridor"])
def test_chosen_combination_meets_the_targets(name):
    """Trained with the chosen options (80 iterations of the short preset's settings, seed 0, about a minute),
    V meets the targets on the ablation's report stream (P_0 of seed 202, the band's report half); the same V with
    an injected optimistic bias of +0.5 does not."""
    from toolbox.synthesis.sign_errors import sign_errors

    torch.set_num_threads(1)
    games, ablation = _games(), _ablation()
    game = games.GAMES[name]()
    scenario = game.scenario()
    oracle = game.solve(scenario, progress=False)
    report = ablation.streams(game, oracle, scenario)["report"]

    def measure(value):
        return sign_errors(value, oracle, report["p0"]), sign_errors(value, oracle, report["band"])

    result, _ = games.train_baseline(game, 600.0, seed=0, log=lambda s: None, max_iterations=ITERATIONS,
                                     gamma_mid_iteration=ITERATIONS // 2, gamma_end_iteration=ITERATIONS,
                                     **CHOSEN, **TIME_TO_GO[name])
    assert result.stopped_by == "iterations"
    net = result.value
    p0, band = measure(lambda z: net(z.float()).double())
    assert _meets(p0, band), f"P_0 {p0}; band {band}"
    biased_p0, biased_band = measure(lambda z: net(z.float()).double() + 0.5)
    assert not _meets(biased_p0, biased_band), f"P_0 {biased_p0}; band {biased_band}"


@pytest.mark.parametrize("name", ["vehicle_pedestrian", "corridor"])
def test_opponent_refinement_only_lowers_targets_and_only_in_the_band(name, monkeypatch):
    """refine_targets never raises a target; where the refined worst case is lower (here forced by a refinement
    that finds 0.3 below every candidate's vertex minimum) it lowers exactly the targets within the band."""
    import numpy as np

    from toolbox import scenarios
    from toolbox.synthesis import conservative
    from toolbox.synthesis.value_iteration import ValueIterationSettings, bellman_targets

    sc = scenarios.get(name)
    z = sc.sample_initial_states(256, np.random.default_rng(1)).states
    bound = sc.inferred_bound()
    y, _ = bellman_targets(sc, sc.value, bound, z, 0.99, 32768)
    settings = ValueIterationSettings(refine_steps=2, refine_top=1)
    same = conservative.refine_targets(sc, sc.value, bound, z, y, 0.99, settings)
    assert (same <= y).all()
    real = conservative.refine_worst

    def lower(*args, **kwargs):
        r = real(*args, **kwargs)
        return type(r)(value=r.value - 0.3, opponent=r.opponent, box=r.box, fraction=r.fraction, nan=r.nan)

    monkeypatch.setattr(conservative, "refine_worst", lower)
    forced = conservative.refine_targets(sc, sc.value, bound, z, y, 0.99, settings)
    near = y.abs() < settings.refine_band * settings.margin_cap
    assert near.any()
    assert torch.equal(forced[~near], y[~near])
    assert (forced <= y).all() and (forced[near] < y[near]).any()
