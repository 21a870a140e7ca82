"""Issue 12, deliverables 3 and 8: `verify` returns one `Verification`, the certificate identifies what it
certifies, `verify` refuses a level or V other than the filter's, and the public names are consistent."""

import argparse
import copy
import dataclasses
import inspect
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from toolbox import conformal, scenarios
from toolbox.conformal import (
    IDENTITY_FIELDS,
    Certificate,
    SafeSetRegion,
    TrustedInferenceRegion,
    Verification,
    object_hash,
    sample_region,
    verify,
)
from toolbox.conformal.cli import add_verify_command
from toolbox.conformal.pytest_plugin import CertificateRegression
from toolbox.filters import Rejected, SwitchFilter, VerifiedFilter
from toolbox.networks.artifacts import network_hash
from toolbox.scenarios.corridor import CorridorParameters

LEVEL = 0.25  # exactly representable in float32 and float64
N = 120
OPTIONS = {"n_samples": N, "confidence": 0.05, "seed": 7, "progress": False}
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def corridor():
    torch.set_num_threads(1)
    return scenarios.get("corridor", parameters=CorridorParameters(horizon_steps=8))


@pytest.fixture(scope="module")
def switch(corridor):
    return SwitchFilter(corridor, corridor.value, corridor.fallback, level=LEVEL)


@pytest.fixture(scope="module")
def jist(corridor, switch):
    return verify(corridor, switch, method="jist", **OPTIONS)


@pytest.fixture(scope="module")
def directcp(corridor, switch):
    return verify(corridor, switch, method="directcp", **OPTIONS)


# ---- A: one frozen Verification -----------------------------------------------------------------------
def test_verify_returns_one_frozen_verification(jist, switch, corridor):
    assert isinstance(jist, Verification)
    assert {"certificate", "region", "initial_states", "rollouts"} <= {f.name for f in dataclasses.fields(jist)}
    assert isinstance(jist.certificate, Certificate)
    assert isinstance(jist.region, TrustedInferenceRegion)
    assert jist.region.level == jist.certificate.level == LEVEL and jist.region.method == "jist"
    assert jist.region.value is switch.value and jist.region.inference_score is corridor.inference_score
    assert jist.safety_filter is switch and jist.opponent is corridor.adversary
    assert len(jist.initial_states) == len(jist.rollouts) == N
    with pytest.raises(dataclasses.FrozenInstanceError):
        jist.certificate = None


def test_the_initial_states_are_the_rolled_out_ones(jist, directcp, corridor):
    """The states are the sampler's (depend only on (seed, N)), all in the region, in trial order."""
    again = sample_region(corridor, jist.region, N, OPTIONS["seed"], progress=False).initial
    assert torch.equal(jist.initial_states.states, again.states)
    assert torch.equal(jist.initial_states.true_types, again.true_types)
    assert bool(jist.region.contains(jist.initial_states.states).all())
    assert isinstance(directcp.region, SafeSetRegion)
    assert bool(directcp.region.contains(directcp.initial_states.states).all())
    assert directcp.certificate.n_failures == int(directcp.rollouts.unsafe.sum())


def test_counts_only_keeps_no_states(corridor, switch, directcp):
    light = verify(corridor, switch, method="directcp", keep_trials=False, **OPTIONS)
    assert light.initial_states is None and light.rollouts is None
    assert light.certificate.same_result_as(directcp.certificate)
    assert isinstance(light.region, SafeSetRegion)


def test_a_verification_is_not_its_certificate(jist):
    """No forwarding: the certificate's fields are read off ``verification.certificate``, and a Verification does
    not unpack as the old ``(certificate, rollouts)``."""
    with pytest.raises(AttributeError, match="violation"):
        jist.violation  # noqa: B018
    with pytest.raises(TypeError):
        certificate, rollouts = jist
    assert jist.certificate.same_result_as(jist)  # a Verification is accepted where a certificate is compared
    assert (jist.method, jist.level) == (jist.certificate.method, jist.certificate.level)


