"""Tests of verified deployment (paper Algorithm 2): region check, Reject() / Fallback(), receding mode, logs."""

import logging
import math
from types import SimpleNamespace

import pytest
import torch

from toolbox.filters import (
    Decision,
    FilterOutput,
    FilterStatus,
    QPFilter,
    Rejected,
    SafetyFilter,
    Verified,
    VerifiedFilter,
    VerifiedOutput,
)
from toolbox.filters.verified import REJECTED_STATUS

F64 = torch.float64


class HalfPlane:
    """Stand-in region {z | z_0 ≤ bound}, with the attributes a conformal region has."""

    method = "directcp"
    level = 0.1

    def __init__(self, bound=1.0):
        self.bound = bound

    def contains(self, states):
        return states[..., 0] <= self.bound

    def describe(self):
        return f"z_0 <= {self.bound}"


class Constant(SafetyFilter):
    """Stand-in filter: always applies ``action`` (intervening) and reports its calls."""

    def __init__(self, action, level=0.1):
        self.action, self.level, self.calls = action, level, []

    def filter(self, states, task_actions):
        self.calls.append(states.shape[0])
        B = states.shape[0]
        return FilterOutput(actions=torch.full_like(task_actions, self.action), intervened=torch.ones(B, dtype=torch.bool),
                            value=torch.full((B,), self.action, dtype=states.dtype),
                            status=torch.full((B,), FilterStatus.FALLBACK, dtype=torch.int8))

    def describe(self):
        return f"constant {self.action}"


CERT = SimpleNamespace(method="directcp", level=0.1)
INSIDE = torch.tensor([0.0, 0.0, 0.9, 0.1], dtype=F64)
OUTSIDE = torch.tensor([2.0, 0.0, 0.9, 0.1], dtype=F64)
U = torch.tensor([0.5], dtype=F64)


def test_single_state_inside_uses_the_filter():
    guard = Verified(CERT, HalfPlane(), Constant(1.0))
    out = guard(INSIDE, U)
    assert isinstance(out, VerifiedOutput)
    assert out.actions.shape == (1,) and out.actions.item() == 1.0
    assert out.mode.item() == 0 and not out.rejected and out.status.item() == FilterStatus.FALLBACK
    assert guard.decisions == (Decision(step=0, row=0, in_region=True, action="filter"),)
    assert Verified is VerifiedFilter


def test_single_state_outside_is_rejected():
    inner = Constant(1.0)
    guard = VerifiedFilter(CERT, HalfPlane(), inner)
    with pytest.raises(Rejected, match="outside the certified region") as error:
        guard(OUTSIDE, U)
    assert error.value.rejected.tolist() == [True]
    assert error.value.decisions == (Decision(0, 0, False, "reject"),)
    assert math.isnan(error.value.output.actions.item())
    assert inner.calls == []  # no filter ran
    with pytest.raises(Rejected):  # non-receding: rejected for the whole episode, even back inside
        guard(INSIDE, U)
    assert len(guard.decisions) == 1


def test_outside_falls_back():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), fallback_filter=Constant(2.0))
    assert guard.on_reject == "fallback"  # the default when a fallback filter is given
    out = guard(OUTSIDE, U)
    assert out.actions.item() == 2.0 and out.fell_back and not out.rejected
    assert guard.decisions[-1] == Decision(0, 0, False, "fallback")


def test_batch_rows_decided_separately_and_flagged_without_raising():
    states = torch.stack([INSIDE, OUTSIDE, INSIDE])
    actions = torch.zeros(3, 1, dtype=F64)
    inner = Constant(1.0)
    guard = VerifiedFilter(CERT, HalfPlane(), inner, raise_on_reject=False)
    out = guard(states, actions)
    assert out.mode.tolist() == [0, 2, 0] and out.rejected.tolist() == [False, True, False]
    assert out.actions[[0, 2], 0].tolist() == [1.0, 1.0] and math.isnan(out.actions[1, 0])
    assert out.status[1] == REJECTED_STATUS and out.intervened[1] and math.isnan(out.value[1])
    assert inner.calls == [2]  # only the certified rows reach the filter
    assert [d.action for d in guard.decisions] == ["filter", "reject", "filter"]
    assert [d.row for d in guard.decisions] == [0, 1, 2]


def test_batch_rejection_raises_with_the_other_rows_filtered():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), on_reject="reject")
    with pytest.raises(Rejected) as error:
        guard(torch.stack([INSIDE, OUTSIDE]), torch.zeros(2, 1, dtype=F64))
    assert error.value.rejected.tolist() == [False, True]
    assert error.value.output.actions[0, 0] == 1.0


def test_mixed_batch_with_fallback():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), fallback_filter=Constant(2.0))
    out = guard(torch.stack([OUTSIDE, INSIDE, OUTSIDE]), torch.zeros(3, 1, dtype=F64))
    assert out.actions[:, 0].tolist() == [2.0, 1.0, 2.0] and out.mode.tolist() == [1, 0, 1]


