"""The ``toolbox`` command line: argument parsing only; the work lives in the library."""

from __future__ import annotations

import argparse
import json
import sys

from toolbox.deploy.cli import add_export_parser
from toolbox.checks import nonnegative_int_argument as _nonnegative_int
from toolbox.checks import positive_int_argument as _positive_int
from toolbox.conformal.cli import add_verify_command
from toolbox.pools import available_cores, worker_count
from toolbox.scenario_options import add_bundle_argument, add_scenario_arguments, importable_working_directory

__all__ = ["main"]


def _levels(text: str) -> tuple[float, ...]:
    import math

    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values) or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"must be distinct finite numbers, comma-separated, got {text!r}")
    return values


def _unit_interval(text: str) -> float:
    value = float(text)
    if not (0.0 < value < 1.0):
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text}")
    return value


def _cmd_certify(args: argparse.Namespace) -> int:
    from toolbox.conformal.bounds import violation_bound

    eps = violation_bound(args.n_samples, args.k, args.confidence)
    print(f"N = {args.n_samples}, k = {args.k}, β = {args.confidence:g}")
    print(f"ε   = {eps:.6g}")
    print(f"1−ε = {100 * (1 - eps):.4f} %")
    return 0


def _scenario(args: argparse.Namespace):
    """The scenario of ``--scenario`` with the networks of ``--bundle`` (or of the bundle found for it): every
    sub-command resolves it here first, so the library calls that resolve the same name get the same object."""
    from toolbox.networks.resolve import scenario_from_arguments

    return scenario_from_arguments(args)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from toolbox.simulate import simulate

    _scenario(args)
    summary = simulate(n_samples=args.n_samples, seed=args.seed, filter_name=args.filter, level=args.level,
                       opponent_name=args.opponent, physical=args.physical, progress=not args.no_progress,
                       fallback=args.fallback, scenario=args.scenario, opponent_model=args.opponent_model)
    print(summary.report())
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary.to_dict(), f, indent=2, sort_keys=True)
        print(f"wrote {args.json}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from toolbox.networks.bundle import MANIFEST_NAME, package_bundle_directory, user_bundle_directory
    from toolbox.scenarios import get
    from toolbox.synthesis.pipeline import PRESETS, train_all

    out = package_bundle_directory(get(args.scenario)) if args.ship else args.out
    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip()) if args.stages else None
    extra: tuple[str, ...] = ()
    if args.opponent_model == "free":
        if stages is None:
            extra = ("inference_score_free",)
        elif "inference_score_free" not in stages:
            stages = stages + ("inference_score_free",)
    preset = PRESETS[args.preset].with_overrides(width=args.width, depth=args.depth, budget_scale=args.budget_scale,
                                                time_cap=args.time_cap)
    metrics = train_all(preset=preset, seed=args.seed, work_dir=args.work_dir, out_dir=out, stages=stages,
                        extra_stages=extra, progress=not args.no_progress, require_clean=args.ship,
                        scenario=args.scenario)
    for stage, m in metrics.items():
        brief = {k: v for k, v in m.items() if k not in ("history",)}
        print(f"{stage}: {json.dumps(brief, default=str)[:400]}")
    if out is not None:
        print(f"artifacts written to {out}")
    if (user_bundle_directory(get(args.scenario)) / MANIFEST_NAME).exists():
        print(f"next: toolbox verify --scenario {args.scenario} --method directcp --level 0.1 --n-samples 5000 "
              "--confidence 1e-3 --seed 0   (verify, study, evaluate and attack find these networks with no flag)")
    return 0


def _positive_float(text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text}")
    return value


def _study_settings(preset, args: argparse.Namespace, **fixed):
    """``preset`` (a `toolbox.study.StudySettings`) with the options ``study`` and ``regimes`` share, and
    ``fixed``; an option left out keeps the preset's value, ``--workers`` left out is one per available core."""
    from dataclasses import replace

    given = {"n": args.n_samples, "seed": args.seed, "levels": args.levels, "comparison_n": args.comparison_n,
             "baseline_max_steps": args.baseline_max_steps}
    workers = worker_count(args.workers)
    return replace(preset, filter=args.filter, fallback=args.fallback, baseline_search=args.baseline_search,
                   workers=workers, **{k: v for k, v in given.items() if v is not None}, **fixed)