def test_the_old_keywords_are_rejected(corridor, switch):
    for old in (dict(return_rollouts=True), dict(n=N)):
        with pytest.raises(TypeError, match=next(iter(old))):
            verify(corridor, switch, method="jist", **old, **OPTIONS)


def test_from_verification_deploys_algorithm_2(jist, corridor, switch):
    guard = VerifiedFilter.from_verification(jist)
    assert guard.region is jist.region and guard.safety_filter is switch and guard.certificate is jist.certificate
    assert guard.verification is jist and guard.on_reject == "reject"
    states = corridor.sample_initial_states(256, np.random.default_rng(3)).states
    inside = jist.region.contains(states)
    assert bool(inside.any()) and bool((~inside).any())
    z_in, z_out = states[inside][0], states[~inside][0]
    u = corridor.task_policy(z_in[None])[0]
    assert torch.equal(guard(z_in, u).actions, switch(z_in, u).actions)
    guard.reset()
    with pytest.raises(Rejected):
        guard(z_out, corridor.task_policy(z_out[None])[0])
    fallback = SwitchFilter(corridor, corridor.value, corridor.fallback, level=0.0)
    layered = VerifiedFilter.from_verification(jist, fallback_filter=fallback)
    out = layered(z_out, corridor.task_policy(z_out[None])[0])
    assert layered.on_reject == "fallback" and bool(out.fell_back)
    with pytest.raises(ValueError, match="Verification"):
        VerifiedFilter.from_verification(jist.certificate)
    assert VerifiedFilter(jist, jist.region, switch).certificate is jist.certificate  # old style, unwrapped


def test_verified_filter_refuses_a_certificate_of_another_network(jist, corridor):
    other_value = copy.deepcopy(corridor.value)
    if not any(True for _ in other_value.parameters()):
        other_value = _ShiftedValue(corridor.value)
    region = TrustedInferenceRegion(other_value, LEVEL, corridor.inference_score)
    other = SwitchFilter(corridor, other_value, corridor.fallback, level=LEVEL)
    with pytest.raises(ValueError, match="value_hash"):
        VerifiedFilter(jist.certificate, region, other)


class _ShiftedValue(torch.nn.Module):
    """Another V (for closed-form values without weights): V − 0.01."""

    def __init__(self, value):
        super().__init__()
        self.inner = value
        self.shift = torch.nn.Parameter(torch.tensor(0.01, dtype=torch.float64), requires_grad=False)

    def forward(self, states):
        return self.inner(states) - self.shift.to(states.dtype)


# ---- B: what the certificate certifies -------------------------------------------------------------------
def test_the_certificate_identifies_what_it_certifies(jist, directcp, corridor, switch):
    c = jist.certificate
    assert c.level == LEVEL
    assert c.value_hash == object_hash(switch.value) and len(c.value_hash) == 64
    assert c.inference_score_hash == object_hash(corridor.inference_score) != ""
    assert c.opponent_hash == object_hash(corridor.adversary) != ""
    assert c.inference_threshold == 0.0
    assert c.bound_thresholds == tuple(switch.bound.thresholds) and c.bound_thresholds
    assert set(c.identifies()) == set(IDENTITY_FIELDS)
    d = directcp.certificate
    assert d.value_hash == c.value_hash and d.inference_score_hash == "" and d.inference_threshold is None
    # and it survives JSON
    assert Certificate.from_json(c.to_json()) == c


def test_object_hash_is_the_network_hash_for_networks_and_sees_content():
    sc = scenarios.get("corridor")
    net = torch.nn.Linear(3, 1)
    assert object_hash(net) == network_hash(net)
    twin = copy.deepcopy(net)
    assert object_hash(twin) == object_hash(net)
    with torch.no_grad():
        twin.bias += 1e-6
    assert object_hash(twin) != object_hash(net)
    assert object_hash(sc.value) != object_hash(sc.inference_score)
    assert object_hash(None) == ""


@pytest.mark.parametrize("pinned", sorted((ROOT / "tests" / "certificates").glob("test_shipped_certificate*.json"))
                         + sorted((ROOT / "examples" / "certificates").glob("*.json")))