def test_initial_state_check_fixes_the_mode_for_the_episode():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), fallback_filter=Constant(2.0))
    assert guard.start(INSIDE) == (Decision(0, 0, True, "filter"),)
    assert guard.started
    assert guard(OUTSIDE, U).actions.item() == 1.0  # z_0 was inside: the certificate covers the episode
    assert len(guard.decisions) == 1
    guard.reset()
    assert not guard.started
    assert guard(OUTSIDE, U).actions.item() == 2.0  # a new episode from an outside z_0
    assert guard.decisions[-1] == Decision(0, 0, False, "fallback")


def test_receding_mode_checks_every_step():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), fallback_filter=Constant(2.0), receding=True)
    actions = [guard(z, U).actions.item() for z in (INSIDE, INSIDE, OUTSIDE, INSIDE)]
    assert actions == [1.0, 1.0, 2.0, 1.0]
    assert [(d.step, d.in_region, d.action) for d in guard.decisions] == [
        (0, True, "filter"), (1, True, "filter"), (2, False, "fallback"), (3, True, "filter")]


def test_receding_reject_raises_at_the_step_that_leaves():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), receding=True)
    guard(INSIDE, U)
    with pytest.raises(Rejected, match="step 1"):
        guard(OUTSIDE, U)
    assert guard(INSIDE, U).actions.item() == 1.0  # back inside: certified again


def test_decisions_go_to_logging(caplog):
    logger = logging.getLogger("test.verified")
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), fallback_filter=Constant(2.0), logger=logger)
    with caplog.at_level(logging.DEBUG, logger="test.verified"):
        guard(torch.stack([INSIDE, OUTSIDE]), torch.zeros(2, 1, dtype=F64))
    assert [r.levelno for r in caplog.records] == [logging.WARNING]
    assert "1 of 2 states outside the region -> fallback" in caplog.records[0].getMessage()


def test_record_off_keeps_no_log_but_returns_decisions():
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0), record=False, raise_on_reject=False)
    assert len(guard.start(torch.stack([INSIDE, OUTSIDE]))) == 2
    assert guard.decisions == ()


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="fallback_filter"):
        VerifiedFilter(CERT, HalfPlane(), Constant(1.0), on_reject="fallback")
    with pytest.raises(ValueError, match="on_reject"):
        VerifiedFilter(CERT, HalfPlane(), Constant(1.0), on_reject="ignore")
    with pytest.raises(ValueError, match="region"):
        VerifiedFilter(CERT, object(), Constant(1.0))
    with pytest.raises(ValueError, match="level"):
        VerifiedFilter(SimpleNamespace(method="directcp", level=0.3), HalfPlane(), Constant(1.0))
    with pytest.raises(ValueError, match="method"):
        VerifiedFilter(SimpleNamespace(method="jist", level=0.1), HalfPlane(), Constant(1.0))
    with pytest.warns(UserWarning, match="issued for"):
        VerifiedFilter(SimpleNamespace(method="directcp", level=0.1, filter="another filter"), HalfPlane(),
                       Constant(1.0))
    guard = VerifiedFilter(CERT, HalfPlane(), Constant(1.0))
    with pytest.raises(ValueError, match="states"):
        guard(torch.tensor([math.nan, 0.0, 0.9, 0.1], dtype=F64), U)
    with pytest.raises(ValueError, match="task_actions"):
        guard(INSIDE, torch.zeros(2, 1, dtype=F64))
    guard.start(torch.stack([INSIDE, INSIDE]))
    with pytest.raises(ValueError, match="rows the episode started with"):
        guard(torch.stack([INSIDE] * 3), torch.zeros(3, 1, dtype=F64))
    with pytest.raises(NotImplementedError):
        guard.with_level(0.2)


def test_with_the_corridor_qp_filter():
    """The real QP filter behind the guard; the region is Ω_δ = {V ≥ δ} of the corridor's closed-form V."""
    from toolbox.scenarios.corridor import CorridorScenario

    sc = CorridorScenario(dtype=F64)
    qp = QPFilter(sc, sc.value, sc.fallback, level=0.1)

    class SafeSet:
        method, level = "directcp", 0.1

        def contains(self, states):
            return sc.value(states) >= 0.1

    guard = VerifiedFilter(SimpleNamespace(method="directcp", level=0.1, filter=qp.describe()), SafeSet(), qp,
                           raise_on_reject=False)
    z = torch.tensor([[0.0, 0.0, 0.95, 0.05], [0.85, 0.0, 0.95, 0.05], [1.0, 0.0, 0.95, 0.05]], dtype=F64)
    out = guard(z, torch.ones(3, 1, dtype=F64))
    assert out.mode.tolist() == [0, 0, 2]
    assert out.status[:2].tolist() == [FilterStatus.TASK, FilterStatus.PROJECTED]
    assert out.value[1] >= 0.1 and "QP filter" in guard.describe()
    assert guard.level == 0.1 and guard.value is sc.value and guard.bound is qp.bound