def _cmd_study(args: argparse.Namespace) -> int:
    from toolbox.study import FULL, QUICK, run_study

    _scenario(args)
    settings = _study_settings(QUICK if args.quick else FULL, args, scenario=args.scenario,
                               opponent_model=args.opponent_model)
    result = run_study(settings, args.out, progress=not args.no_progress, checkpoint_dir=args.checkpoint_dir)
    print(result.table())
    print(f"figures: {', '.join(result.figures)}")
    print(f"results: {args.out}/study.json  (wall time {result.wall_time_s:.0f} s)")
    return 0


def _cmd_regimes(args: argparse.Namespace) -> int:
    from toolbox.study.case_study import QUICK
    from toolbox.networks.resolve import resolve_scenarios
    from toolbox.study.regimes import DEMO, parse_regimes, run_regimes

    settings = _study_settings(QUICK if args.quick else DEMO, args)
    regimes = parse_regimes(args.regimes)
    resolve_scenarios(list(dict.fromkeys(name for name, _ in regimes)), args.bundle or ())
    result = run_regimes(settings, args.out, regimes=regimes, reference_level=args.reference_level,
                         progress=not args.no_progress)
    print(result.table())
    print(f"summary: {args.out}/regimes.md, {args.out}/regimes.json; per regime: {args.out}/SCENARIO-MODEL/")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from toolbox.study.quality import evaluate_quality

    _scenario(args)
    report = evaluate_quality(n_samples=args.n_samples, seed=args.seed, workers=args.workers, out=args.json,
                              progress=not args.no_progress, filter_name=args.filter, fallback=args.fallback,
                              physical=not args.no_physical, task_only=not args.no_task_only,
                              scenario=args.scenario, opponent_model=args.opponent_model)
    print(report.report())
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _cmd_attack(args: argparse.Namespace) -> int:
    from toolbox.study.attack import run_attack

    sc = _scenario(args)
    adversary = None
    if args.adversary:
        from toolbox.networks.artifacts import load_network
        from toolbox.scenarios.capabilities import Trainable, require

        features = require(sc, Trainable, purpose="attack --adversary").feature_function("belief_features")
        adversary = load_network(args.adversary, features)
    members = tuple(m for m in args.members.split(",") if m) if args.members else None
    report = run_attack(filter_name=args.filter, physical=args.physical, n_samples=args.n_samples, seed=args.seed,
                        members=members, mpc_plans=args.mpc_plans, mpc_pieces=args.mpc_pieces, adversary=adversary,
                        out=args.json, progress=not args.no_progress, log=None if args.no_progress else print,
                        fallback=args.fallback, scenario=args.scenario, opponent_model=args.opponent_model,
                        workers=args.workers)
    print(report.report())
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _cmd_select(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toolbox.synthesis.selection import check_finished_stage, select_value, write_selected

    if args.write:  # before the rollouts: a stage that is not finished has no artifact to replace
        check_finished_stage(args.work_dir, args.stage)
    sc = _scenario(args)
    members = tuple(m for m in args.members.split(",") if m) if args.members else None
    report = select_value(sc, Path(args.work_dir) / f"{args.stage}.candidates", n_starts=args.n_starts, seed=args.seed,
                          members=members, delta=args.level,
                          mpc_budget=None if args.mpc_plans is None else (args.mpc_plans, args.mpc_pieces),
                          workers=args.workers, progress=not args.no_progress, stage=args.stage,
                          opponent_model=args.opponent_model, log=None if args.no_progress else print)
    print(report.table())
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
        print(f"wrote {args.json}")
    if report.chosen_iteration is None:
        return 1
    if args.write:
        print(f"{args.stage}: iteration {report.chosen_iteration} written to {write_selected(report, args.work_dir, args.stage)}"
              f"; next: toolbox train --work-dir {args.work_dir} (the same preset and seed) trains the stages after it "
              f"from it and installs the bundle")
    else:
        print(f"pass --write to make iteration {report.chosen_iteration} the {args.stage} artifact of {args.work_dir}")
    return 0


def _add_fallback_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fallback", choices=("exact", "network"), default="exact",
                   help="π^shield: exact max–min over the ego candidates E(z) with the fallback network's action as "
                        "one more candidate (default), or the fallback network alone")


