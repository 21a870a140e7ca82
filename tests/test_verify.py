"""verify, regions and the region sampler: determinism, region membership, bad inputs, executors, the CLI."""

import argparse
import multiprocessing
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import (
    PROPOSAL_BLOCK_SIZE,
    Certificate,
    RegionSamplingError,
    Verification,
    SafeSetRegion,
    TrustedInferenceRegion,
    proposal_generator,
    region_for,
    sample_region,
    verify,
)
from toolbox.conformal.cli import add_verify_command
from toolbox.filters import SwitchFilter
from toolbox.rollout import NominalOpponent
from toolbox.scenarios.corridor import CorridorParameters, CorridorScenario

LEVEL = 0.2
QUICK = dict(n_samples=3000, confidence=0.01, seed=3, progress=False)


@pytest.fixture(scope="module")
def corridor():
    return scenarios.get("corridor", parameters=CorridorParameters(horizon_steps=12))


@pytest.fixture(scope="module")
def switch(corridor):
    return SwitchFilter(corridor, corridor.value, corridor.fallback, level=LEVEL)


@pytest.fixture(scope="module")
def reference(corridor, switch):
    """JIST in this process, shard size 2000: what every other code path must reproduce bit for bit."""
    return verify(corridor, switch, method="jist", shard_size=2000, **QUICK)


def assert_same_run(first, second):
    cert_a, rollouts_a = first.certificate, first.rollouts
    cert_b, rollouts_b = second.certificate, second.rollouts
    assert cert_a.same_result_as(cert_b), cert_a.result_differences(cert_b)
    assert torch.equal(first.initial_states.states, second.initial_states.states)
    assert torch.equal(first.initial_states.true_types, second.initial_states.true_types)
    for name in ("safety_score", "completed", "inference_failed", "interventions", "solver_failures"):
        assert torch.equal(getattr(rollouts_a, name), getattr(rollouts_b, name)), name


def serialisable(*objects) -> bool:
    """What verify needs to ship work to another process: pickle, or cloudpickle when pickle fails."""
    try:
        pickle.dumps(objects)
        return True
    except Exception:  # noqa: BLE001
        try:
            import cloudpickle

            cloudpickle.dumps(objects)
            return True
        except Exception:  # noqa: BLE001
            return False


# ---- determinism ----------------------------------------------------------------------------------
def test_same_seed_same_certificate_for_any_shard_size_and_thread_pool(corridor, switch, reference):
    assert_same_run(reference, verify(corridor, switch, method="jist", shard_size=500, **QUICK))
    with ThreadPoolExecutor(2) as executor:
        assert_same_run(reference, verify(corridor, switch, method="jist", shard_size=500, executor=executor,
                                          **QUICK))


def test_process_pool_gives_the_same_certificate(corridor, switch, reference):
    if not serialisable(corridor, switch, corridor.adversary):
        pytest.skip("the corridor scenario cannot be pickled (lowered TorchFunction) and cloudpickle is missing")
    context = multiprocessing.get_context("spawn")  # fork after torch's thread pools is not safe
    with ProcessPoolExecutor(2, mp_context=context, initializer=torch.set_num_threads, initargs=(1,)) as executor:
        assert_same_run(reference, verify(corridor, switch, method="jist", shard_size=500, executor=executor,
                                          **QUICK))


def test_ray_executor_gives_the_same_certificate(corridor, switch, reference):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'toolbox[ray]')")
    from toolbox.conformal import RayExecutor

    already_running = ray.is_initialized()  # then RayExecutor uses that cluster and leaves it running
    with RayExecutor(num_cpus=2, include_dashboard=False, log_to_driver=False) as executor:
        run = verify(corridor, switch, method="jist", shard_size=1000, executor=executor, **QUICK)
    assert ray.is_initialized() == already_running
    assert_same_run(reference, run)


