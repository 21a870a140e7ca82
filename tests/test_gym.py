"""The gymnasium environment and the safety-filter wrapper (toolbox.deploy.gym).

The env is held to `toolbox.rollout.rollout` on the same starts (the same J, completion and inference
bookkeeping), the wrapper to the filter's own decisions, and both to gymnasium's `check_env`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

gymnasium = pytest.importorskip("gymnasium")  # the deploy extra, which CI installs (make install)

from gymnasium.utils.env_checker import check_env  # noqa: E402

from toolbox import scenarios  # noqa: E402
from toolbox.conformal import verify  # noqa: E402
from toolbox.deploy.gym import SafetyFilterWrapper, ScenarioEnv  # noqa: E402
from toolbox.deploy.identity import deployment_identity  # noqa: E402
from toolbox.filters import SwitchFilter, VerifiedFilter, make_filter  # noqa: E402
from toolbox.rollout import rollout  # noqa: E402
from toolbox.rollout.opponents import free_adversary  # noqa: E402
from toolbox.rollout.league import DeceiveThenStrike, ModelPredictiveSearch, NominalMember  # noqa: E402
from toolbox.scenarios import InitialStates  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("corridor", "vehicle_pedestrian")
# what check_env says of any env of this kind: not failures (an unbounded state, an unnormalised ego box, no
# registered spec, a wrapper)
BENIGN = ("minimum value is -infinity", "maximum value is infinity", "symmetric and normalized space",
          "Not able to test alternative render modes", "is different from the unwrapped version")


def _checked(env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if not any(b in str(w.message) for b in BENIGN)]
    assert not unexpected, unexpected


class _HalfValue(torch.nn.Module):
    """V(z) = (1 − |x_e − x_o|) / 2: another value function of the corridor."""

    def forward(self, states):
        return 0.5 * (1.0 - (states[..., 0] - states[..., 1]).abs())


def _task(sc):
    return lambda observation: sc.task_policy(torch.as_tensor(observation, dtype=sc.dtype)[None])[0].numpy()


def _play(env, policy, seed):
    """One episode; (the infos of every step, the start z_0 and θ*)."""
    _, info = env.reset(seed=seed)
    z0, theta = env.unwrapped.state, env.unwrapped.true_type
    infos, done = [], False
    while not done:
        _, _, terminated, truncated, info = env.step(policy(env.unwrapped.state.numpy()))
        infos.append(info)
        done = terminated or truncated
    return infos, z0, theta


@pytest.mark.parametrize("name", SCENARIOS + ("vehicle_pedestrian_noisy",))
def test_check_env_passes(name):
    sc = scenarios.get(name)
    _checked(ScenarioEnv(sc))
    # the noisy scenario's one-state CasADi path fails on its state layout (a filters bug, reported): batch numerics
    online = name != "vehicle_pedestrian_noisy"
    _checked(SafetyFilterWrapper(ScenarioEnv(sc), make_filter(sc, "switch", level=0.1, online=online)))


@pytest.mark.parametrize("name", SCENARIOS)
def test_spaces_follow_the_scenario(name):
    sc = scenarios.get(name)
    env = ScenarioEnv(sc)
    assert env.observation_space.shape == (sc.state_dim,) and env.observation_space.dtype == np.float32
    assert np.array_equal(env.action_space.low, sc.ego_control_low.numpy())
    assert np.array_equal(env.action_space.high, sc.ego_control_high.numpy())
    physical = slice(0, sc.physical_dim)
    assert np.isinf(env.observation_space.low[physical]).all()
    assert np.isfinite(env.observation_space.low[sc.physical_dim:]).all()  # every other component is a belief


@pytest.mark.parametrize("name", SCENARIOS)
def test_reset_seed_draws_from_p0_deterministically(name):
    sc = scenarios.get(name)
    env = ScenarioEnv(sc)
    first, info = env.reset(seed=7)
    again, info_again = env.reset(seed=7)
    assert np.array_equal(first, again) and info == info_again
    drawn = sc.sample_initial_states(1, np.random.default_rng(7))  # gymnasium seeds PCG64 as default_rng does
    assert np.array_equal(first, drawn.states[0].numpy()) and info["true_type"] == int(drawn.true_types[0])
    assert not np.array_equal(first, env.reset(seed=8)[0])
    env.reset(seed=7)
    follow_on = [env.reset()[0] for _ in range(3)]
    env.reset(seed=7)
    assert all(np.array_equal(a, env.reset()[0]) for a in follow_on)
    assert len({a.tobytes() for a in follow_on}) == 3


def test_episodes_are_deterministic():
    sc = scenarios.get("corridor")
    env = SafetyFilterWrapper(ScenarioEnv(sc), make_filter(sc, "switch", level=0.1))
    a, _, _ = _play(env, _task(sc), seed=3)
    b, _, _ = _play(env, _task(sc), seed=3)
    assert len(a) == len(b) and all(gymnasium.utils.env_checker.data_equivalence(x, y, exact=True)
                                    for x, y in zip(a, b))


def _matches_rollout(sc, flt, opponent, seeds) -> set[bool]:
    """Run to T (no stop at completion), each episode is the rollout's trial: same J, completion, inference,
    interventions. Returns the set of the episodes' failed flags."""
    env = ScenarioEnv(sc, opponent, terminate_on_completion=False, failure_penalty=0.0)
    if flt is not None:
        env = SafetyFilterWrapper(env, flt)
    outcomes: set[bool] = set()
    for seed in seeds:
        infos, z0, theta = _play(env, _task(sc), seed)
        start = InitialStates(z0[None], torch.tensor([theta]), 1)
        reference = rollout(sc, flt, env.unwrapped.opponent, start)  # one row: the numerics of one-state calls
        last = infos[-1]
        assert last["failed"] == bool(reference.unsafe[0])
        if not last["failed"]:  # ran to T: every quantity of the trial
            assert len(infos) == sc.horizon
            assert last["safety_score"] == float(reference.safety_score[0])
            assert last["inference_failed"] == bool(reference.inference_failed[0])
            assert last["task_completed"] == bool(reference.completed[0])
            if flt is not None:
                assert sum(i["filter_intervened"] for i in infos) == int(reference.interventions[0])
        else:  # stopped at the first g < 0: J so far is ≥ the rollout's min over [0, T]
            assert float(reference.safety_score[0]) <= last["safety_score"] < 0
        outcomes.add(last["failed"])
    return outcomes