def _add_opponent_model_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--opponent-model", choices=("typed", "free"), default="typed",
                   help="typed (default): θ* ~ b_0 and the human is confined to A*(x); free: a deterministic "
                        "adversary anywhere in D (inference fails when it leaves Û, a function of z_0)")


def _add_scenario_argument(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)  # --scenario (a name or package.module:attribute) and --bundle DIR


def _add_n_samples_argument(p: argparse.ArgumentParser, default: int | None, help: str) -> None:
    p.add_argument("--n-samples", metavar="N", type=_positive_int, default=default, help=help)


def _add_workers_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=_nonnegative_int, default=None,
                   help=f"worker processes for the rollout shards, one torch thread each (default: one per available "
                        f"core, {available_cores()} here; 0: in this process); the results are the same bit for bit")


def _add_study_arguments(p: argparse.ArgumentParser) -> None:
    """The options ``study`` and ``regimes`` share: the filter, N, the seed, the δ grid and δ_baseline's search."""
    p.add_argument("--quick", action="store_true", help="N = 2000 and a short δ grid (minutes)")
    p.add_argument("--filter", choices=("switch", "qp", "gameplay"), default="switch")
    _add_fallback_argument(p)
    _add_n_samples_argument(p, None, "override N, the rollouts per certificate")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--levels", type=_levels, default=None, help="the δ grid, comma-separated (e.g. 0,0.1,0.2)")
    p.add_argument("--baseline-search", choices=("bisection", "grid"), default="bisection",
                   help="δ_baseline: bisect between the bracketing grid levels with extra DirectCP certificates "
                        "(default), or report the two grid levels")
    p.add_argument("--baseline-max-steps", type=_nonnegative_int, default=None,
                   help="at most this many extra DirectCP certificates per JIST level in the bisection")
    p.add_argument("--comparison-n", type=_nonnegative_int, default=None,
                   help="P_0 starts of the BeliefSF-vs-physical comparison at δ = 0 (0 skips it)")
    _add_workers_argument(p)
    p.add_argument("--no-progress", action="store_true")


def _add_certify_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certify", help="ε and 1−ε from N, k and β (exact binomial tail inversion)")
    p.add_argument("--n-samples", type=_positive_int, required=True, help="N, number of rollouts")
    p.add_argument("--k", type=int, required=True, help="k, number of unsafe rollouts")
    p.add_argument("--confidence", type=_unit_interval, required=True, help="β, confidence parameter")
    p.set_defaults(run=_cmd_certify)


def _add_simulate_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate",
                       help="N batched closed-loop trials of a scenario (default: the 18-D running example)")
    _add_n_samples_argument(p, 1000, "trials (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--filter", choices=("none", "switch", "qp", "gameplay"), default="none")
    _add_fallback_argument(p)
    p.add_argument("--level", type=float, default=0.0, help="δ of the filter")
    p.add_argument("--opponent", choices=("nominal", "adversary", "greedy"), default="nominal",
                   help="nominal: a scripted goal-reaching human (the default); adversary: the shipped one; "
                        "greedy: one-step argmin of the shipped V over the vertices of A*(x)")
    p.add_argument("--physical", action="store_true", help="use the physical-space baseline filter")
    _add_scenario_argument(p)
    _add_opponent_model_argument(p)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_simulate)


