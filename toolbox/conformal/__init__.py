"""Conformal verification: certificate bounds and the typed certificate.

The pytest plugin lives in `toolbox.conformal.pytest_plugin` and is not imported here,
so that pytest is not a runtime dependency.
"""

from toolbox.conformal.bounds import confidence_for, samples_needed, violation_bound
from toolbox.conformal.certificate import METHODS, Certificate, certify

__all__ = [
    "METHODS",
    "Certificate",
    "certify",
    "confidence_for",
    "samples_needed",
    "violation_bound",
]
