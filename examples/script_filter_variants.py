"""Script filter variants and compare their certificates (user story 1).

Switch vs QP, two δ, a looser class threshold ε_class, and the physical-space baseline.

    python examples/script_filter_variants.py [--n-samples 300]
"""

import argparse

import torch

import toolbox as tb


def main(n_samples: int = 200, seed: int = 0) -> dict:
    torch.set_num_threads(1)
    sc = tb.scenarios.get("vehicle_pedestrian")
    V, fallback = sc.value, sc.fallback
    variants = {
        "switch δ=0.1": tb.filters.SwitchFilter(sc, V, fallback, level=0.1),
        "switch δ=0.3": tb.filters.SwitchFilter(sc, V, fallback, level=0.3),
        "qp δ=0.1": tb.filters.QPFilter(sc, V, fallback, level=0.1),
        "switch δ=0.1, ε_class=0.1": tb.filters.SwitchFilter(
            sc, V, fallback, level=0.1, bound=sc.inferred_bound(class_threshold=0.1)),
        "physical baseline δ=0.1": tb.filters.make_filter(sc, "switch", level=0.1, physical=True),
    }
    results = {}
    for name, f in variants.items():
        cert = tb.conformal.verify(sc, f, method="directcp", n_samples=n_samples, confidence=1e-3, seed=seed,
                                   progress=False).certificate
        results[name] = cert
        print(f"{name:28s} k={cert.n_failures:4d}  1−ε={100 * cert.coverage:6.2f} %  "
              f"acceptance={100 * cert.acceptance_rate:5.1f} %")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--n-samples", type=int, default=200, help="N, rollouts per certificate")
    main(parser.parse_args().n_samples)
