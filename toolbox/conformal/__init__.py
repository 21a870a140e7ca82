"""Conformal verification: certificate bounds, the typed certificate, regions, `verify`, and studies over δ.

`bounds`, `certificate` and `verify` (with `certification`, `shards` and `ray_executor` beneath it) are
imported here; they need only numpy and scipy at import time (`verify` imports the rollouts when it runs), so ``import toolbox.conformal``, and with it the
pytest plugin, stays light and never imports the layers below. Importing the function `verify`
here also keeps ``toolbox.conformal.verify`` the function rather than its module of the same name.
The names of `regions` and `studies`, which import scenarios, filters and rollouts, are exported
too but imported on first use.

Naming, the same everywhere in the public API and the CLI: N is ``n_samples`` (``--n-samples``), β is
``confidence`` (``--confidence``), δ is ``level`` (``--level``); levels may be Python, numpy or 0-d torch
numbers; every ``progress`` defaults to ``True``.

The pytest plugin lives in `toolbox.conformal.pytest_plugin` and is not imported here,
so that pytest is not a runtime dependency.
"""

from toolbox._lazy import lazy_exports

from toolbox.conformal.bounds import confidence_for, samples_needed, violation_bound
from toolbox.conformal.certificate import IDENTITY_FIELDS, METHODS, Certificate, certify
from toolbox.identity import as_level, object_hash
from toolbox.conformal.certification import TrialCounts, certify_trials
from toolbox.conformal.ray_executor import RayExecutor, RayFuture
from toolbox.conformal.shards import ShardFailedError, rollout_in_shards
from toolbox.conformal.verify import Verification, verify

_LAZY_EXPORTS = {
    "PROPOSAL_BLOCK_SIZE": "regions",
    "Region": "regions",
    "RegionMembership": "regions",
    "RegionSample": "regions",
    "RegionSamplingError": "regions",
    "SafeSetRegion": "regions",
    "TrustedInferenceRegion": "regions",
    "proposal_generator": "regions",
    "region_for": "regions",
    "sample_region": "regions",
    "BASELINE_SEARCHES": "studies",
    "BaselineLevel": "studies",
    "EVALUATION_STREAM": "rejection",
    "EqualCoverageComparison": "studies",
    "LevelSweep": "studies",
    "RejectionRates": "rejection",
    "baseline_level": "studies",
    "compare_at_equal_coverage": "studies",
    "directcp_certifier": "studies",
    "family_confidence": "studies",
    "locate_baseline_level": "studies",
    "rejection_rates": "rejection",
    "sweep_levels": "studies",
}

__all__ = [
    "IDENTITY_FIELDS",
    "METHODS",
    "Certificate",
    "RayExecutor",
    "RayFuture",
    "ShardFailedError",
    "TrialCounts",
    "Verification",
    "as_level",
    "certify",
    "certify_trials",
    "object_hash",
    "confidence_for",
    "rollout_in_shards",
    "samples_needed",
    "verify",
    "violation_bound",
    *_LAZY_EXPORTS,
]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY_EXPORTS, __all__)
