"""The opponent league: projection into A*(x), deceive-then-strike's switch, the search, the best response, the CLI."""

import json

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.cli import main
from toolbox.filters import make_filter
from toolbox.rollout.closed_loop import rollout
from toolbox.rollout.league import (ConstantPlan, DeceiveThenStrike, League, LeadPursuit, ModelPredictiveSearch,
                                    default_constant_coordinates, default_members)
from toolbox.study.attack import AttackReport, attack_stream, select_members


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def flt(sc):
    return make_filter(sc, "switch", level=0.0)


def _random_states(sc, n, seed):
    rng = np.random.default_rng(seed)
    return sc.draw_training_states(n, rng), torch.as_tensor(rng.integers(0, sc.n_types, n))


def _extreme_states(sc):
    """Far-away, stopped, reversed, inside the human, with degenerate beliefs."""
    z, _ = _random_states(sc, 8, 1)
    z = z.clone()
    z[0, 0:2] = torch.tensor([1e4, -1e4])        # ego far away
    z[1, 2] = 0.0                                 # ego stopped
    z[2, 3] = 3.14                                # ego reversed
    z[3, 0:2] = z[3, 5:7]                         # ego on the human
    z[4, 5:7] = torch.tensor([-1e3, 1e3])         # human far away
    z[5, 7:9] = torch.tensor([1.0, 0.0])          # one-hot class belief
    z[5, 9:18] = 0.0
    z[5, 9] = 1.0
    z[6, 2] = 60.0                                # very fast ego
    z[7, 7:9] = torch.tensor([0.5, 0.5])
    types = torch.arange(8) * 2 % sc.n_types
    return z, types


@pytest.mark.parametrize("which", ["random", "extreme"])
def test_every_member_acts_inside_the_true_type_box(sc, flt, which):
    z, types = _random_states(sc, 64, 0) if which == "random" else _extreme_states(sc)
    low, high = sc.true_type_box(z, types)
    members = default_members(sc, flt, adversary=sc.adversary, mpc_plans=12, mpc_pieces=2, seed=0)
    names = {m.name for m in members}
    assert {"nominal", "greedy", "lead_pursuit_adaptive", "deceive_strike", "adversary", "mpc_search"} <= names
    for m in members:
        u = m(z, types)
        assert u.shape == low.shape and bool(torch.isfinite(u).all()), m.name
        assert bool(((u >= low - 1e-5) & (u <= high + 1e-5)).all()), m.name
        # the projection is explicit: the rollout's own clip changes nothing
        assert torch.allclose(sc.project_to_true_type(z, types, u), u, atol=1e-6), m.name
        assert isinstance(m.describe(), str) and m.describe()


def test_lead_pursuit_projection_is_active_and_points_at_the_ego(sc):
    """The raw pursuit velocity leaves A*(x) for a far ego; the member's output is its clip, toward the ego."""
    z, types = _random_states(sc, 64, 2)
    lp = LeadPursuit(sc, 1.0)
    raw, u = lp.raw_actions(z, types), lp(z, types)
    low, high = sc.true_type_box(z, types)
    outside = ((raw < low) | (raw > high)).any(-1)
    assert bool(outside.any())
    assert torch.allclose(u, torch.minimum(torch.maximum(raw, low), high), atol=1e-6)
    # x-component of the pursuit sign agrees with the ego's predicted x relative to the human
    assert bool((torch.sign(raw[:, 0]) == torch.sign(z[:, 0] + 2.25 * torch.cos(z[:, 3]) + z[:, 2] * torch.cos(z[:, 3])
                                                     - z[:, 5])).float().mean() > 0.95)


def test_constant_plan_is_box_relative(sc):
    z, types = _random_states(sc, 16, 3)
    low, high = sc.true_type_box(z, types)
    assert torch.allclose(ConstantPlan(sc, (0.0, 1.0))(z, types), torch.stack([low[:, 0], high[:, 1]], -1))
    assert torch.allclose(ConstantPlan(sc, (0.5, 0.5))(z, types), 0.5 * (low + high), atol=1e-6)
    with pytest.raises(ValueError, match="coordinates"):
        ConstantPlan(sc, (1.5, 0.0))


