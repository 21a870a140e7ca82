"""Generated C code of the switch filter: it compiles, decides as the certified Python filter, and refuses
another certificate's identity."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal.certificate import certify
from toolbox.deploy.casadi_filter import casadi_switch
from toolbox.deploy.cli import add_export_parser, run_export
from toolbox.deploy.codegen import ExportIdentity, export_switch, load_compiled
from toolbox.filters import FilterStatus, make_filter
from toolbox.identity import object_hash

LEVEL = 0.1
NEAR_LEVEL = 1e-6   # states whose worst case is this close to δ are excluded (float32 vs float64 rounding)
NEAR_TIE = 1e-5     # a fallback disagreement must be a near-tie of two candidates (gap below this)
ACTION_TOLERANCE = 1e-4  # the fallback network's action in float32 (certified) vs float64 (exported)


def _certificate(sc, flt, **changes):
    fields = dict(seed=0, horizon=sc.horizon, acceptance_rate=0.9, n_inference_failures=0,
                  n_failures_with_inference_failure=0, wall_time_s=1.0, toolbox_version="test", scenario=sc.name,
                  filter=flt.describe(), value_hash=object_hash(flt.value), opponent_hash=object_hash(sc.adversary),
                  bound_thresholds=tuple(flt.bound.thresholds), backend="torch-batched", dtype="float32")
    certificate = certify("directcp", LEVEL, 600, 1, 1e-3, **fields)
    return dataclasses.replace(certificate, **changes) if changes else certificate


@pytest.fixture(scope="module")
def vehicle_pedestrian():
    sc = scenarios.get("vehicle_pedestrian")
    return sc, make_filter(sc, "switch", level=LEVEL)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, vehicle_pedestrian):
    sc, flt = vehicle_pedestrian
    out = tmp_path_factory.mktemp("export_vp")
    certificate = _certificate(sc, flt)
    identity = export_switch(flt, out, certificate=certificate)
    return out, certificate, identity, load_compiled(out, certificate=certificate)


def _inputs(sc, n: int, seed: int, *, random_fraction: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """n P_0 states, the first (1 − random_fraction) with the task action, the rest with a random action in
    1.2× the control box (to exercise the fallback and the clip)."""
    states = sc.sample_initial_states(n, seed).states
    rng = np.random.default_rng(seed)
    low, high = sc.ego_control_low.numpy(), sc.ego_control_high.numpy()
    random = torch.as_tensor(rng.uniform(1.2 * low - 0.1, 1.2 * high + 0.1, size=(n, low.size)), dtype=sc.dtype)
    task = sc.task_policy(states)
    half = n - int(round(random_fraction * n))
    return states, torch.cat([task[:half], random[half:]])


def agreement(compiled_or_function, flt, states, task_actions, *, fallback_gap=None) -> dict:
    """Compare exported decisions with ``flt.filter`` (the certified numerics of ``flt``'s scenario).

    Returns counts: compared, near_level (excluded), status_mismatch, action_mismatch, near_ties (action
    mismatches explained by a near-tie of two fallback candidates), statuses (of the compared rows).
    """
    if hasattr(compiled_or_function, "decide_batch"):
        u, status, worst = compiled_or_function.decide_batch(states, task_actions)
    else:
        u, status, worst = compiled_or_function(states, task_actions)
    with torch.no_grad():
        reference = flt.filter(states, task_actions)
    ref_status, ref_u = reference.status.numpy().astype(np.int64), reference.actions.to(torch.float64).numpy()
    near = np.abs(worst - flt.level) <= NEAR_LEVEL
    status_mismatch = (status != ref_status) & ~near
    action_mismatch = (np.abs(u - ref_u).max(axis=1) > ACTION_TOLERANCE) & ~near & ~status_mismatch
    near_ties = 0
    overridden = ~np.isin(ref_status, [int(FilterStatus.TASK), int(FilterStatus.TASK_CLIPPED)])
    for row in np.flatnonzero(action_mismatch & overridden):  # only π^shield's choice can be a near-tie
        if fallback_gap is not None and fallback_gap(states[row]) < NEAR_TIE:
            near_ties += 1
    return {"compared": int((~near).sum()), "near_level": int(near.sum()),
            "status_mismatch": int(status_mismatch.sum()), "action_mismatch": int(action_mismatch.sum()),
            "near_ties": near_ties, "statuses": np.bincount(status[~near], minlength=9).tolist()}


def _gap(flt):
    functions = casadi_switch(flt)
    return lambda z: float(functions.fallback(z.to(torch.float64).numpy())[3])


def _check(counts: dict) -> None:
    assert counts["status_mismatch"] == 0, counts
    assert counts["action_mismatch"] == counts["near_ties"], counts  # every other disagreement is a near-tie


def test_compiled_decisions_equal_the_certified_filter(vehicle_pedestrian, exported):
    sc, flt = vehicle_pedestrian
    compiled = exported[3]
    states, task_actions = _inputs(sc, 2000, seed=1)
    counts = agreement(compiled, flt, states, task_actions, fallback_gap=_gap(flt))
    _check(counts)
    statuses = counts["statuses"]
    assert statuses[FilterStatus.TASK] > 0 and statuses[FilterStatus.FALLBACK] > 0
    assert statuses[FilterStatus.TASK_CLIPPED] > 0


def test_compiled_decisions_equal_a_float64_copy(exported):
    sc64 = scenarios.get("vehicle_pedestrian", dtype=torch.float64)
    flt64 = make_filter(sc64, "switch", level=LEVEL)
    states, task_actions = _inputs(sc64, 2000, seed=2)
    counts = agreement(exported[3], flt64, states, task_actions, fallback_gap=_gap(flt64))
    _check(counts)


@pytest.mark.slow
@pytest.mark.parametrize("numerics", ["certified", "float64"])
def test_compiled_decisions_on_1e5_states(vehicle_pedestrian, exported, numerics):
    """10^5 P_0 states with the task action, against the certified filter as it is (float32) and against a
    float64 copy of the scenario: the issue's target; minutes on 2 cores each."""
    sc, flt = vehicle_pedestrian
    if numerics == "float64":
        sc = scenarios.get("vehicle_pedestrian", dtype=torch.float64)
        flt = make_filter(sc, "switch", level=LEVEL)
    states, task_actions = _inputs(sc, 100_000, seed=3, random_fraction=0.0)
    counts = agreement(exported[3], flt, states, task_actions, fallback_gap=_gap(flt))
    print(f"agreement on 1e5 states ({numerics}):", json.dumps(counts))
    _check(counts)


def test_the_compiled_decision_can_disagree(vehicle_pedestrian, exported):
    """The comparison is not vacuous: the same code exported at another δ disagrees with the filter."""
    sc, flt = vehicle_pedestrian
    states, task_actions = _inputs(sc, 400, seed=4)
    u, status, worst = exported[3].decide_batch(states, task_actions)
    other = make_filter(sc, "switch", level=0.5)
    with torch.no_grad():
        reference = other.filter(states, task_actions).status.numpy()
    assert (reference != status).sum() > 0


def test_header_embeds_the_certificate_identity(exported):
    out, certificate, identity, compiled = exported
    header = (out / "toolbox_switch.h").read_text()
    assert f'#define TOOLBOX_SWITCH_VALUE_HASH "{certificate.value_hash}"' in header
    assert f'#define TOOLBOX_SWITCH_OPPONENT_HASH "{certificate.opponent_hash}"' in header
    assert '#define TOOLBOX_SWITCH_LEVEL "0.1"' in header
    assert "const char* toolbox_switch_identity(void);" in header
    assert compiled.identity == identity
    assert ExportIdentity.from_json(json.dumps(json.loads((out / "identity.json").read_text()))) == identity
    assert identity.backend == "torch-batched" and identity.dtype == "float32"
    assert identity.certificate_sha256 and identity.bound_thresholds == tuple(certificate.bound_thresholds)


def test_another_certificate_is_refused_naming_both(vehicle_pedestrian, exported):
    sc, flt = vehicle_pedestrian
    out, certificate = exported[0], exported[1]
    other = _certificate(sc, flt, value_hash="0" * 64)
    with pytest.raises(ValueError, match="value_hash") as error:
        load_compiled(out, certificate=other)
    assert certificate.value_hash in str(error.value) and "0" * 64 in str(error.value)
    with pytest.raises(ValueError, match="level"):
        load_compiled(out, certificate=_certificate(sc, flt, level=0.2))
    with pytest.raises(ValueError, match="opponent_hash"):
        load_compiled(out, certificate=_certificate(sc, flt, opponent_hash="1" * 64))
    path = out / "cert.json"
    certificate.to_json(path)
    assert load_compiled(out, certificate=path).identity == exported[2]  # a path to the JSON works too


def test_export_refuses_a_certificate_about_another_filter(tmp_path, vehicle_pedestrian):
    sc, flt = vehicle_pedestrian
    with pytest.raises(ValueError, match="value_hash"):
        export_switch(flt, tmp_path, certificate=_certificate(sc, flt, value_hash="2" * 64))
    with pytest.raises(ValueError, match="bound_thresholds"):
        export_switch(flt, tmp_path, certificate=_certificate(sc, flt, bound_thresholds=(0.3, 0.05)))


def test_bad_inputs_raise(exported):
    compiled = exported[3]
    with pytest.raises(ValueError, match=r"z must have shape \(18,\)"):
        compiled.decide(np.zeros(17), np.zeros(2))
    with pytest.raises(ValueError, match="u_task contains NaN"):
        compiled.decide(np.zeros(18), np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="as many rows"):
        compiled.decide_batch(np.zeros((3, 18)), np.zeros((2, 2)))
    with pytest.raises(FileNotFoundError, match="no exported switch filter"):
        load_compiled(exported[0] / "missing")


def test_unsupported_filters_are_refused():
    noisy = scenarios.get("vehicle_pedestrian_noisy")
    with pytest.raises(ValueError, match="information view"):
        casadi_switch(make_filter(noisy, "switch", level=LEVEL))
    sc = scenarios.get("vehicle_pedestrian")
    with pytest.raises(ValueError, match="only a SwitchFilter"):
        casadi_switch(make_filter(sc, "qp", level=LEVEL))
    with pytest.raises(ValueError, match="refine_steps"):
        casadi_switch(make_filter(sc, "switch", level=LEVEL, refine_steps=2))


def test_corridor_exports_and_agrees(tmp_path):
    """The corridor (closed-form V and π^shield, one type family, the default E(z) grid)."""
    sc = scenarios.get("corridor")
    flt = make_filter(sc, "switch", level=LEVEL)
    export_switch(flt, tmp_path)
    compiled = load_compiled(tmp_path)
    states, task_actions = _inputs(sc, 4000, seed=5)
    counts = agreement(compiled, flt, states, task_actions, fallback_gap=_gap(flt))
    _check(counts)
    assert counts["statuses"][FilterStatus.FALLBACK] > 0 and counts["statuses"][FilterStatus.TASK] > 0
    sc64 = scenarios.get("corridor", dtype=torch.float64)
    flt64 = make_filter(sc64, "switch", level=LEVEL)
    states, task_actions = _inputs(sc64, 4000, seed=6)
    _check(agreement(compiled, flt64, states, task_actions, fallback_gap=_gap(flt64)))


def test_cli_export(tmp_path, capsys):
    import argparse

    parser = argparse.ArgumentParser()
    add_export_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["export", "--scenario", "corridor", "--level", "0.2", "--out", str(tmp_path),
                              "--compile"])
    assert run_export(args) == 0
    printed = capsys.readouterr().out
    assert "toolbox_switch.h" in printed and '"level":0.2' in printed and "compiled:" in printed
    assert json.loads((tmp_path / "identity.json").read_text())["scenario"] == "corridor"