def test_ray_executor_without_ray_is_a_clear_import_error(monkeypatch):
    from toolbox.conformal import RayExecutor

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    with pytest.raises(ImportError, match="toolbox\\[ray\\]"):
        RayExecutor(num_cpus=2)


def test_certificate_counts_match_the_rollouts(reference):
    certificate, rollouts = reference.certificate, reference.rollouts
    assert isinstance(reference, Verification) and isinstance(certificate, Certificate)
    assert certificate.method == "jist" and certificate.level == LEVEL
    assert certificate.n_samples == len(rollouts) == QUICK["n_samples"]
    assert certificate.n_failures == int((rollouts.safety_score < 0).sum())
    assert certificate.n_inference_failures == int(rollouts.inference_failed.sum())
    assert certificate.n_failures_with_inference_failure == int((rollouts.unsafe & rollouts.inference_failed).sum())
    assert certificate.horizon == 12 and certificate.seed == QUICK["seed"] and certificate.scenario == "corridor"
    assert 0 < certificate.acceptance_rate < 1


def test_level_and_value_default_to_the_filter(corridor, switch):
    explicit = verify(corridor, switch, method="directcp", level=LEVEL, value=corridor.value,
                      opponent=corridor.adversary, n_samples=500, confidence=0.1, seed=1, progress=False)
    implicit = verify(corridor, switch, method="directcp", n_samples=500, confidence=0.1, seed=1, progress=False)
    assert explicit.certificate.same_result_as(implicit.certificate)


# ---- the sampler --------------------------------------------------------------------------------------
def test_sampler_is_a_prefix_and_estimates_the_region_probability(corridor):
    region = SafeSetRegion(corridor.value, 0.3)
    small = sample_region(corridor, region, 100, seed=11)
    large = sample_region(corridor, region, 5000, seed=11)
    assert torch.equal(small.initial.states, large.initial.states[:100])
    assert torch.equal(small.initial.true_types, large.initial.true_types[:100])
    initial, acceptance_rate, n_drawn = large  # unpacks as the brief's triple
    assert len(initial) == 5000 and initial.n_drawn == n_drawn
    assert n_drawn == large.n_blocks * PROPOSAL_BLOCK_SIZE
    assert acceptance_rate == large.n_accepted / n_drawn
    p = corridor.region_probability(0.3)  # P_0(Ω_δ) = 1 − δ
    assert abs(acceptance_rate - p) < 4 * np.sqrt(p * (1 - p) / n_drawn)
    assert bool(region.contains(initial.states).all())


def test_proposal_blocks_are_the_spawned_children_of_the_seed():
    children = np.random.SeedSequence(5).spawn(3)
    for block, child in enumerate(children):
        expected = np.random.default_rng(child).uniform(size=4)
        assert np.array_equal(proposal_generator(5, block).uniform(size=4), expected)


def test_jist_region_yields_only_states_with_trusted_inference(corridor):
    region = TrustedInferenceRegion(corridor.value, LEVEL, corridor.inference_score)
    sample = sample_region(corridor, region, 2000, seed=2)
    states = sample.initial.states
    assert bool((corridor.inference_score(states) >= 0).all())
    assert bool((corridor.value(states) >= LEVEL).all())
    p = corridor.region_probability(LEVEL, region="jist")  # (1 − δ)(1 − ε/b_max)
    assert abs(sample.acceptance_rate - p) < 4 * np.sqrt(p * (1 - p) / sample.n_drawn)


def test_too_rare_a_region_names_itself_and_its_rate(corridor):
    region = SafeSetRegion(corridor.value, 0.9999)
    with pytest.raises(RegionSamplingError, match=r"Ω_δ = \{V ≥ 0.9999\}.*acceptance rate"):
        sample_region(corridor, region, 1000, seed=0, max_draws=4 * PROPOSAL_BLOCK_SIZE)