def test_deceive_then_strike_switches_exactly_when_the_true_type_is_pruned(sc, flt):
    member = DeceiveThenStrike(sc, flt)
    z, _ = _random_states(sc, 1, 4)
    n_goal = sc.system.hypotheses.family_sizes[1]
    theta = torch.tensor([1 * n_goal + 3])  # seg, goal g4
    eps_goal = sc.default_thresholds[1]
    rows = []
    for b_goal in (eps_goal + 0.01, eps_goal + 1e-4, eps_goal - 1e-4, eps_goal - 0.01):
        s = z.clone()
        s[0, 7:9] = torch.tensor([0.5, 0.5])
        rest = (1.0 - b_goal) / (n_goal - 1)
        s[0, 9:18] = rest
        s[0, 9 + 3] = b_goal
        rows.append(s)
    states = torch.cat(rows)
    types = theta.repeat(4)
    pruned = member.pruned(states, types)
    assert pruned.tolist() == [False, False, True, True]
    assert pruned.tolist() == (~sc.plausible_types(states)[:, int(theta)]).tolist()
    u = member(states, types)
    decoy = sc.project_to_true_type(states, types, member.decoy_actions(states, types))
    strike = member._attack(states, types)
    assert torch.allclose(u[:2], decoy[:2]) and torch.allclose(u[2:], strike[2:])
    # the decoy is another, plausible type's nominal action (its box centre) clipped into A*(x)
    low, high = sc.type_boxes(states[:2])
    a_low, a_high = sc.true_type_box(states[:2], types[:2])
    clipped = torch.minimum(torch.maximum(0.5 * (low + high), a_low[:, None]), a_high[:, None])
    d = (clipped - decoy[:2, None]).norm(dim=-1)
    d[:, int(theta)] = float("inf")
    d[~sc.plausible_types(states[:2])] = float("inf")
    assert bool((d.amin(1) < 1e-5).all())


def _starts(sc, n, seed):
    from toolbox.conformal.regions import SafeSetRegion, sample_region

    return sample_region(sc, SafeSetRegion(sc.value, 0.0), n, attack_stream(seed, 0), progress=False).initial


def test_search_is_never_weaker_than_its_constant_plans_and_is_deterministic(sc, flt):
    init = _starts(sc, 10, 5)
    T = 30
    search = ModelPredictiveSearch(sc, plans=12, pieces=3, seed=attack_stream(5, 1))
    res, best = search.search(flt, init, T)
    for c in default_constant_coordinates(2):
        J = rollout(sc, flt, ConstantPlan(sc, c), init, horizon=T).safety_score
        assert bool((res.safety_score <= J + 1e-4).all()), c
    again, best2 = ModelPredictiveSearch(sc, plans=12, pieces=3, seed=attack_stream(5, 1)).search(flt, init, T)
    assert torch.equal(res.safety_score, again.safety_score) and torch.equal(best, best2)
    other = ModelPredictiveSearch(sc, plans=12, pieces=3, seed=attack_stream(6, 1))
    assert not torch.equal(other.coordinates, search.coordinates)
    assert torch.equal(other.coordinates[:9], search.coordinates[:9])  # the constants come first
    with pytest.raises(ValueError, match="plans"):
        ModelPredictiveSearch(sc, plans=4)


def test_league_best_response_is_the_per_start_minimum(sc, flt):
    init = _starts(sc, 12, 7)
    members = select_members(default_members(sc, flt, adversary=sc.adversary, mpc_plans=9, mpc_pieces=2, seed=0),
                             ["nominal", "greedy", "lead_pursuit_1s", "const_0_1", "deceive_strike", "adversary",
                              "mpc_search"])
    result = League(sc, flt, members, horizon=40).run(init)
    J = result.safety_scores
    assert J.shape == (7, 12)
    cols = torch.arange(12)
    assert torch.equal(J[result.best_member, cols], J.amin(0))
    br = result.best_response
    assert br.safe_rate == pytest.approx(float((J.amin(0) >= 0).float().mean()))
    assert br.safe_rate <= min(m.safe_rate for m in result.members)
    assert sum(c for _, c in result.wins) == 12
    assert sum(c for _, c in result.failure_wins) == br.n_failures
    # each member's row reproduces its own rollout
    nominal = rollout(sc, flt, members[0], init, horizon=40)
    assert torch.equal(J[0], nominal.safety_score)
    a = result.best_response_actions()
    low, high = sc.true_type_box(init.states, init.true_types)
    assert bool(((a >= low - 1e-5) & (a <= high + 1e-5)).all())
    with pytest.raises(ValueError, match="unique"):
        League(sc, flt, [members[0], members[0]])


def test_cli_attack_runs_and_its_json_round_trips(tmp_path, capsys):
    out = tmp_path / "attack.json"
    rc = main(["attack", "--n-samples", "4", "--workers", "0", "--seed", "1", "--members", "nominal,constant,mpc_search", "--mpc-plans", "9",
               "--mpc-pieces", "2", "--json", str(out), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "best_response" in text and "mpc_search" in text and "const_1_1" in text
    data = json.loads(out.read_text())
    report = AttackReport.from_dict(data)
    assert report.to_dict() == data
    assert [m.name for m in report.members][0] == "nominal" and len(report.members) == 11
    assert report.best_response.safe_rate <= min(m.safe_rate for m in report.members)
    assert report.table() in text


def test_cli_attack_rejects_unknown_members_and_filters(capsys):
    assert main(["attack", "--n-samples", "2", "--members", "nobody", "--no-progress"]) == 2
    assert "members" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["attack", "--n-samples", "2", "--filter", "bogus"])


def test_seed_streams_come_from_spawn_keys():
    a, b = attack_stream(3, 0), attack_stream(3, 1)
    assert a.spawn_key != b.spawn_key and a.entropy == b.entropy == 3
    with pytest.raises(ValueError, match="seed"):
        attack_stream(-1, 0)
