"""``toolbox verify``: certify a shipped filter from the command line (argument parsing only).

Wired into the ``toolbox`` command by ``add_verify_command(subparsers)``.
"""

from __future__ import annotations

import argparse
import sys

from toolbox.checks import nonnegative_int_argument as _nonnegative_int
from toolbox.checks import positive_int_argument as _positive_int
from toolbox.pools import available_cores, spawn_pool, worker_count
from toolbox.scenario_options import add_scenario_arguments

__all__ = ["add_verify_command", "run_verify"]


def add_verify_command(subparsers: "argparse._SubParsersAction") -> argparse.ArgumentParser:
    """Add the ``verify`` sub-command to the ``toolbox`` parser.

    ``toolbox verify --method {directcp,jist} --level D --n-samples N --confidence B --seed S
    [--filter switch|qp|gameplay] [--fallback exact|network] [--workers W] [--json FILE]`` certifies the
    scenario's shipped filter at δ = D against its shipped adversary and prints the certificate. The options
    have the names of `toolbox.conformal.verify`'s arguments, spelled out (no abbreviations). The shards run
    on one worker process per available core unless ``--workers`` says otherwise (``--workers 0``: in this
    process); the certificate is the same bit for bit.

    Args:
        subparsers: the object returned by ``parser.add_subparsers()``.

    Returns:
        The ``verify`` parser; its ``run`` default is `run_verify`.
    """
    p = subparsers.add_parser("verify", allow_abbrev=False,
                              help="certify a filter with DirectCP or JIST (conformal prediction)",
                              description="Sample N initial states in Ω_δ (DirectCP) or Ω_δ|h (JIST), roll the "
                                          "filtered closed loop out against the adversary, and certify "
                                          "P(unsafe) ≤ ε with probability ≥ 1 − β.")
    p.add_argument("--method", choices=("directcp", "jist"), required=True, help="verification method")
    p.add_argument("--level", metavar="DELTA", type=_finite_float, required=True,
                   help="δ, the safe-set level of filter and region")
    p.add_argument("--n-samples", metavar="N", type=_positive_int, required=True,
                   help="N, number of rollouts (fixed in advance)")
    p.add_argument("--confidence", metavar="BETA", type=_unit_interval, required=True,
                   help="β, confidence parameter in (0, 1)")
    p.add_argument("--seed", type=_nonnegative_int, required=True, help="seed of the initial-state sampler")
    p.add_argument("--filter", choices=("switch", "qp", "gameplay"), default="switch",
                   help="safety filter (default: switch)")
    p.add_argument("--fallback", choices=("exact", "network"), default="exact",
                   help="π^shield: exact max–min over the ego candidates plus the network (default), or the network")
    add_scenario_arguments(p)  # --scenario (a name or package.module:attribute) and --bundle DIR
    p.add_argument("--opponent-model", choices=("typed", "free"), default="typed",
                   help="typed (default): the shipped adversary, confined to A*(x); free: the deterministic greedy "
                        "adversary of the filter's V anywhere in D (JIST then uses inference_score_free)")
    p.add_argument("--horizon", type=_positive_int, default=None, help="T in steps (default: the scenario's)")
    p.add_argument("--shard-size", type=_positive_int, default=2000, help="rollouts per shard (default: 2000)")
    p.add_argument("--workers", type=_nonnegative_int, default=None,
                   help=f"worker processes for the shards, one torch thread each (default: one per available core, "
                        f"{available_cores()} here; 0: in this process); the certificate is the same bit for bit")
    p.add_argument("--checkpoint-dir", metavar="DIR", default=None,
                   help="save every finished shard and the certificate under DIR; rerunning the same command "
                        "resumes a killed run without redoing finished shards")
    p.add_argument("--retries", type=_nonnegative_int, default=2,
                   help="resubmissions of a shard whose worker process died (default: 2)")
    p.add_argument("--counts-only", action="store_true",
                   help="keep only the counts, not the per-trial outcomes (N = 10^6 and more)")
    p.add_argument("--json", metavar="FILE", help="also write the certificate as JSON to FILE")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(run=run_verify)
    return p


def run_verify(args: argparse.Namespace) -> int:
    """Run ``toolbox verify`` for parsed arguments; returns the exit code (0 on success)."""
    from toolbox.conformal.regions import RegionSamplingError
    from toolbox.conformal.shards import ShardFailedError
    from toolbox.conformal.verify import verify
    from toolbox.filters import make_filter
    from toolbox.networks.resolve import scenario_from_arguments

    options = dict(method=args.method, n_samples=args.n_samples, confidence=args.confidence, seed=args.seed,
                   horizon=args.horizon, shard_size=args.shard_size, progress=not args.no_progress,
                   checkpoint_dir=args.checkpoint_dir, retries=args.retries, keep_trials=not args.counts_only,
                   opponent_model=args.opponent_model)
    try:
        scenario = scenario_from_arguments(args)
        safety_filter = make_filter(scenario, args.filter, level=args.level, fallback=args.fallback)
        workers = worker_count(args.workers)
        if workers:
            with spawn_pool(workers) as executor:
                verification = verify(scenario, safety_filter, executor=executor, **options)
        else:
            verification = verify(scenario, safety_filter, **options)
        certificate = verification.certificate
    except (FileNotFoundError, RegionSamplingError, ShardFailedError) as error:  # missing networks, a rare region, lost shards
        print(f"toolbox verify: error: {error}", file=sys.stderr)
        return 1
    print(certificate)
    print(f"filter:   {certificate.filter}")
    print(f"opponent: {certificate.opponent} ({certificate.opponent_model} opponent model)")
    print(f"region:   {verification.region.describe()}; V {certificate.value_hash[:12]}, opponent "
          f"{certificate.opponent_hash[:12]}" + (f", h_L {certificate.inference_score_hash[:12]}"
                                                 if certificate.inference_score_hash else ""))
    print(f"P(unsafe) ≤ ε = {certificate.violation:.6g} (1−ε = {100 * certificate.coverage:.4f} %) with "
          f"probability ≥ 1 − β = {1 - certificate.confidence:g}; "
          f"empirical safe rate {100 * certificate.empirical_safe_rate:.2f} %")
    if args.json:
        certificate.to_json(args.json)
        print(f"wrote {args.json}")
    return 0


def _unit_interval(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text}")
    return value


def _finite_float(text: str) -> float:
    import math

    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value