# the seeds cover both branches: the corridor's task policy fails from every start unfiltered, the filter saves five
# of six; vehicle_pedestrian seed 2 fails unfiltered and is saved by 3 interventions, seed 1 is safe either way
@pytest.mark.parametrize("name, seeds", [("corridor", range(6)), ("vehicle_pedestrian", (1, 2))])
@pytest.mark.parametrize("filtered", [False, True])
def test_env_matches_rollout(name, seeds, filtered):
    sc = scenarios.get(name)
    flt = make_filter(sc, "switch", level=0.1) if filtered else None
    outcomes = _matches_rollout(sc, flt, "adversary", seeds)
    assert False in outcomes or (name, filtered) == ("corridor", False)  # the full comparison ran (see the seeds)


@pytest.mark.parametrize("member", ["nominal", "deceive_strike", "free_adversary"])
def test_env_matches_rollout_against_other_opponents(member):
    """League members and a free opponent (clipped to D, not projected into A*(x)) act in the env as in rollout."""
    sc = scenarios.get("corridor")
    flt = make_filter(sc, "switch", level=0.1)
    opponent = {"nominal": lambda: NominalMember(sc), "deceive_strike": lambda: DeceiveThenStrike(sc, flt),
                "free_adversary": lambda: free_adversary(sc, flt)}[member]()
    assert ScenarioEnv(sc, opponent).opponent_model == ("free" if member == "free_adversary" else "typed")
    _matches_rollout(sc, flt, opponent, range(4))


def test_reward_and_termination():
    sc = scenarios.get("corridor")
    env = ScenarioEnv(sc, "nominal", failure_penalty=5.0, completion_reward=2.0)
    z = torch.tensor([-0.45, -1.0, 0.95, 0.05])  # gap 0.55, calm: the nominal opponent stands still
    env.reset(options={"initial_state": z.numpy(), "true_type": 0})
    _, reward, terminated, truncated, info = env.step(np.array([1.0], dtype=np.float32))
    assert reward == pytest.approx(0.1) and not terminated and not truncated  # progress x_e: +0.1 m
    for _ in range(4):
        _, reward, terminated, truncated, info = env.step(np.array([1.0], dtype=np.float32))
    assert terminated and info["failed"] and info["g"] < 0  # gap 1.05 after the 5th step: g < 0
    assert reward == pytest.approx(0.1 - 5.0, abs=1e-5)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([1.0], dtype=np.float32))
    z = torch.tensor([0.95, 0.5, 0.95, 0.05])  # x_e ≥ 1 after one step: completion ends the episode
    env.reset(options={"initial_state": z.numpy(), "true_type": 0})
    _, reward, terminated, truncated, info = env.step(np.array([1.0], dtype=np.float32))
    assert terminated and info["task_completed"] and not info["failed"]
    assert reward == pytest.approx(0.1 + 2.0, abs=1e-5)


