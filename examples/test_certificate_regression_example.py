"""Certificate regression in pytest (user story 2): a seeded verification compared with a golden file.

Run ``pytest examples/test_certificate_regression_example.py``; after an intended change, rewrite the
golden file with ``--update-certificates``. The fixture ``certificate_regression`` comes from the
toolbox's pytest plugin (entry point ``pytest11``).
"""

import torch

import toolbox as tb


def test_corridor_jist_certificate(certificate_regression):
    torch.set_num_threads(1)
    sc = tb.scenarios.get("corridor")
    switch = tb.filters.SwitchFilter(sc, sc.value, sc.fallback, level=0.1)
    cert = tb.conformal.verify(sc, switch, method="jist", n_samples=400, confidence=1e-3, seed=1,
                               progress=False).certificate
    certificate_regression.check(cert)  # exact for the same seed and code; fails if coverage regresses
