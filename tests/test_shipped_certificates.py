"""The shipped networks' certificates, pinned: re-shipping networks or changing a filter fails these tests.

Each test certifies a shipped filter (switch or QP, δ = 0.1) with DirectCP or JIST at a small N
and compares it, through the toolbox's own ``certificate_regression`` fixture, with a golden file in
``tests/certificates/``. The goldens also pin the content hash (`network_hash`) of every shipped
network, so swapping a network fails even where its certificate happens to match. A cheap first
test compares the hashes alone, without rollouts.

After an intended change (new networks shipped, a new default fallback, filter internals), check the
new numbers and rewrite every golden with ONE command, from the repository root::

    .venv/bin/python -m pytest tests/test_shipped_certificates.py examples/ -p no:cacheprovider \
        --update-certificates

(add ``-n 0`` when pytest-xdist is installed), then commit the changed ``*/certificates/*.json``.
"""

import json
from pathlib import Path

import pytest
import torch

import toolbox as tb
from toolbox.networks.artifacts import network_hash

SHIPPED = ("value", "fallback", "adversary", "inference_score", "physical_value", "physical_fallback")
LEVEL = 0.1
BETA = 1e-3
SEED = 0
N = {"switch": 600, "qp": 200}  # small N (runtime); the QP filter is about 4× slower per rollout
HASHES_GOLDEN = Path(__file__).parent / "certificates" / "shipped_networks.json"


@pytest.fixture(scope="module")
def scenario():
    torch.set_num_threads(1)
    return tb.scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def shipped_hashes(scenario):
    return {name: network_hash(getattr(scenario, name)) for name in SHIPPED}


def test_shipped_networks_are_the_pinned_ones(shipped_hashes, request):
    """Fast: the content hashes of the shipped networks against the golden (no rollouts)."""
    if request.config.getoption("--update-certificates"):
        HASHES_GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        HASHES_GOLDEN.write_text(json.dumps(shipped_hashes, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        return
    assert HASHES_GOLDEN.exists(), f"no golden {HASHES_GOLDEN}; run pytest with --update-certificates"
    pinned = json.loads(HASHES_GOLDEN.read_text(encoding="utf-8"))
    changed = {k: (pinned.get(k), shipped_hashes.get(k)) for k in set(pinned) | set(shipped_hashes)
               if pinned.get(k) != shipped_hashes.get(k)}
    assert not changed, (f"shipped networks changed since {HASHES_GOLDEN} was written: {sorted(changed)}; check the "
                         f"certificates and run pytest with --update-certificates")


def test_network_hash_sees_a_single_weight(scenario):
    """The hash is of the content: one perturbed weight changes it, a copy does not."""
    import copy

    value = scenario.value
    twin = copy.deepcopy(value)
    assert network_hash(twin) == network_hash(value)
    with torch.no_grad():
        next(twin.parameters()).view(-1)[0] += 1e-6
    assert network_hash(twin) != network_hash(value)


@pytest.mark.parametrize("method", ["directcp", "jist"])
@pytest.mark.parametrize("filter_name", ["switch", "qp"])
def test_shipped_certificate(certificate_regression, scenario, shipped_hashes, filter_name, method):
    safety_filter = tb.filters.make_filter(scenario, filter_name, level=LEVEL)
    certificate = tb.conformal.verify(scenario, safety_filter, method=method, n_samples=N[filter_name],
                                      confidence=BETA, seed=SEED, progress=False).certificate
    assert certificate.n_samples == N[filter_name] and certificate.method == method
    certificate_regression.check(certificate, provenance=shipped_hashes)


def test_reshipping_a_network_fails_without_update(tmp_path):
    """Ship a value network with one weight changed (via TOOLBOX_ARTIFACT_DIR): the pinned-hash test fails."""
    import os
    import shutil
    import subprocess
    import sys

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from toolbox.networks.artifacts import ARTIFACT_ROOT

    shipped = tmp_path / "shipped"
    shutil.copytree(ARTIFACT_ROOT / "vehicle_pedestrian", shipped)
    weights = shipped / "value.safetensors"
    with safe_open(str(weights), framework="pt") as f:
        metadata = f.metadata()
    tensors = load_file(str(weights))
    first = sorted(tensors)[0]
    tensors[first].view(-1)[0] += 1e-3
    save_file(tensors, str(weights), metadata=metadata)
    env = dict(os.environ, TOOLBOX_ARTIFACT_DIR=str(shipped))
    root = Path(__file__).resolve().parent.parent
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                             f"{Path(__file__)}::test_shipped_networks_are_the_pinned_ones"],
                            cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "shipped networks changed" in result.stdout and "value" in result.stdout
