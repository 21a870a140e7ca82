"""Certificate: construction, validation, exact JSON round trip, regression comparison."""

import dataclasses
import json

import numpy as np
import pytest

import toolbox
from toolbox.conformal import Certificate, certify, violation_bound


def jist_certificate(**overrides):
    arguments = dict(
        seed=7,
        horizon=50,
        acceptance_rate=0.913,
        n_inference_failures=120,
        n_failures_with_inference_failure=101,
        wall_time_s=12.3,
        toolbox_version="0.1.0",
        scenario="pedestrian-18d",
        filter="switch, δ=0.1",
        opponent="adversarial",
    )
    arguments.update(overrides)
    return certify("jist", 0.1, 20000, 107, 1e-5, **arguments)


def test_certify_computes_violation_from_bound():
    certificate = jist_certificate()
    assert certificate.violation == violation_bound(20000, 107, 1e-5)
    assert round(100 * certificate.coverage, 2) == 99.21
    assert certificate.empirical_safe_rate == 1 - 107 / 20000
    assert certificate.n_solver_failures == 0


def test_certify_defaults_toolbox_version():
    certificate = certify(
        "directcp", 0.1, 20000, 438, 1e-5, seed=0, horizon=50, acceptance_rate=0.5,
        n_inference_failures=475, n_failures_with_inference_failure=338, wall_time_s=1.0,
    )
    assert certificate.toolbox_version == toolbox.__version__
    assert round(100 * certificate.coverage, 2) == 97.34


def test_certify_rejects_unknown_metadata():
    with pytest.raises(ValueError, match="unknown keys.*'seeed'"):
        jist_certificate(seeed=1)


def test_certify_rejects_missing_metadata():
    with pytest.raises(ValueError, match="missing.*'horizon'"):
        certify("jist", 0.1, 100, 1, 0.01, seed=0, acceptance_rate=1.0,
                n_inference_failures=0, n_failures_with_inference_failure=0,
                wall_time_s=0.0)


def test_method_is_case_insensitive_and_stored_lower_case():
    certificate = dataclasses.replace(jist_certificate(), method="JIST")
    assert certificate.method == "jist"
    assert certificate == jist_certificate()


def test_numpy_values_are_normalised_to_builtins():
    certificate = certify(
        "jist", np.float64(0.1), np.int64(20000), np.int64(107), 1e-5,
        seed=np.int64(7), horizon=50, acceptance_rate=np.float32(0.5),
        n_inference_failures=np.int32(120), n_failures_with_inference_failure=101,
        wall_time_s=12.3, toolbox_version="0.1.0",
    )
    values = certificate.to_dict().values()  # the identification fields: None and a tuple of floats by default
    assert all(type(value) in (int, float, str, type(None), tuple) for value in values)
    assert all(type(t) is float for value in values if isinstance(value, tuple) for t in value)
    assert Certificate.from_json(certificate.to_json()) == certificate


def test_json_round_trip_is_exact(tmp_path):
    certificate = jist_certificate(wall_time_s=0.1 + 0.2, acceptance_rate=1 / 3)
    assert Certificate.from_json(certificate.to_json()) == certificate
    path = tmp_path / "certificate.json"
    text = certificate.to_json(path)
    assert path.read_text(encoding="utf-8") == text + "\n"
    assert Certificate.from_json(path) == certificate
    assert Certificate.from_json(str(path)) == certificate
    restored = Certificate.from_json(path)
    assert restored.violation == certificate.violation  # same bits, not approx


def test_json_has_sorted_keys_and_indent():
    data = json.loads(jist_certificate().to_json())
    assert list(data) == sorted(data)
    assert jist_certificate().to_json().startswith('{\n  "acceptance_rate": 0.913,')


def test_dict_round_trip():
    certificate = jist_certificate()
    assert Certificate.from_dict(certificate.to_dict()) == certificate


def test_from_dict_rejects_unknown_keys():
    data = dict(jist_certificate().to_dict(), epsilon=0.1)
    with pytest.raises(ValueError, match="unknown Certificate keys \\['epsilon'\\]"):
        Certificate.from_dict(data)