# ---- NaN ------------------------------------------------------------------------------------------
def test_nan_value_or_score_is_not_in_the_region_and_is_counted(corridor):
    def value_nan_left(states):  # V NaN where x_o < 0
        V = corridor.value(states)
        return torch.where(states[..., 1] < 0, torch.full_like(V, float("nan")), V)

    def score_nan_right(states):  # h_L NaN where x_o > 3
        h = corridor.inference_score(states)
        return torch.where(states[..., 1] > 3, torch.full_like(h, float("nan")), h)

    states = torch.tensor([[-1.0, -1.0, 0.5, 0.5], [1.0, 1.0, 0.5, 0.5], [4.0, 4.0, 0.5, 0.5]])
    safe_set = SafeSetRegion(value_nan_left, 0.0).classify(states)
    assert safe_set.inside.tolist() == [False, True, True] and safe_set.n_nan == 1
    trusted = TrustedInferenceRegion(value_nan_left, 0.0, score_nan_right).classify(states)
    assert trusted.inside.tolist() == [False, True, False] and trusted.n_nan == 2
    assert trusted.nan_value.tolist() == [True, False, False] and trusted.nan_score.tolist() == [False, False, True]
    assert bool(SafeSetRegion(value_nan_left, 0.0).contains(states[1]))  # one z_0, deployment-time check

    with pytest.warns(RuntimeWarning, match="NaN"):
        sample = sample_region(corridor, SafeSetRegion(value_nan_left, 0.0), 500, seed=0)
    assert sample.n_nan > 0 and bool((sample.initial.states[:, 1] >= 0).all())


class _NaNMarginCorridor(CorridorScenario):
    """g is NaN once the ego passes x_e = 5 m (P_0 rejects such starts: NaN ≥ 0 is False)."""

    def margin(self, states, *, check=True):
        g = super().margin(states, check=check)
        return torch.where(states[..., 0] > 5.0, torch.full_like(g, float("nan")), g)


def test_nan_safety_score_raises_instead_of_counting():
    scenario = _NaNMarginCorridor(CorridorParameters(horizon_steps=12))
    safety_filter = SwitchFilter(scenario, scenario.value, scenario.fallback, level=LEVEL)
    with pytest.raises(FloatingPointError, match="NaN safety score"):
        verify(scenario, safety_filter, method="directcp", n_samples=2000, confidence=0.1, seed=0, progress=False)