def test_truncated_at_the_horizon():
    sc = scenarios.get("corridor")
    env = ScenarioEnv(sc, "nominal", horizon=3)
    env.reset(options={"initial_state": np.array([0.0, 0.0, 0.95, 0.05]), "true_type": 0})
    flags = [env.step(np.zeros(1, dtype=np.float32))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_wrapper_intervenes_when_the_task_action_is_unsafe():
    sc = scenarios.get("corridor")
    flt = make_filter(sc, "switch", level=0.1)
    env = SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), flt)
    task = np.array([1.0], dtype=np.float32)
    # gap 0.85, rogue plausible (b = 0.2 ≥ ε = 0.1, Û = [−2, 2]): +1 could end at gap 1.15, V < δ → π^shield
    unsafe = np.array([0.85, 0.0, 0.8, 0.2])
    env.reset(options={"initial_state": unsafe, "true_type": 0})
    z = env.unwrapped.state
    observation, _, _, _, info = env.step(task)
    expected = flt.filter(z, torch.as_tensor(task))
    assert info["filter_intervened"] and info["filter_status"] == "FALLBACK"
    assert np.array_equal(info["filter_action"], expected.actions.numpy()) and info["filter_action"][0] == -1.0
    u_o = torch.as_tensor(info["opponent_action"])[None]
    applied = sc.step(z[None], torch.as_tensor(info["filter_action"])[None], u_o)[0]
    assert np.array_equal(observation, applied.numpy())  # the env applied the filtered action
    # gap 0, only calm plausible (Û = [−0.5, 0.5]): +1 keeps V ≥ 0.85, the task action passes
    env.reset(options={"initial_state": np.array([0.0, 0.0, 0.95, 0.05]), "true_type": 0})
    _, _, _, _, info = env.step(task)
    assert not info["filter_intervened"] and info["filter_status"] == "TASK"
    assert np.array_equal(info["filter_action"], task) and np.array_equal(info["task_action"], task)


@pytest.fixture(scope="module")
def corridor_verification():
    sc = scenarios.get("corridor")
    flt = make_filter(sc, "switch", level=0.1)
    return verify(sc, flt, method="directcp", n_samples=200, confidence=1e-3, seed=0, progress=False)


def test_wrapper_accepts_the_certified_filter(corridor_verification):
    sc = scenarios.get("corridor")
    flt = corridor_verification.safety_filter
    for certificate in (corridor_verification, corridor_verification.certificate):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the corridor's one-state calls run the certified numerics
            SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), flt, certificate=certificate)
    # a filter built the same way is the same filter: identities are content hashes, not object identity
    twin = make_filter(sc, "switch", level=0.1)
    assert deployment_identity(twin, opponent=sc.adversary, scenario=sc) == deployment_identity(
        flt, opponent=sc.adversary, scenario=sc)
    SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), twin, certificate=corridor_verification)
    other_numerics = dataclasses.replace(corridor_verification.certificate, dtype="float64")
    with pytest.warns(UserWarning, match=r"computed on torch-batched \(float64\).*run torch-batched \(float32\)"):
        SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), twin, certificate=other_numerics)


@pytest.mark.filterwarnings("ignore:the certificate was computed on:UserWarning")
def test_wrapper_refuses_another_identity(corridor_verification):
    sc = scenarios.get("corridor")
    certificate = corridor_verification.certificate

    def refused(flt, *, opponent="adversary", cert=certificate, field):
        with pytest.raises(ValueError, match=field) as raised:
            SafetyFilterWrapper(ScenarioEnv(sc, opponent), flt, certificate=cert)
        message = str(raised.value)
        assert "filter {" in message and "certificate {" in message  # both identities are named
        return message

    message = refused(make_filter(sc, "switch", level=0.2), field="level")
    assert "level: 0.2" in message and "level: 0.1" in message
    other_v = SwitchFilter(sc, _HalfValue(), sc.fallback, level=0.1)
    refused(other_v, field="value_hash")
    refused(make_filter(sc, "switch", level=0.1, bound=sc.inferred_bound(thresholds=(0.2,))),
            field="bound_thresholds")
    refused(make_filter(sc, "switch", level=0.1), opponent="nominal", field="opponent_hash")
    refused(make_filter(sc, "switch", level=0.1), opponent=NominalMember(sc, opponent_model="free"),
            field="opponent_model")
    refused(make_filter(sc, "switch", level=0.1), cert=dataclasses.replace(certificate, scenario="elsewhere"),
            field="scenario")
    # the opponent check can be left out (e.g. to attack the certified filter with another opponent)
    SafetyFilterWrapper(ScenarioEnv(sc, "nominal"), make_filter(sc, "switch", level=0.1), certificate=certificate,
                        check_opponent=False)