def _add_train_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train every network a scenario supports, from a seed (resumable)")
    p.add_argument("--preset", choices=("full", "smoke", "short", "conservative"), default="full",
                   help="full: the second release's settings (about 75 min on 2 cores); conservative: full with an "
                        "asymmetric loss near V = 0 and counterexample replay in the value (the third release's "
                        "value networks); smoke: every stage in minutes; short: about 20 min on one core")
    p.add_argument("--scenario", default="vehicle_pedestrian",
                   help="a registered name or package.module:attribute (a declaration or a factory; default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seeds every stage (default: %(default)s)")
    p.add_argument("--width", type=_positive_int, default=None,
                   help="hidden width of every trained network (default: the preset's)")
    p.add_argument("--depth", type=_positive_int, default=None,
                   help="hidden layers of every trained network (default: the preset's)")
    p.add_argument("--time-cap", type=_positive_float, default=None, metavar="SECONDS",
                   help="the value stages' wall-clock cap, in seconds (their iterations and γ schedule are unchanged: "
                        "a value stage resumes its checkpoint under another cap); default: the preset's")
    p.add_argument("--budget-scale", type=_positive_float, default=None, metavar="S",
                   help="multiply every stage's budget by S: the wall-clock caps, and value iteration's "
                        "iterations with its γ schedule (default: the preset's)")
    p.add_argument("--work-dir", default="runs/train", help="checkpoints and finished stages (resume point)")
    p.add_argument("--out", default=None, help="copy the finished artifacts here")
    p.add_argument("--ship", action="store_true", help="copy the finished artifacts into the package")
    p.add_argument("--stages", default=None, help="comma-separated stages, each of which must be able to run "
                   "(default: every default stage the scenario's feature sets support; the others are printed "
                   "as skipped); the optional stage adversary_br distils the opponent league's best responses "
                   "into the adversary (DAgger); inference_score_free labels h_L against the free model's "
                   "adversary")
    p.add_argument("--opponent-model", choices=("typed", "free"), default="typed",
                   help="free: also train inference_score_free (h_L of the free opponent model)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_train)


def _add_study_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="the paper's case study: DirectCP vs JIST over a δ grid, table and figures")
    p.add_argument("--out", required=True, help="directory for study.json and the figures")
    _add_study_arguments(p)
    p.add_argument("--checkpoint-dir", default=None,
                   help="where finished certificates and shards are saved, so a killed run resumes "
                        "(default: OUT/checkpoints)")
    _add_scenario_argument(p)
    _add_opponent_model_argument(p)
    p.set_defaults(run=_cmd_study)


def _add_regimes_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("regimes", help="the paper's two comparisons in every regime: scenario variant × opponent model "
                       "(make demo)")
    p.add_argument("--out", required=True, help="directory for regimes.md, regimes.json and one study per regime")
    p.add_argument("--regimes", default="all",
                   help="comma-separated SCENARIO:MODEL pairs, MODEL typed or free, SCENARIO a name or "
                        "package.module:attribute (default all: vehicle_pedestrian and vehicle_pedestrian_narrow, "
                        "each typed and free)")
    add_bundle_argument(p, repeated=True)
    _add_study_arguments(p)
    p.add_argument("--reference-level", type=float, default=0.1, help="δ of the JIST-vs-DirectCP row (default 0.1)")
    p.set_defaults(run=_cmd_regimes)


def _add_evaluate_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate",
                       help="quality of a scenario's filters (its trained networks): safe rate, completion, volume")
    _add_n_samples_argument(p, 20000, "starts per filter (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    _add_workers_argument(p)
    p.add_argument("--filter", choices=("switch", "qp", "gameplay"), default="switch",
                   help="the filter measured for BeliefSF and the physical baseline (default: switch)")
    _add_fallback_argument(p)
    p.add_argument("--no-physical", action="store_true", help="skip the physical baseline's rollouts")
    p.add_argument("--no-task-only", action="store_true", help="skip the unfiltered task policy's rollouts")
    _add_scenario_argument(p)
    _add_opponent_model_argument(p)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_evaluate)


