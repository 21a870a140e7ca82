"""The switch filter's certified early exit decides exactly as the full enumeration: on 10^4 states of
P_0 (10^5 in benchmarks/bench_early_exit.py) and along closed-loop rollouts."""

from __future__ import annotations

import pytest
import torch

from toolbox import scenarios
from toolbox.filters import SwitchFilter, worst_successor_value
from toolbox.filters.early_exit import (
    DEFAULT_RTOL,
    successor_value_lower_bound,
    supports_early_exit,
    worst_value_with_early_exit,
)
from toolbox.rollout import rollout
from toolbox.scenarios.base import OpponentBound

N_STATES = 10_000


@pytest.fixture(scope="module")
def sc():
    torch.set_num_threads(1)
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def prior_batch(sc):
    initial = sc.sample_initial_states(N_STATES, 11)
    return initial, sc.task_policy(initial.states)


def assert_identical(sc, bound, states, task, level):
    """Same actions, interventions and statuses with and without the early exit; returns the fraction of
    early exits and checks that the reported value is a lower bound of the enumerated min."""
    full = SwitchFilter(sc, sc.value, sc.fallback, level=level, bound=bound, early_exit=False)(states, task)
    fast = SwitchFilter(sc, sc.value, sc.fallback, level=level, bound=bound, early_exit=True)(states, task)
    assert torch.equal(full.actions, fast.actions)
    assert torch.equal(full.intervened, fast.intervened)
    assert torch.equal(full.status, fast.status)
    check = worst_value_with_early_exit(sc, sc.value, bound, states, task, level, enumerate_worst=worst_successor_value)
    assert torch.equal(check.worst, fast.value)
    certified = check.certified
    assert (fast.value[certified] <= full.value[certified]).all() and (fast.value[certified] >= level).all()
    assert torch.equal(fast.value[~certified], full.value[~certified])  # enumerated there
    return check.fraction_certified


def test_the_shipped_value_network_supports_the_early_exit(sc):
    assert supports_early_exit(sc, sc.value)
    assert not supports_early_exit(sc, lambda s: s[..., 0])  # a bare callable: every row is enumerated


@pytest.mark.parametrize("level", [0.1, 0.5, 0.95])
def test_identical_decisions_on_the_prior(sc, prior_batch, level):
    initial, task = prior_batch
    fraction = assert_identical(sc, sc.inferred_bound(), initial.states, task, level)
    print(f"δ = {level}: early exits on {N_STATES} P_0 states: {fraction:.1%}")
    if level == 0.1:
        assert fraction > 0.5  # the exit is worth having at the shipped δ


def test_identical_decisions_with_the_full_box_bound(sc, prior_batch):
    initial, task = prior_batch
    n = 2000
    assert_identical(sc, sc.full_bound(), initial.states[:n], task[:n], 0.1)


def test_identical_rollouts_and_decisions_along_them(sc):
    initial = sc.sample_initial_states(300, 5)
    runs = {}
    for early_exit in (False, True):
        f = SwitchFilter(sc, sc.value, sc.fallback, level=0.1, early_exit=early_exit)
        runs[early_exit] = rollout(sc, f, sc.adversary, initial, record=True)
    assert torch.equal(runs[False].states, runs[True].states)
    assert torch.equal(runs[False].interventions, runs[True].interventions)
    states = runs[True].states[:, :-1].reshape(-1, sc.state_dim)
    fraction = assert_identical(sc, sc.inferred_bound(), states, sc.task_policy(states), 0.1)
    print(f"early exits along {states.shape[0]} rollout states: {fraction:.1%}")


class _OneCandidate(OpponentBound):
    """A bound holding the single given action at each state: a degenerate box."""

    def __init__(self, actions):
        self.actions = actions

    def candidates(self, states):
        return self.actions[:, None, :], torch.ones(states.shape[0], 1, dtype=torch.bool)

    def contains(self, states, actions):
        return (actions == self.actions).all(-1)


def test_rounding_stays_far_inside_the_margin(sc, prior_batch):
    """On degenerate boxes the bound is the point value up to rounding: < 1/10 of the exit's margin."""
    initial, task = prior_batch
    states, task = initial.states[:3000], task[:3000]
    candidates, mask = sc.inferred_bound().candidates(states)
    first = mask.float().argmax(dim=1)
    actions = candidates[torch.arange(states.shape[0]), first]
    bound = _OneCandidate(actions)
    point = worst_successor_value(sc, sc.value, bound, states, task)
    for method in ("crown", "ibp"):
        lower = successor_value_lower_bound(sc, sc.value, bound, states, task, method=method)
        excess = float((lower - point).max())
        assert excess <= 0.1 * DEFAULT_RTOL, f"{method}: the bound exceeds the value by {excess:.3g}"


def test_bad_margin_is_rejected(sc, prior_batch):
    initial, task = prior_batch
    with pytest.raises(ValueError, match="rtol"):
        worst_value_with_early_exit(sc, sc.value, sc.inferred_bound(), initial.states[:4], task[:4], 0.1,
                                    enumerate_worst=worst_successor_value, rtol=-1.0)


def test_the_bounding_box_is_the_box_of_the_candidates(sc, prior_batch):
    from toolbox.scenarios.base import candidate_box

    states = prior_batch[0].states[:2000]
    for bound in (sc.inferred_bound(), sc.inferred_bound(class_threshold=0.45, goal_threshold=0.3), sc.full_bound()):
        expected = candidate_box(*bound.candidates(states))
        for got, want in zip(bound.bounding_box(states), expected):
            assert torch.equal(got, want)


def test_the_successor_box_holds_every_successor(sc, prior_batch):
    """successor_box (point ego part, interval opponent step, Bayes-rule belief bounds) by dense sampling of
    u_o inside Û(z)'s box and inside random boxes that reach beyond the control box (clipping)."""
    initial, task = prior_batch
    states, task = initial.states[:400], task[:400]
    g = torch.Generator().manual_seed(0)
    low, high, _ = sc.inferred_bounding_box(states)
    centre = (torch.rand(400, 2, generator=g) - 0.5) * torch.tensor([3.0, 20.0])
    radius = torch.rand(400, 2, generator=g) * torch.tensor([1.0, 6.0])
    for lo, hi in ((low, high), (centre - radius, centre + radius)):
        s_lo, s_hi = sc.successor_box(states, task, lo, hi)
        u = torch.rand(400, 256, 2, generator=g)
        u[:, 0], u[:, 1] = 0.0, 1.0
        u[:, 2, 0], u[:, 2, 1], u[:, 3, 0], u[:, 3, 1] = 0.0, 1.0, 1.0, 0.0
        samples = lo[:, None] + u * (hi - lo)[:, None]
        successors = sc.successors(states, task, samples, check=False)
        slack = 2e-6 * (1 + successors.abs())
        assert (successors >= s_lo[:, None] - slack).all() and (successors <= s_hi[:, None] + slack).all()
        assert torch.isfinite(s_lo).all() and torch.isfinite(s_hi).all()
