"""Every example script runs on the public API and produces sane results."""

import importlib.util
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_quickstart():
    certs = _load("quickstart").main(n=200)
    assert set(certs) == {"directcp", "jist"}
    for c in certs.values():
        assert c.n_samples == 200 and 0 <= c.n_failures <= 200 and 0 < c.coverage <= 1


def test_script_filter_variants():
    results = _load("script_filter_variants").main(n=100)
    assert len(results) == 5
    assert all(r.n_samples == 100 for r in results.values())


def test_tune_task_policy_through_qp():
    path = HERE / "tune_task_policy_through_qp.py"
    if not path.exists():
        pytest.skip("example not present")
    module = _load("tune_task_policy_through_qp")
    module.main()
