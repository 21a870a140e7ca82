"""Conformal verification: certificate bounds, the typed certificate, regions, `verify`, and studies over δ.

`bounds` and `certificate` are a leaf (numpy/scipy only) and are imported first, so a lower layer
that needs only the `Certificate` type can import `toolbox.conformal.certificate` while this
package is still initialising. `regions`, `verify` and `studies` sit on top of the scenarios,
filters and rollouts. `verify` is imported eagerly on purpose: the function shares its name with
its module, and importing it here makes ``toolbox.conformal.verify`` the function for good.

The pytest plugin lives in `toolbox.conformal.pytest_plugin` and is not imported here,
so that pytest is not a runtime dependency.
"""

from toolbox.conformal.bounds import confidence_for, samples_needed, violation_bound
from toolbox.conformal.certificate import METHODS, Certificate, certify
from toolbox.conformal.regions import (
    PROPOSAL_BLOCK_SIZE,
    Region,
    RegionMembership,
    RegionSample,
    RegionSamplingError,
    SafeSetRegion,
    TrustedInferenceRegion,
    proposal_generator,
    region_for,
    sample_region,
)
from toolbox.conformal.verify import RayExecutor, RayFuture, verify
from toolbox.conformal.studies import (
    EVALUATION_STREAM,
    EqualCoverageComparison,
    LevelSweep,
    RejectionRates,
    baseline_level,
    compare_at_equal_coverage,
    rejection_rates,
    sweep_levels,
)

__all__ = [
    "EVALUATION_STREAM",
    "METHODS",
    "PROPOSAL_BLOCK_SIZE",
    "Certificate",
    "EqualCoverageComparison",
    "LevelSweep",
    "RayExecutor",
    "RayFuture",
    "Region",
    "RegionMembership",
    "RegionSample",
    "RegionSamplingError",
    "RejectionRates",
    "SafeSetRegion",
    "TrustedInferenceRegion",
    "baseline_level",
    "certify",
    "compare_at_equal_coverage",
    "confidence_for",
    "proposal_generator",
    "region_for",
    "rejection_rates",
    "sample_region",
    "samples_needed",
    "sweep_levels",
    "verify",
    "violation_bound",
]
