"""Issue 12, deliverable 2 (in part): the certificate records its numerics, deployment is checked against
them, and the two numerics backends of a filter decide the same outside a band around δ.

Every `verify` rolls out batches on the float32 torch twins ("torch-batched"); a one-state call of a filter
with ``online=True`` runs the float64 CasADi fast path ("casadi-online").
"""

import warnings

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import Certificate, verify
from toolbox.filters import make_filter
from toolbox.filters.numerics import batched_numerics
from toolbox.filters.online import single_state_numerics
from toolbox.filters.verified import VerifiedFilter

BAND = 1e-4  # the documented band around δ within which the two numerics may decide differently


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


def test_filters_report_their_numerics(sc):
    flt = make_filter(sc, "switch", level=0.1)
    assert batched_numerics(sc) == ("torch-batched", "float32")
    assert single_state_numerics(flt) == ("casadi-online", "float64")
    flt.online = False
    assert single_state_numerics(flt) == ("torch-batched", "float32")
    # refinement runs on the batch path only, so a refining filter's one-state calls are batched too
    refining = make_filter(sc, "switch", level=0.1, refine_steps=2)
    assert single_state_numerics(refining) == ("torch-batched", "float32")
    seen = []
    import toolbox.filters.switch as switch_module

    original = switch_module.switch_decision
    try:
        switch_module.switch_decision = lambda successors, *a, **k: (seen.append(successors.backend),
                                                                     original(successors, *a, **k))[1]
        z = sc.sample_initial_states(1, np.random.default_rng(0)).states[0]
        refining(z, sc.task_policy(z[None])[0])
    finally:
        switch_module.switch_decision = original
    assert seen == ["torch-batched"]


def test_switch_filter_keeps_the_graph_of_kept_task_actions(sc):
    """Kept rows return the task action itself (clip(u_task)), so gradients reach u_task there, as before the
    decision kernel; overridden rows carry π^shield's action."""
    flt = make_filter(sc, "switch", level=0.1, fallback="network")
    z = sc.sample_initial_states(64, np.random.default_rng(1)).states
    u = sc.task_policy(z).clone().requires_grad_(True)
    out = flt.filter(z, u)
    kept = ~out.intervened
    assert bool(kept.any()) and out.actions.requires_grad
    (grad,) = torch.autograd.grad(out.actions[kept].sum(), u)
    assert torch.equal(grad[kept], torch.ones_like(grad[kept])) and not bool(grad[~kept].any())


def test_verify_records_the_numerics_and_deployment_is_checked(sc):
    flt = make_filter(sc, "switch", level=0.1)
    v = verify(sc, flt, method="directcp", n_samples=40, confidence=0.1, seed=0, horizon=5, progress=False)
    assert (v.certificate.backend, v.certificate.dtype) == ("torch-batched", "float32")
    assert Certificate.from_json(v.certificate.to_json()).backend == "torch-batched"
    with pytest.warns(UserWarning, match="casadi-online"):
        VerifiedFilter.from_verification(v)
    with pytest.raises(ValueError, match="casadi-online"):
        VerifiedFilter.from_verification(v, numerics="error")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        certified = VerifiedFilter.from_verification(v, numerics="certified")
        VerifiedFilter.from_verification(v, numerics="ignore")
    assert certified.safety_filter is not flt and certified.safety_filter.online is False and flt.online is True
    with pytest.raises(ValueError, match="numerics must be one of"):
        VerifiedFilter.from_verification(v, numerics="maybe")


def test_older_certificates_without_numerics_are_not_checked(sc):
    flt = make_filter(sc, "switch", level=0.1)
    v = verify(sc, flt, method="directcp", n_samples=20, confidence=0.1, seed=1, horizon=3, progress=False)
    old = Certificate.from_json(v.certificate.to_json().replace('"torch-batched"', '""').replace('"float32"', '""'))
    assert old.backend == ""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        VerifiedFilter(old, v.region, flt)


@pytest.mark.parametrize("kind", ["switch", "qp"])
def test_both_backends_decide_the_same_outside_a_band_around_delta(sc, kind):
    """10^4 P_0 states: the batch (torch float32) and one-state (CasADi float64) paths of the same filter give
    the same status wherever the batch path's worst-case value is more than BAND away from δ, and the same
    action to 1e-4 where both keep the task action."""
    level = 0.1
    flt = make_filter(sc, kind, level=level)
    z = sc.sample_initial_states(10_000, np.random.default_rng(2024)).states
    u = sc.task_policy(z)
    with torch.no_grad():
        batch = flt.filter(z, u)
        single = [flt.filter(z[i], u[i]) for i in range(z.shape[0])]
    status = torch.stack([s.status for s in single])
    value = batch.value
    outside = (value - level).abs() > BAND
    assert int(outside.sum()) >= 9_900  # the band holds almost no states
    assert torch.equal(status[outside], batch.status[outside])
    actions = torch.stack([s.actions for s in single])
    kept = outside & (batch.status == 0)
    torch.testing.assert_close(actions[kept], batch.actions[kept], rtol=0, atol=1e-4)


@pytest.mark.parametrize("kind", ["switch", "qp", "gameplay"])
@pytest.mark.parametrize("level", [torch.tensor(0.25, dtype=torch.float64), np.float64(0.25), np.array(0.25)])
def test_filters_take_numpy_and_torch_scalar_levels(sc, kind, level):
    """Issue 12, deliverable 8: levels accept numpy and 0-d torch scalars in the filters too (one check)."""
    assert make_filter(sc, kind, level=level).level == 0.25
    with pytest.raises(ValueError, match="level must be a finite number"):
        make_filter(sc, kind, level=torch.tensor([0.25, 0.3]))