def test_older_certificate_json_still_loads(pinned):
    data = json.loads(pinned.read_text(encoding="utf-8"))
    data.pop("provenance", None)
    for name in IDENTITY_FIELDS:  # as written before the identification fields existed
        data.pop(name, None)
    certificate = Certificate.from_dict(data)
    assert certificate.identifies() == {} and certificate.value_hash == "" and certificate.bound_thresholds == ()


def _regression(tmp_path, update=False):
    return CertificateRegression(test_path=tmp_path / "test_x.py", test_name="test_x", update=update,
                                 updated_paths=[])


def test_golden_without_identification_fields_still_passes(tmp_path, jist):
    golden = _regression(tmp_path).golden_path()
    golden.parent.mkdir()
    old = {k: v for k, v in jist.certificate.to_dict().items() if k not in IDENTITY_FIELDS}
    golden.write_text(json.dumps(old), encoding="utf-8")
    _regression(tmp_path).check(jist)  # a Verification is accepted too
    _regression(tmp_path, update=True).check(jist.certificate)
    assert json.loads(golden.read_text(encoding="utf-8")) == old  # unchanged numbers: the pin is left alone


def test_golden_with_identification_fields_compares_them(tmp_path, jist):
    golden = _regression(tmp_path).golden_path()
    golden.parent.mkdir()
    jist.certificate.to_json(golden)
    _regression(tmp_path).check(jist.certificate)
    tampered = dict(jist.certificate.to_dict(), value_hash="0" * 64)
    golden.write_text(json.dumps(tampered), encoding="utf-8")
    with pytest.raises(pytest.fail.Exception, match="value_hash"):
        _regression(tmp_path).check(jist.certificate)


# ---- C: verify certifies the filter's own region ------------------------------------------------------------
def test_verify_refuses_another_level(corridor, switch):
    with pytest.raises(ValueError, match=r"^level"):
        verify(corridor, switch, method="directcp", level=0.5, **OPTIONS)


def test_verify_refuses_another_value_network(corridor, switch):
    with pytest.raises(ValueError, match=r"^value"):
        verify(corridor, switch, method="directcp", value=_ShiftedValue(corridor.value), **OPTIONS)


def test_verify_accepts_the_filters_own_level_and_value(corridor, switch, directcp):
    same = verify(corridor, switch, method="directcp", level=np.float64(LEVEL), value=copy.deepcopy(switch.value),
                  **OPTIONS)
    assert same.certificate.same_result_as(directcp.certificate)


# ---- D: consistent names ---------------------------------------------------------------------------------
def test_n_is_not_an_alias_of_n_samples(corridor, switch):
    options = {k: v for k, v in OPTIONS.items() if k != "n_samples"}
    with pytest.raises(TypeError, match="'n'"):
        verify(corridor, switch, method="directcp", n=N, **options)
    for function, arguments in ((sample_region, (corridor, None)),
                                (conformal.rejection_rates, (corridor, corridor.value, corridor.inference_score, [0.1]))):
        with pytest.raises(TypeError, match="'n'"):
            function(*arguments, n=5, seed=0)


@pytest.mark.parametrize("level", [np.float64(LEVEL), np.float32(LEVEL), np.array(LEVEL), torch.tensor(LEVEL),
                                   torch.tensor(LEVEL, dtype=torch.float64)], ids=repr)
def test_levels_accept_numpy_and_torch_scalars(corridor, switch, directcp, level):
    assert SafeSetRegion(corridor.value, level).level == LEVEL
    assert TrustedInferenceRegion(corridor.value, level, corridor.inference_score).level == LEVEL
    assert Certificate.from_dict(dict(directcp.certificate.to_dict(), level=level)).level == LEVEL
    got = verify(corridor, switch, method="directcp", level=level, **OPTIONS)
    assert type(got.certificate.level) is float and got.certificate.same_result_as(directcp.certificate)


@pytest.mark.parametrize("level", [torch.tensor([LEVEL, LEVEL]), np.array([LEVEL]), True, "0.25", float("nan")],
                         ids=repr)
