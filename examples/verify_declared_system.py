"""Certify a declared example system with the networks `toolbox train` wrote, and deploy it with VerifiedFilter.

The networks are passed to the Python API explicitly (``value=``, ``fallback_network=``, ``opponent=``,
``inference_score=``). From the repository root, after ``toolbox train --scenario examples.NAME:declaration
--preset short --work-dir runs/NAME``::

    python examples/verify_declared_system.py unicycle_crossing runs/NAME --n-directcp 5000 --n-jist 5000
"""

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `examples.NAME` from the repository root

from toolbox import scenarios  # noqa: E402
from toolbox.conformal.verify import verify  # noqa: E402
from toolbox.filters import VerifiedFilter, make_filter  # noqa: E402
from toolbox.networks.artifacts import load_network  # noqa: E402
from toolbox.rollout import NominalOpponent, rollout  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", help="unicycle_crossing or drone_landing (examples/NAME.py)")
    parser.add_argument("networks", help="the directory `toolbox train` wrote (value, fallback, adversary, h_L)")
    parser.add_argument("--n-directcp", type=int, default=5000)
    parser.add_argument("--n-jist", type=int, default=5000)
    parser.add_argument("--level", type=float, default=0.1)
    parser.add_argument("--confidence", type=float, default=1e-3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sc = scenarios.get(f"examples.{args.name}:declaration")

    def network(artifact):
        spec = json.loads((Path(args.networks) / f"{artifact}.json").read_text())["spec"]
        return load_network(Path(args.networks) / artifact, sc.feature_function(spec["features"]))

    value, fallback, adversary, h_l = (network(a) for a in ("value", "fallback", "adversary", "inference_score"))
    flt = make_filter(sc, "switch", level=args.level, value=value, fallback_network=fallback)
    for method, n in (("directcp", args.n_directcp), ("jist", args.n_jist)):
        t = time.perf_counter()
        v = verify(sc, flt, method=method, n_samples=n, confidence=args.confidence, seed=0, opponent=adversary,
                   inference_score=h_l if method == "jist" else None, progress=False)
        c = v.certificate
        print(f"{args.name} {method} δ={args.level} N={c.n_samples} k={c.n_failures} ε={c.violation:.4f} "
              f"β={args.confidence:g} acceptance={c.acceptance_rate:.3f} inference failures={c.n_inference_failures} "
              f"({time.perf_counter() - t:.0f} s)", flush=True)
        # Algorithm 2 on fresh P_0 states: rejected rows get NaN actions; the accepted ones are rolled out
        init = sc.sample_initial_states(1000, 12345)
        check = VerifiedFilter.from_verification(v, raise_on_reject=False, numerics="ignore", record=False)
        accepted = torch.isfinite(check.filter(init.states, sc.task_policy(init.states)).actions).all(-1)
        inside = init.subset(accepted)
        for label, opponent in (("adversary", adversary), ("nominal", NominalOpponent(sc))):
            deployed = VerifiedFilter.from_verification(v, numerics="ignore", record=False)
            r, base = rollout(sc, deployed, opponent, inside), rollout(sc, None, opponent, inside)
            print(f"  deployed vs {label}: accepted {int(accepted.sum())}/1000, unsafe {r.unsafe.float().mean():.4f} "
                  f"(task alone {base.unsafe.float().mean():.4f}), completed {r.completed.float().mean():.3f}",
                  flush=True)


if __name__ == "__main__":
    main()