def _add_attack_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("attack", help="a filter vs the opponent league on the same N starts in Ω_0")
    p.add_argument("--filter", choices=("switch", "qp", "gameplay"), default="switch")
    p.add_argument("--physical", action="store_true", help="the physical-space baseline filter")
    _add_n_samples_argument(p, 2000, "starts, the same for every member (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    _add_workers_argument(p)
    p.add_argument("--members", default=None,
                   help="comma-separated member names or groups (constant, lead_pursuit, scripted, all); default all")
    _add_fallback_argument(p)
    p.add_argument("--mpc-plans", type=_positive_int, default=32, help="M, plans of the model-predictive search")
    p.add_argument("--mpc-pieces", type=_positive_int, default=4, help="P, pieces per plan")
    p.add_argument("--adversary", default=None, metavar="FILE",
                   help="an opponent network (.safetensors) as the learned member instead of the shipped one")
    _add_scenario_argument(p)
    _add_opponent_model_argument(p)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_attack)


def _add_select_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("select", help="choose V among a training run's candidates (<work-dir>/<stage>.candidates) by "
                                      "the opponent league on the selection stream")
    p.add_argument("--work-dir", required=True, help="the `toolbox train` work directory")
    p.add_argument("--stage", choices=("value", "physical_value"), default="value")
    p.add_argument("--n-starts", type=_positive_int, default=200, help="starts per candidate, in its Ω_δ (default 200)")
    p.add_argument("--seed", type=_nonnegative_int, default=0, help="seeds the selection streams (default 0)")
    p.add_argument("--level", type=float, default=0.0, help="δ: the filter's level and Ω_δ's (default 0)")
    p.add_argument("--members", default=None, help="comma-separated member names or groups (constant, lead_pursuit, "
                   "scripted, all); default every member but the constant plans, which the search plays")
    p.add_argument("--mpc-plans", type=_positive_int, default=None,
                   help="M, plans of the search (default 16, or its constant plans and 7 more where that is more)")
    p.add_argument("--mpc-pieces", type=_positive_int, default=4, help="P, pieces per plan, with --mpc-plans (default 4)")
    _add_workers_argument(p)
    _add_scenario_argument(p)
    _add_opponent_model_argument(p)
    p.add_argument("--json", metavar="FILE", help="write the report here")
    p.add_argument("--write", action="store_true", help="make the chosen candidate the stage's artifact in the work "
                   "dir (`toolbox train --work-dir` then trains the downstream stages from it)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_select)


def build_parser() -> argparse.ArgumentParser:
    """The ``toolbox`` parser: one line per sub-command below, each adding its own sub-parser."""
    parser = argparse.ArgumentParser(prog="toolbox", description="Build, script and certify belief-space "
                                     "safety filters.", allow_abbrev=False)
    parser.add_argument("--threads", type=_positive_int, default=1,
                        help="torch intra-op threads (default 1: torch's elementwise threading stalls when "
                             "other processes share the cores; run one process per core instead)")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_certify_command(sub)
    _add_simulate_command(sub)
    _add_train_command(sub)
    _add_study_command(sub)
    _add_regimes_command(sub)
    _add_evaluate_command(sub)
    _add_attack_command(sub)
    _add_select_command(sub)
    add_verify_command(sub)
    add_export_parser(sub)
    for command in sub.choices.values():  # an option is its full name: a prefix such as --n is an error
        command.allow_abbrev = False
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    importable_working_directory()  # as `python -m` does: --scenario examples.NAME:declaration from the repository root
    import torch

    torch.set_num_threads(args.threads)
    try:
        return int(args.run(args) or 0)
    except ValueError as error:
        print(f"toolbox {args.command}: error: {error}", file=sys.stderr)
        _explain_missing_networks(args, error)
        return 2


def _explain_missing_networks(args: argparse.Namespace, error: ValueError) -> None:
    """After an error about a missing capability: if no trained networks were found for ``--scenario``, say how to
    get them (the bundle search's message: ``toolbox train``, or ``--bundle DIR``, and where it looked)."""
    name = getattr(args, "scenario", None)
    if not isinstance(name, str) or "capability" not in str(error):
        return
    from toolbox.networks.resolve import why_no_networks

    why = why_no_networks(name)
    if why is not None:
        print(f"toolbox {args.command}: no trained networks were found: run `toolbox train --scenario {name} "
              f"--preset short` first (it installs them where every command finds them), or pass --bundle DIR.\n"
              f"  {why}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
