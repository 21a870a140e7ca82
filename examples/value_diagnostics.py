"""Measurable optimism of a scenario's V, where no exact oracle exists: V > g_s and Bellman-inconsistent states.

    python examples/value_diagnostics.py --scenario vehicle_pedestrian_narrow
    python examples/value_diagnostics.py --scenario vehicle_pedestrian_narrow --bundle path/to/bundle --json out.json

Draws ``--n`` P_0 states and ``--n`` states of the training box from ``--seed`` and prints the rates of
:func:`toolbox.synthesis.diagnostics.value_diagnostics` on each (the V of the shipped bundle, or of ``--bundle``).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from toolbox.networks.resolve import resolve_scenario
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.diagnostics import value_diagnostics


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="vehicle_pedestrian")
    parser.add_argument("--bundle", default=None, help="a bundle directory (default: the scenario's networks)")
    parser.add_argument("--n", type=int, default=2000, help="states per set (P_0 and the training box)")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--json", default=None, help="write the rates here")
    args = parser.parse_args(argv)
    if args.n <= 0:
        parser.error(f"--n must be a positive integer, got {args.n}")
    torch.set_num_threads(1)
    sc = resolve_scenario(args.scenario, bundle=args.bundle)
    rng = np.random.default_rng(args.seed)
    sets = {"P_0": sc.sample_initial_states(args.n, rng).states,
            "training box": require(sc, Trainable, purpose="value diagnostics").draw_training_states(args.n, rng)}
    out = {"scenario": args.scenario, "bundle": args.bundle, "n": args.n, "seed": args.seed}
    for label, states in sets.items():
        d = value_diagnostics(sc, sc.value, states)
        out[label] = d.to_dict()
        print(f"{label:>12}: V > g_s + {d.tolerance:g} on {100 * d.above_margin:5.2f} % of safe states "
              f"(at most {d.above_margin_max:.3f} above); Bellman-inconsistent {100 * d.inconsistent:5.2f} % "
              f"({100 * d.inconsistent_in_band:5.2f} % of the {d.band_states} states with |V| < {d.band:g})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
