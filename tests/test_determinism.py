"""Bit-identical results whatever the batching: network rows, shard sizes, executors (issue 11, deliverable 8).

A BLAS matrix product may round a row differently depending on the rows it is multiplied with; every MLP is
therefore evaluated in canonical row blocks (`toolbox.networks.BLOCK_ROWS`), and a one-row shard is padded so
it does not take the filters' one-state path. These tests fail without either.
"""

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import verify
from toolbox.filters import make_filter
from toolbox.networks import BLOCK_ROWS

N = 41  # 41 = 2 × 20 + 1: shard size 20 leaves a one-row shard
HORIZON = 15
SHARD_SIZES = (7, 20, 41)
FIELDS = ("safety_score", "completed", "inference_failed", "interventions", "solver_failures", "nan_values")


@pytest.fixture(scope="module")
def scenario():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def states(scenario):
    return scenario.sample_initial_states(3 * BLOCK_ROWS + 37, np.random.default_rng(11))


def _networks(scenario, states):
    z, theta = states.states, states.true_types
    return {
        "value": lambda rows: scenario.value(z[rows]),
        "inference_score": lambda rows: scenario.inference_score(z[rows]),
        "fallback": lambda rows: scenario.fallback(z[rows]),
        "adversary": lambda rows: scenario.adversary(z[rows], theta[rows]),
    }


@pytest.mark.parametrize("name", ["value", "inference_score", "fallback", "adversary"])
def test_a_rows_value_is_the_same_alone_and_in_any_batch(scenario, states, name):
    evaluate = _networks(scenario, states)[name]
    total = len(states)
    with torch.no_grad():
        whole = evaluate(slice(0, total))
        for start, stop in [(0, 1), (5, 6), (300, 301), (3, 10), (1, 250), (17, 17 + BLOCK_ROWS), (2, total)]:
            part = evaluate(slice(start, stop))
            assert torch.equal(part, whole[start:stop]), f"{name}: rows {start}:{stop} differ from the whole batch"
        # a (B, K, n) input is flattened into the same blocks as its (B·K, n) rows
        idx = torch.arange(12).reshape(4, 3)
        assert torch.equal(evaluate(idx), whole[:12].reshape(4, 3, *whole.shape[1:]))


def test_gradients_flow_through_the_blocks(scenario, states):
    z = states.states[:300].clone().requires_grad_(True)
    scenario.value(z).sum().backward()
    assert z.grad is not None and torch.isfinite(z.grad).all() and bool((z.grad != 0).any())


def _run(scenario, safety_filter, shard_size, executor=None):
    return verify(scenario, safety_filter, method="jist", n_samples=N, confidence=1e-3, seed=5, horizon=HORIZON,
                  shard_size=shard_size, executor=executor, progress=False)


def _assert_identical(reference, other, label):
    (c0, r0), (c1, r1) = (reference.certificate, reference.rollouts), (other.certificate, other.rollouts)
    assert c0.same_result_as(c1), f"{label}: {c0.result_differences(c1)}"
    for field in FIELDS:
        a, b = getattr(r0, field), getattr(r1, field)
        assert a.dtype == b.dtype and torch.equal(a, b), f"{label}: per-trial {field} differs"


def _one_thread():
    torch.set_num_threads(1)


@pytest.mark.slow
@pytest.mark.parametrize("filter_name", ["switch", "qp"])
def test_certificate_is_bit_identical_for_three_shard_sizes_and_two_executors(scenario, filter_name):
    safety_filter = make_filter(scenario, filter_name, level=0.1)
    runs = {("serial", s): _run(scenario, safety_filter, s) for s in SHARD_SIZES}
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"), initializer=_one_thread) as pool:
        for s in SHARD_SIZES:
            runs[("process pool", s)] = _run(scenario, safety_filter, s, pool)
    reference = runs[("serial", SHARD_SIZES[0])]
    assert reference.certificate.n_samples == N
    for (executor, s), run in runs.items():
        _assert_identical(reference, run, f"{filter_name}, {executor}, shard size {s}")


@pytest.mark.slow
def test_ray_gives_the_same_certificate_as_serial(scenario):
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'toolbox[ray]')")
    from toolbox.conformal import RayExecutor

    safety_filter = make_filter(scenario, "switch", level=0.1)
    reference = _run(scenario, safety_filter, SHARD_SIZES[0])
    with RayExecutor(num_cpus=2, include_dashboard=False, log_to_driver=False) as executor:
        on_ray = _run(scenario, safety_filter, SHARD_SIZES[1], executor)
    _assert_identical(reference, on_ray, "Ray, shard size 20")