def test_levels_refuse_non_scalars(corridor, level):
    with pytest.raises(ValueError, match="level"):
        SafeSetRegion(corridor.value, level)


def test_progress_has_one_default_in_the_public_api():
    defaults = {}
    for name in conformal.__all__:
        thing = getattr(conformal, name)
        if inspect.isfunction(thing) and "progress" in inspect.signature(thing).parameters:
            defaults[name] = inspect.signature(thing).parameters["progress"].default
    from toolbox.conformal.shards import rollout_in_shards

    defaults["rollout_in_shards"] = inspect.signature(rollout_in_shards).parameters["progress"].default
    assert {"verify", "sample_region"} <= set(defaults)
    assert set(defaults.values()) == {True}, defaults


def test_one_name_for_n_and_beta_in_api_and_cli():
    for function in (conformal.verify, conformal.sweep_levels, conformal.directcp_certifier, conformal.rejection_rates,
                     conformal.sample_region, conformal.violation_bound, conformal.confidence_for):
        parameters = inspect.signature(function).parameters
        assert "n" not in parameters and "beta" not in parameters, function.__name__
    parser = argparse.ArgumentParser(prog="toolbox")
    verify_parser = add_verify_command(parser.add_subparsers(dest="command"))
    options = {s for action in verify_parser._actions for s in action.option_strings}
    assert {"--n-samples", "--confidence", "--level"} <= options
    help_text = verify_parser.format_help()
    assert "--n-samples N" in help_text and "--confidence BETA" in help_text


@pytest.mark.parametrize("old, new", [("--delta", "--level"), ("--n", "--n-samples"), ("--beta", "--confidence"),
                                      ("--n-sam", "--n-samples"), ("--conf", "--confidence")])
def test_old_and_abbreviated_cli_spellings_are_rejected(capsys, old, new):
    parser = argparse.ArgumentParser(prog="toolbox")
    add_verify_command(parser.add_subparsers(dest="command"))
    arguments = {"--method": "jist", "--level": "0.2", "--n-samples": "50", "--confidence": "0.1", "--seed": "1"}
    parsed = parser.parse_args(["verify", *(s for item in arguments.items() for s in item)])
    assert (parsed.level, parsed.n_samples, parsed.confidence) == (0.2, 50, 0.1)
    arguments[old] = arguments.pop(new)
    with pytest.raises(SystemExit):
        parser.parse_args(["verify", *(s for item in arguments.items() for s in item)])
    err = capsys.readouterr().err  # argparse names the missing option (or the one it does not know)
    assert "toolbox verify: error:" in err and (old in err or f"required: {new}" in err), err


def test_certify_command_uses_the_same_names(capsys):
    from toolbox.cli import main

    assert main(["certify", "--n-samples", "20000", "--k", "438", "--confidence", "1e-5"]) == 0
    assert "deprecated" not in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["certify", "--n", "20000", "--k", "438", "--beta", "1e-5"])


def test_notebook_03_imports_from_the_subpackages():
    notebook = json.loads((ROOT / "notebooks" / "03_your_own_system.ipynb").read_text(encoding="utf-8"))
    code = "\n".join("".join(cell["source"]) for cell in notebook["cells"] if cell["cell_type"] == "code")
    deep = re.findall(r"^\s*(?:from|import) (toolbox\.\w+\.\w+[\w.]*)", code, flags=re.MULTILINE)
    assert not deep, f"notebook 03 imports deep modules {deep}"
    for module, names in (("toolbox.conformal", ("Verification", "verify", "region_for", "sample_region")),
                          ("toolbox.filters", ("Switch", "VerifiedFilter", "Rejected")),
                          ("toolbox.dynamics", ("InteractionSystem", "velocity_particle")),
                          ("toolbox.symbolic", ("lower",)), ("toolbox.belief", ("BoxTypeHypotheses",))):
        package = __import__(module, fromlist=["_"])
        for name in names:
            assert name in package.__all__ and getattr(package, name) is not None, (module, name)
    assert "from_verification" in code and "return_rollouts" not in code
