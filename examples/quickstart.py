"""Quick start: load the shipped BeliefSF, certify it with DirectCP and JIST, print the certificates.

    python examples/quickstart.py [--n-samples 2000]
"""

import argparse

import torch

import toolbox as tb


def main(n_samples: int = 500, seed: int = 0) -> dict:
    torch.set_num_threads(1)
    sc = tb.scenarios.get("vehicle_pedestrian")
    switch = tb.filters.make_filter(sc, "switch", level=0.1)
    certificates = {}
    for method in ("directcp", "jist"):
        cert = tb.conformal.verify(sc, switch, method=method, n_samples=n_samples, confidence=1e-3, seed=seed,
                                   progress=False).certificate
        certificates[method] = cert
        print(cert)
    return certificates


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--n-samples", type=int, default=500, help="N, rollouts per certificate")
    main(parser.parse_args().n_samples)
