"""Every example script runs on the public API, and its results are pinned.

The certificates of the examples are compared with golden files in ``examples/certificates/`` by
the toolbox's ``certificate_regression`` fixture (with the content hashes of the shipped networks),
and each is re-derived from its (N, k, β) here, so a wrong certificate, a changed filter or a
re-shipped network fails. After an intended change: ``pytest examples/ --update-certificates``
(or the one command in ``tests/test_shipped_certificates.py``, which updates every golden).
"""

import importlib.util
import math
import re
import sys
from pathlib import Path

from toolbox import scenarios
from toolbox.conformal import violation_bound
from toolbox.networks.artifacts import network_hash

HERE = Path(__file__).parent  # that the examples use the current names is tests/test_docs_api.py's check
SHIPPED = ("value", "fallback", "adversary", "inference_score", "physical_value", "physical_fallback")


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _shipped_hashes() -> dict:
    sc = scenarios.get("vehicle_pedestrian")
    return {name: network_hash(getattr(sc, name)) for name in SHIPPED}


def _check_consistent(certificate, n: int, confidence: float) -> None:
    """What a certificate must satisfy whatever the networks: its ε is the exact bound of its own (N, k, β)."""
    assert certificate.n_samples == n and certificate.confidence == confidence
    assert certificate.violation == violation_bound(n, certificate.n_failures, confidence)
    assert certificate.coverage < certificate.empirical_safe_rate  # 1 − ε < 1 − k/N at β < 1/2
    assert certificate.n_failures_with_inference_failure <= min(certificate.n_failures,
                                                                certificate.n_inference_failures)
    assert 0 < certificate.acceptance_rate <= 1


def test_quickstart(certificate_regression):
    certs = _load("quickstart").main(n_samples=200)
    assert set(certs) == {"directcp", "jist"}
    hashes = _shipped_hashes()
    for method, c in certs.items():
        _check_consistent(c, 200, 1e-3)
        assert c.method == method and c.level == 0.1
        certificate_regression.check(c, name=f"quickstart_{method}", provenance=hashes)
    assert certs["jist"].acceptance_rate <= certs["directcp"].acceptance_rate + 1e-12  # Ω_δ|h ⊂ Ω_δ, same proposals


def test_script_filter_variants(certificate_regression):
    results = _load("script_filter_variants").main(n_samples=100)
    assert len(results) == 5
    hashes = _shipped_hashes()
    for name, c in results.items():
        _check_consistent(c, 100, 1e-3)
        stem = "variant_" + re.sub(r"[^A-Za-z0-9]+", "_", name.replace("δ", "delta").replace("ε", "eps")).strip("_")
        certificate_regression.check(c, name=stem, provenance=hashes)


def test_tune_task_policy_through_qp():
    # main() asserts that every trial stays safe and that the task loss falls below 0.7 × its start
    loss = _load("tune_task_policy_through_qp").main()
    assert math.isfinite(loss) and loss > 0