def test_wrapper_deploys_a_verified_filter(corridor_verification):
    sc = scenarios.get("corridor")
    guard = VerifiedFilter.from_verification(corridor_verification, numerics="ignore", raise_on_reject=True)
    env = SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), guard)  # checked against the guard's own certificate
    inside = np.array([0.0, 0.0, 0.95, 0.05])  # V = 1 ≥ δ: in Ω_δ
    _, info = env.reset(options={"initial_state": inside, "true_type": 0})
    assert info["verified_action"] == "filter"
    _, _, _, _, info = env.step(np.ones(1, dtype=np.float32))
    assert info["filter_status"] == "TASK"
    outside = np.array([0.95, 0.0, 0.95, 0.05])  # V = 0.05 < δ: not certified
    _, info = env.reset(options={"initial_state": outside, "true_type": 0})
    assert info["verified_action"] == "reject"
    from toolbox.filters.verified import Rejected

    with pytest.raises(Rejected):
        env.step(np.ones(1, dtype=np.float32))
    quiet = VerifiedFilter.from_verification(corridor_verification, numerics="ignore", raise_on_reject=False)
    env = SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), quiet)
    env.reset(options={"initial_state": outside, "true_type": 0})
    with pytest.raises(Rejected, match="no action"):  # NaN is never applied
        env.step(np.ones(1, dtype=np.float32))
    other = VerifiedFilter(dataclasses.replace(corridor_verification.certificate, bound_thresholds=(0.3,)),
                           corridor_verification.region, corridor_verification.safety_filter, numerics="ignore")
    with pytest.raises(ValueError, match="bound_thresholds"):
        SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), other)


def test_bad_input_is_refused():
    sc = scenarios.get("corridor")
    env = ScenarioEnv(sc)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(1,\)"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="action contains NaN"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="opponent must be one of"):
        ScenarioEnv(sc, "greedy")
    with pytest.raises(ValueError, match="state feedback"):
        ScenarioEnv(sc, ModelPredictiveSearch(sc, plans=9))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="horizon"):
            ScenarioEnv(sc, horizon=bad)
    with pytest.raises(ValueError, match="failure_penalty"):
        ScenarioEnv(sc, failure_penalty=float("nan"))
    with pytest.raises(ValueError, match="options must hold both"):
        env.reset(options={"initial_state": np.zeros(4)})
    with pytest.raises(ValueError, match="must be safe"):
        env.reset(options={"initial_state": np.array([2.0, 0.0, 0.9, 0.1]), "true_type": 0})
    with pytest.raises(ValueError, match="belief"):
        env.reset(options={"initial_state": np.array([0.0, 0.0, 0.5, 0.1]), "true_type": 0})
    with pytest.raises(ValueError, match="true_type"):
        env.reset(options={"initial_state": np.array([0.0, 0.0, 0.9, 0.1]), "true_type": 2})
    with pytest.raises(ValueError, match="ScenarioEnv"):
        SafetyFilterWrapper(gymnasium.make("CartPole-v1"), make_filter(sc, "switch", level=0.1))
    with pytest.raises(ValueError, match="scenario 'vehicle_pedestrian'|state_dim"):
        SafetyFilterWrapper(env, make_filter(scenarios.get("vehicle_pedestrian"), "switch", level=0.1))
    with pytest.raises(ValueError, match="certificate must be"):
        SafetyFilterWrapper(env, make_filter(sc, "switch", level=0.1), certificate="cert.json")


def test_gymnasium_stays_optional():
    """Without gymnasium, toolbox and toolbox.deploy import, and toolbox.deploy.gym names the extra."""
    code = ("import sys; sys.modules['gymnasium'] = None\n"
            "import toolbox, toolbox.deploy, toolbox.filters\n"
            "try:\n"
            "    import toolbox.deploy.gym\n"
            "except ImportError as error:\n"
            "    print('IMPORT ERROR:', error)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "IMPORT ERROR:" in done.stdout and "toolbox[deploy]" in done.stdout


def test_example():
    """examples/gym_safety_wrapper.py at its smoke size: fewer failures with the wrapper than without."""
    spec = importlib.util.spec_from_file_location("gym_safety_wrapper", ROOT / "examples" / "gym_safety_wrapper.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    results = module.main(module.SMOKE_EPISODES)
    unfiltered, filtered = results["unfiltered"], results["filtered"]
    assert unfiltered["episodes"] == filtered["episodes"] == module.SMOKE_EPISODES
    assert filtered["failures"] < unfiltered["failures"]
    assert unfiltered["intervention_rate"] == 0 < filtered["intervention_rate"]