def test_from_dict_rejects_missing_keys():
    data = jist_certificate().to_dict()
    del data["n_failures"]
    with pytest.raises(ValueError, match="missing Certificate keys \\['n_failures'\\]"):
        Certificate.from_dict(data)


def test_from_dict_fills_defaulted_fields():
    data = jist_certificate().to_dict()
    del data["n_solver_failures"], data["opponent"]
    certificate = Certificate.from_dict(data)
    assert certificate.n_solver_failures == 0 and certificate.opponent == ""


def test_from_json_rejects_non_objects(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(ValueError, match="JSON object"):
        Certificate.from_json(path)


def test_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        jist_certificate().n_failures = 0


@pytest.mark.parametrize(
    ("overrides", "argument"),
    [
        (dict(method="cp"), "method"),
        (dict(level=float("nan")), "level"),
        (dict(n_samples=0), "n_samples"),
        (dict(n_samples=100.0), "n_samples"),
        (dict(n_failures=20001), "n_failures"),
        (dict(n_failures=-1), "n_failures"),
        (dict(violation=1.5), "violation"),
        (dict(violation=-0.1), "violation"),
        (dict(violation=float("nan")), "violation"),
        (dict(confidence=0.0), "confidence"),
        (dict(confidence=1.0), "confidence"),
        (dict(acceptance_rate=1.2), "acceptance_rate"),
        (dict(horizon=0), "horizon"),
        (dict(seed=True), "seed"),
        (dict(wall_time_s=-1.0), "wall_time_s"),
        (dict(n_inference_failures=20001), "n_inference_failures"),
        (dict(n_solver_failures=-1), "n_solver_failures"),
        (dict(n_failures_with_inference_failure=108), "n_failures_with_inference_failure"),
        (dict(n_failures_with_inference_failure=121, n_failures=200),
         "n_failures_with_inference_failure"),
        (dict(n_failures_with_inference_failure=-1), "n_failures_with_inference_failure"),
        (dict(scenario=3), "scenario"),
    ],
)
def test_post_init_validation_names_the_argument(overrides, argument):
    with pytest.raises(ValueError, match=argument):
        dataclasses.replace(jist_certificate(), **overrides)


def test_counts_consistency_allows_the_boundary():
    certificate = dataclasses.replace(
        jist_certificate(), n_inference_failures=101, n_failures_with_inference_failure=101
    )
    assert certificate.n_failures_with_inference_failure == 101


def test_all_failures_certificate_has_zero_coverage():
    certificate = certify(
        "directcp", 0.0, 3, 3, 0.1, seed=0, horizon=1, acceptance_rate=1.0,
        n_inference_failures=0, n_failures_with_inference_failure=0, wall_time_s=0.0,
    )
    assert certificate.violation == 1.0 and certificate.coverage == 0.0


def test_readable_repr():
    text = repr(jist_certificate())
    assert text == (
        "Certificate(JIST, δ=0.10, N=20000, k=107, 1−ε=99.21 % at β=1e-05, "
        "acceptance 91.3 %, 101 failures with failed inference, 12.3 s)"
    )
    assert str(jist_certificate()) == text
    assert "δ=0.025" in repr(dataclasses.replace(jist_certificate(), level=0.025))
    assert "3 solver failures" in repr(dataclasses.replace(jist_certificate(), n_solver_failures=3))


def test_same_result_ignores_provenance_only():
    certificate = jist_certificate()
    rerun = dataclasses.replace(certificate, wall_time_s=99.0, toolbox_version="9.9.9")
    assert certificate.same_result_as(rerun)
    assert certificate != rerun
    for field, value in [("seed", 8), ("n_failures", 108), ("scenario", "other"),
                         ("violation", certificate.violation * (1 + 1e-15))]:
        changed = dataclasses.replace(certificate, **{field: value})
        assert not certificate.same_result_as(changed), field
        assert set(certificate.result_differences(changed)) == {field}


def test_same_result_as_rejects_non_certificates():
    with pytest.raises(TypeError, match="other must be a Certificate"):
        jist_certificate().same_result_as(jist_certificate().to_dict())