# ---- bad inputs -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides, argument",
    [
        (dict(n_samples=0), "n_samples"),
        (dict(n_samples=-5), "n_samples"),
        (dict(n_samples=2.5), "n_samples"),
        (dict(n_samples=True), "n_samples"),
        (dict(confidence=0.0), "confidence"),
        (dict(confidence=1.0), "confidence"),
        (dict(confidence=float("nan")), "confidence"),
        (dict(method="montecarlo"), "method"),
        (dict(seed=-1), "seed"),
        (dict(shard_size=0), "shard_size"),
        (dict(horizon=0), "horizon"),
        (dict(level=float("inf")), "level"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(corridor, switch, overrides, argument):
    arguments = dict(method="directcp", n_samples=100, confidence=0.1, seed=0, progress=False)
    arguments.update(overrides)
    with pytest.raises(ValueError, match=rf"^{argument}\b"):
        verify(corridor, switch, **arguments)


class _CorridorWithoutScore(CorridorScenario):
    inference_score = None


def test_jist_without_an_inference_score_raises():
    scenario = _CorridorWithoutScore(CorridorParameters(horizon_steps=12))
    safety_filter = SwitchFilter(scenario, scenario.value, scenario.fallback, level=LEVEL)
    with pytest.raises(ValueError, match="inference_score"):
        verify(scenario, safety_filter, method="jist", n_samples=100, confidence=0.1, seed=0, progress=False)
    with pytest.raises(ValueError, match="inference_score"):
        region_for("jist", scenario.value, LEVEL)


def test_executor_without_submit_is_rejected(corridor, switch):
    with pytest.raises(TypeError, match="submit"):
        verify(corridor, switch, method="directcp", n_samples=100, confidence=0.1, seed=0, executor=object(),
               progress=False)


# ---- the 18-D scenario, with closed-form stand-ins ------------------------------------------------------
class _Brake:
    """π^shield stand-in: full braking, no steering."""

    def __init__(self, scenario):
        self.action = torch.stack([scenario.ego_control_low[0], torch.zeros(())])

    def __call__(self, states):
        return self.action.to(states.dtype).expand(states.shape[0], 2).clone()


def test_vehicle_pedestrian_pipeline_with_stand_ins():
    scenario = scenarios.get("vehicle_pedestrian")
    V = scenario.margin  # V := g, a closed-form stand-in for the shipped value network

    def h_L(states):  # h_L stand-in: trust inference when the belief is not split between the classes
        return (states[..., 7] - 0.5).abs() - 0.1

    safety_filter = SwitchFilter(scenario, V, _Brake(scenario), level=0.5)
    options = dict(n_samples=64, confidence=0.1, seed=0, horizon=4, opponent=NominalOpponent(scenario), shard_size=32,
                   progress=False)
    directcp = verify(scenario, safety_filter, method="directcp", **options).certificate
    jist = verify(scenario, safety_filter, method="jist", inference_score=h_L, **options).certificate
    assert directcp.n_samples == jist.n_samples == 64
    assert jist.acceptance_rate < directcp.acceptance_rate  # Ω_δ|h ⊂ Ω_δ
    assert directcp.scenario == "vehicle_pedestrian" and "switch filter" in directcp.filter


# ---- the command line -----------------------------------------------------------------------------------
def test_verify_command_prints_and_writes_the_certificate(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="toolbox")
    add_verify_command(parser.add_subparsers(dest="command", required=True))
    path = tmp_path / "certificate.json"
    args = parser.parse_args(["verify", "--scenario", "corridor", "--method", "jist", "--level", "0.2",
                              "--n-samples", "500", "--confidence", "0.1", "--seed", "4", "--json", str(path),
                              "--workers", "0", "--no-progress"])  # the default pool: the test at the end
    assert args.run(args) == 0
    written = Certificate.from_json(path)
    assert "JIST" in capsys.readouterr().out
    assert written.method == "jist" and written.n_samples == 500 and written.level == 0.2 and written.seed == 4
    with pytest.raises(SystemExit):
        parser.parse_args(["verify", "--method", "jist", "--level", "0.2", "--n-samples", "0", "--confidence", "0.1",
                           "--seed", "0"])


def test_verify_command_defaults_to_a_worker_per_core_with_the_same_certificate(tmp_path, monkeypatch):
    """``toolbox verify`` without ``--workers`` runs its shards on a pool of one process per available core, and its
    certificate is the in-process one (``--workers 0``) bit for bit, wall time aside."""
    import dataclasses

    import toolbox.conformal.cli as conformal_cli

    pools = []

    def recording_pool(workers):
        pools.append(workers)
        return spawn_pool(workers)

    from toolbox.pools import spawn_pool

    monkeypatch.setattr(conformal_cli, "available_cores", lambda: 2)
    monkeypatch.setattr(conformal_cli, "spawn_pool", recording_pool)
    parser = argparse.ArgumentParser(prog="toolbox")
    add_verify_command(parser.add_subparsers(dest="command", required=True))
    command = ["verify", "--scenario", "corridor", "--method", "jist", "--level", "0.2", "--n-samples", "60",
               "--confidence", "0.1", "--seed", "4", "--shard-size", "10", "--no-progress"]
    certificates = {}
    for name, extra in (("default", []), ("in process", ["--workers", "0"])):
        args = parser.parse_args(command + extra + ["--json", str(tmp_path / f"{name}.json")])
        assert args.run(args) == 0
        certificates[name] = dataclasses.replace(Certificate.from_json(tmp_path / f"{name}.json"), wall_time_s=0.0)
    assert pools == [2]  # the default made a pool of available_cores() workers; --workers 0 made none
    assert certificates["default"] == certificates["in process"]
