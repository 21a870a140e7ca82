"""The ablation of issue 21 §3: each conservative option of value iteration, trained with the same budget and seed,
against the exact oracle of the oracle games (:mod:`oracle_games`).

Every variant is the short preset's value settings (as ``oracle_games.py --train``) with ``--iterations``
iterations (γ's schedule scaled to them), a wall-clock cap of ``--seconds`` and the training seed ``--seed``,
plus the variant's fields. Its sign errors are measured on two disjoint streams of states, so that a combination
is chosen on one and reported on the other:

* ``selection``: 4000 P_0 states of seed 101 and one half of the boundary band's grid nodes;
* ``report``: 4000 P_0 states of seed 202 and the other half of the band's nodes.

(The band: the edge-free grid nodes with |unshaped(V*)| < 0.1, split in two by a permutation of seed 0.)

    python examples/conservative_ablation.py --games pursuit --variants baseline min_head horizon
    python examples/conservative_ablation.py --games pursuit --variant "mine:value_head=min_margin,loss=asymmetric"
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from oracle_games import GAMES, parse_overrides, reliable_states, train_baseline  # noqa: E402

from toolbox.synthesis.sign_errors import sign_errors, unshaped  # noqa: E402

VARIANTS: dict[str, dict] = {
    "baseline": {},
    "min_head": {"value_head": "min_margin"},
    "softplus_head": {"value_head": "softplus_margin"},
    "gamma_one": {"undiscounted_from_iteration": "half"},  # γ = 1 from half the run
    "horizon": {"horizon_heads": "T", "target_sync_steps": "copies"},  # the game's horizon
    "expectile": {"loss": "asymmetric", "over_weight": 10.0, "asymmetric_band": 0.25},
    "ensemble": {"value_heads": 5},
    "counterexamples": {"counterexample_replay": 256},
    "refine": {"refine_steps": 3},
}
"""The single options; ``"half"``, ``"T"`` and ``"copies"`` are resolved per run: half the iterations, the game's
horizon, and a target copy every min(100, steps / (1.6 T)) Adam steps (at least 1.6 T copies: the k-step head needs
k of them)."""

SELECTION_SEED, REPORT_SEED, BAND_SPLIT_SEED = 101, 202, 0
BAND = 0.1


def streams(game, oracle, scenario) -> dict[str, dict[str, torch.Tensor]]:
    """The selection and report streams: P_0 states and band nodes, disjoint."""
    nodes = reliable_states(oracle, oracle.grid.states().to(scenario.dtype))
    band = nodes[unshaped(oracle(nodes)).abs() < BAND]
    perm = torch.as_tensor(np.random.default_rng(BAND_SPLIT_SEED).permutation(band.shape[0]))
    half = band.shape[0] // 2
    out = {}
    for name, seed, rows in (("selection", SELECTION_SEED, perm[:half]), ("report", REPORT_SEED, perm[half:])):
        out[name] = {"p0": reliable_states(oracle, scenario.sample_initial_states(4000, seed).states),
                     "band": band[rows]}
    return out


def resolve(fields: dict, game, iterations: int) -> dict:
    out = dict(fields)
    if out.get("undiscounted_from_iteration") == "half":
        out["undiscounted_from_iteration"] = iterations // 2
    if out.get("horizon_heads") == "T":
        out["horizon_heads"] = game.horizon
    if out.get("target_sync_steps") == "copies":
        from toolbox.synthesis.pipeline import PRESETS

        steps = iterations * PRESETS["short"].value.fit_steps
        out["target_sync_steps"] = max(1, min(100, int(steps / (1.6 * game.horizon))))
    return out


def measure_streams(value, oracle, stream_states) -> dict:
    out = {}
    for stream, sets in stream_states.items():
        p0 = sign_errors(value, oracle, sets["p0"])
        band = sign_errors(value, oracle, sets["band"])
        out[stream] = {"p0_optimistic": p0.optimistic_rate, "p0_pessimistic": p0.pessimistic_rate,
                       "band_optimistic": band.optimistic_rate, "band_pessimistic": band.pessimistic_rate,
                       "p0_decided": p0.decided, "band_decided": band.decided}
    return out


def meets(row: dict) -> bool:
    """Issue 21's targets: optimistic ≤ 0.5 % on P_0 and ≤ 3 % on the band, pessimistic ≤ 5 % on P_0."""
    return row["p0_optimistic"] <= 0.005 and row["band_optimistic"] <= 0.03 and row["p0_pessimistic"] <= 0.05


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="*", default=["pursuit", "corridor"], choices=list(GAMES))
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--variant", action="append", default=[], metavar="NAME:FIELD=VALUE,...",
                        help="an extra variant (e.g. a combination)")
    parser.add_argument("--iterations", type=int, default=80)
    parser.add_argument("--seconds", type=float, default=150.0, help="wall-clock cap per training")
    parser.add_argument("--seed", type=int, default=0, help="the training seed")
    parser.add_argument("--json", default=None, help="append one JSON line per run here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    variants = {name: VARIANTS[name] for name in args.variants}
    for spec in args.variant:
        name, _, fields = spec.partition(":")
        variants[name] = parse_overrides([f for f in fields.split(",") if f])
    rows = []
    for game_name in args.games:
        game = GAMES[game_name]()
        scenario = game.scenario()
        oracle = game.solve(scenario, progress=False)
        stream_states = streams(game, oracle, scenario)
        for name, fields in variants.items():
            overrides = resolve(fields, game, args.iterations)
            mid = max(1, args.iterations // 2)
            start = time.perf_counter()
            result, _ = train_baseline(game, args.seconds, seed=args.seed, log=lambda s: None,
                                       max_iterations=args.iterations, gamma_mid_iteration=mid,
                                       gamma_end_iteration=args.iterations, **overrides)
            seconds = time.perf_counter() - start
            net = result.value
            row = {"game": game_name, "variant": name, "overrides": overrides, "iterations": result.iterations,
                   "stopped_by": result.stopped_by, "seconds": round(seconds, 1), "seed": args.seed,
                   **measure_streams(lambda z: net(z.float()).double(), oracle, stream_states)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if args.json:
                with open(args.json, "a") as fh:
                    fh.write(json.dumps(row) + "\n")
    print(table(rows))
    return rows


def _pct(x: float) -> str:
    return "nan" if math.isnan(x) else f"{100 * x:.2f}"


def table(rows: list[dict]) -> str:
    """A markdown table: per run, the four rates (%) on the selection and on the report stream."""
    head = ("| game | variant | it | s | sel P0 opt | sel band opt | sel P0 pes | sel band pes | rep P0 opt | "
            "rep band opt | rep P0 pes | rep band pes | meets (rep) |")
    lines = [head, "|" + "---|" * head.count("|")[:-1] if False else "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        s, p = r["selection"], r["report"]
        lines.append(f"| {r['game']} | {r['variant']} | {r['iterations']} | {r['seconds']:.0f} | "
                     + " | ".join(_pct(d[k]) for d in (s, p) for k in ("p0_optimistic", "band_optimistic",
                                                                         "p0_pessimistic", "band_pessimistic"))
                     + f" | {'yes' if meets(p) else 'no'} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