def test_the_loop_order_patch_is_bit_identical(tmp_path, vehicle_pedestrian):
    """MTIMES_PATCH reorders CasADi's dense product loops; V's MLP in C gives the same bits either way (and
    as CasADi's own evaluation) on 200 inputs."""
    import ctypes
    import subprocess

    import casadi as ca

    from toolbox.deploy.codegen import DEFAULT_CFLAGS, MTIMES_PATCH
    from toolbox.networks import mlp_to_casadi

    sc = vehicle_pedestrian[0]
    mlp = mlp_to_casadi(sc.value.body, name="value_mlp")
    generator = ca.CodeGenerator("value_mlp.c", {"casadi_int": "long long int"})
    generator.add(mlp)
    generator.generate(str(tmp_path) + "/")
    source = (tmp_path / "value_mlp.c").read_text()
    assert MTIMES_PATCH[0] in source
    xs = np.random.default_rng(0).uniform(-3, 3, size=(200, mlp.nnz_in(0)))
    results = []
    for tag, text in (("casadi", source), ("patched", source.replace(*MTIMES_PATCH))):
        (tmp_path / f"{tag}.c").write_text(text)
        subprocess.run(["cc", *DEFAULT_CFLAGS, "-shared", "-fPIC", str(tmp_path / f"{tag}.c"), "-o",
                        str(tmp_path / f"{tag}.so"), "-lm"], check=True)
        call = ctypes.CDLL(str(tmp_path / f"{tag}.so")).value_mlp
        call.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        iw, w, out = np.zeros(max(mlp.sz_iw(), 1), dtype=np.int64), np.zeros(max(mlp.sz_w(), 1)), np.zeros(1)
        values = []
        for x in xs:
            x = np.ascontiguousarray(x)
            call((ctypes.c_void_p * 1)(x.ctypes.data), (ctypes.c_void_p * 1)(out.ctypes.data), iw.ctypes.data,
                 w.ctypes.data, 0)
            values.append(out[0])
        results.append(np.array(values))
    assert np.array_equal(results[0], results[1])
    assert np.array_equal(results[1], np.asarray(mlp.map(200)(xs.T)).ravel())
