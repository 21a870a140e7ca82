"""``toolbox select``: choose V among the value iteration's candidates by the opponent league, not by the held-out score.

Value iteration writes V's weights at every held-out evaluation to ``<work-dir>/<stage>.candidates/`` (a plain
state_dict of :class:`~toolbox.networks.modules.ValueNetwork` per ``iteration_NNNNN.safetensors``, its held-out
metrics as metadata). The held-out score plays one-step greedy opponents
(:func:`~toolbox.synthesis.value_iteration.evaluate_deployed`) and does not separate the candidates; here each
candidate is deployed as the filter it would become and attacked by the league
(:func:`~toolbox.rollout.league.default_members`, the model-predictive search at a small budget included).

For each candidate V:

* **coverage** P_0(V ≥ δ): the share of ``n_coverage`` fresh P_0 states (one set for every candidate, stream
  ``selection_coverage``) in Ω_δ, the filter's permissiveness;
* **starts**: ``n_starts`` states of P_0 restricted to the candidate's *own* Ω_δ (`sample_region` on stream
  ``selection``). Ω_δ of the candidate is where its certificate and ``toolbox attack`` measure it, so that is
  where it is compared; every candidate reads the same proposal stream (common random numbers: two candidates
  whose Ω_δ agree get the same starts);
* the league on those starts (the filter: ``filter_name`` at level δ with the candidate's V, the scenario's other
  networks unchanged): every member's safe rate and the **per-start worst** safe rate (a start is safe only if it
  is safe against every member: the league's best response).

**The rule.** A candidate that shrinks Ω_δ would trivially win on its own starts, so only candidates whose coverage
is at least ``coverage_fraction`` × the *median* coverage of the candidates the league played are eligible (the
median, so that neither one optimistic candidate, whose Ω_δ is too large, nor one collapsed candidate moves the
bar). Among them the highest per-start worst safe rate wins, ties to the larger coverage, then to the later
iteration. A product such as worst × coverage is not used: it trades one point of safety for one point of coverage,
and an optimistic V buys coverage exactly that way. A candidate whose Ω_δ holds too few P_0 states to draw the
starts from is reported, not played, not eligible, and does not count in the median.

**The league.** By default every member but the constant plans, which the model-predictive search plays as its first
plans (`search_constants`): for an opponent control of m ≤ 2 dimensions the 3^m points {0, ½, 1}^m of the box, so
the per-start worst is the same as with the constant members (up to float rounding of J, the search's rollouts being
other batches); for m ≥ 3, where 3^m plans would cost more than the rest of the league, the 2^m corners and the
centre, and the other constant plans do not play. That halves the cost; ``members=("all",)`` plays every constant
member too. The search's default budget is 16 plans of 4 pieces, or its constant plans and 7 random ones where that
is more. Streams: ``selection``, ``selection_coverage`` and ``selection_plans`` of `toolbox.streams` under the
user's seed, disjoint from calibration, ``toolbox attack`` and every other stream. The report is the same bit for
bit for a seed whatever the workers (wall times aside).

`write_selected` makes the chosen candidate the finished artifact of its stage in the work directory, so that
``toolbox train --work-dir W`` reuses it (the value stage's cache key has no network input, so the pipeline
accepts it as finished) and trains the downstream stages from it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from toolbox.checks import check_positive_int
from toolbox.conformal.league_shards import member_outcomes, select_members
from toolbox.conformal.regions import RegionSamplingError, SafeSetRegion, sample_region
from toolbox.networks.artifacts import git_commit, network_hash, save_network
from toolbox.networks.modules import NetworkSpec, build_network
from toolbox.pools import spawn_pool, worker_count
from toolbox.rollout.league import League, default_members, search_constants
from toolbox.streams import check_seed, generator, stream
from toolbox.synthesis.scripted_opponents import lead_pursuit_applies

__all__ = ["SELECTION_STREAM", "CandidateRow", "SelectionReport", "candidate_files", "check_finished_stage",
           "search_constants", "select_value", "write_selected"]

SELECTION_STREAM = "selection"
"""The named stream (`toolbox.streams.STREAMS`) of the selection's starts; its coverage states and search plans come
from ``selection_coverage`` and ``selection_plans``."""

_ITERATION = re.compile(r"iteration_(\d+)\.safetensors$")


@dataclass(frozen=True)
class CandidateRow:
    """One candidate's measurements.

    Attributes:
        iteration: the value iteration's iteration (from the file's metadata).
        file: the candidate file's name.
        sha256: the file's content hash.
        heldout_score: the held-out score value iteration recorded (NaN if none; −inf where no held-out start was
            in Ω_0; both None in `to_dict`).
        coverage: P_0(V ≥ δ) on the coverage states.
        members: (name, safe rate) per league member, in league order (empty if the league did not run).
        worst: the per-start worst safe rate (NaN if the league did not run).
        eligible: whether the rule could choose it.
        note: why it is not eligible ("" if it is).
        wall_time_s: seconds spent on this candidate (not compared).
    """

    iteration: int
    file: str
    sha256: str
    heldout_score: float
    coverage: float
    members: tuple[tuple[str, float], ...]
    worst: float
    eligible: bool = True
    note: str = ""
    wall_time_s: float = field(default=0.0, compare=False)

    def to_dict(self, timing: bool = True) -> dict:
        nan = lambda x: None if isinstance(x, float) and not math.isfinite(x) else x  # noqa: E731
        d = {"iteration": self.iteration, "file": self.file, "sha256": self.sha256,
             "heldout_score": nan(self.heldout_score), "coverage": self.coverage,
             "members": {k: v for k, v in self.members}, "worst": nan(self.worst), "eligible": self.eligible,
             "note": self.note}
        return {**d, "wall_time_s": self.wall_time_s} if timing else d


@dataclass(frozen=True)
class SelectionReport:
    """What `select_value` measured and chose; every number comes from rollouts in this run.

    Attributes:
        scenario: the scenario's name.
        stage: the training stage whose candidates were compared ("value" or "physical_value").
        stream: the named stream of the starts (`SELECTION_STREAM`).
        seed: the user's seed.
        n_starts: starts per candidate, in its own Ω_δ.
        n_coverage: P_0 states of the coverage estimate.
        delta: δ, the filter's level and Ω_δ's.
        filter: the filter's name.
        opponent_model: "typed" or "free".
        members: the league members played, in order.
        mpc_plans: M, plans of the model-predictive search (0 if it did not play).
        mpc_pieces: P, pieces per plan.
        mpc_constants: how many of the plans are constant (`search_constants`).
        coverage_fraction: the eligibility bar, as a fraction of the median coverage.
        reference_coverage: the median coverage of the candidates the league played.
        rows: one per candidate, by iteration.
        chosen_iteration: the chosen candidate's iteration, None if no candidate is eligible.
        commit: the toolbox commit that selected.
        wall_time_s: seconds in all (not compared).
    """

    scenario: str
    stage: str
    stream: str
    seed: int
    n_starts: int
    n_coverage: int
    delta: float
    filter: str
    opponent_model: str
    members: tuple[str, ...]
    mpc_plans: int
    mpc_pieces: int
    mpc_constants: int
    coverage_fraction: float
    reference_coverage: float
    rows: tuple[CandidateRow, ...]
    chosen_iteration: int | None
    commit: str = ""
    wall_time_s: float = field(default=0.0, compare=False)

    @property
    def chosen(self) -> CandidateRow:
        """The chosen row.

        Raises:
            ValueError: no candidate was eligible.
        """
        for row in self.rows:
            if row.iteration == self.chosen_iteration:
                return row
        raise ValueError(f"no candidate was eligible:\n{self.table()}")

    def to_dict(self, timing: bool = True) -> dict:
        """JSON-able; ``timing=False`` leaves out the wall times (what is the same bit for bit for a seed)."""
        d = {"scenario": self.scenario, "stage": self.stage, "stream": self.stream, "seed": self.seed,
             "n_starts": self.n_starts, "n_coverage": self.n_coverage, "delta": self.delta, "filter": self.filter,
             "opponent_model": self.opponent_model, "members": list(self.members), "mpc_plans": self.mpc_plans,
             "mpc_pieces": self.mpc_pieces, "mpc_constants": self.mpc_constants,
             "coverage_fraction": self.coverage_fraction,
             "reference_coverage": self.reference_coverage, "rule": _RULE,
             "rows": [r.to_dict(timing) for r in self.rows], "chosen_iteration": self.chosen_iteration,
             "commit": self.commit}
        return {**d, "wall_time_s": self.wall_time_s} if timing else d

    def table(self) -> str:
        """One line per candidate: held-out score, coverage, every member's safe rate, the per-start worst (± its
        binomial standard error), and whether it is eligible; the chosen one marked ``*``."""
        p = lambda x: "    n/a" if isinstance(x, float) and math.isnan(x) else f"{100 * x:6.2f}%"  # noqa: E731
        widths = [max(7, len(m)) for m in self.members]
        head = (f"  {'iteration':>9} {'held-out':>8} {'coverage':>8} "
                + " ".join(f"{m:>{w}}" for m, w in zip(self.members, widths)) + f" {'worst':>7} {'± s.e.':>7}  note")
        lines = [head, "-" * len(head)]
        for r in self.rows:
            rates = dict(r.members)
            se = math.sqrt(r.worst * (1 - r.worst) / self.n_starts) if not math.isnan(r.worst) else float("nan")
            held = "n/a" if not math.isfinite(r.heldout_score) else f"{r.heldout_score:.4f}"
            mark = "*" if r.iteration == self.chosen_iteration else " "
            lines.append(f"{mark} {r.iteration:>9} {held:>8} {p(r.coverage):>8} "
                         + " ".join(f"{p(rates.get(m, float('nan'))):>{w}}" for m, w in zip(self.members, widths))
                         + f" {p(r.worst):>7} {p(se):>7}  {r.note if r.note else 'eligible'}")
        choice = "no candidate is eligible" if self.chosen_iteration is None else \
            f"chosen: iteration {self.chosen_iteration}"
        lines.append(f"{self.scenario} {self.stage}: N = {self.n_starts} starts in each candidate's Ω_δ (δ = {self.delta:g}), "
                     f"coverage on {self.n_coverage} P_0 states, stream {self.stream!r} seed {self.seed}"
                     + (f", search M = {self.mpc_plans} ({self.mpc_constants} constant), P = {self.mpc_pieces}"
                        if self.mpc_plans else "")
                     + f"; eligible: coverage ≥ {self.coverage_fraction:g} × median {100 * self.reference_coverage:.2f}%; "
                     + choice)
        return "\n".join(lines)


_RULE = ("eligible: the league ran and coverage ≥ coverage_fraction × the median coverage of those it ran on; chosen: "
         "the highest per-start worst safe rate, ties to the larger coverage, then to the later iteration")


def candidate_files(candidates: str | Path | Sequence[str | Path]) -> list[Path]:
    """The candidate files: every ``*.safetensors`` of a directory (by name), or the given paths.

    Raises:
        ValueError: no such directory, an empty one, or a listed file that does not exist.
    """
    if isinstance(candidates, (str, Path)):
        directory = Path(candidates)
        if not directory.is_dir():
            raise ValueError(f"candidates must be a directory of candidate files or a list of paths; {directory} is "
                             f"not a directory")
        files = sorted(directory.glob("*.safetensors"))
        if not files:
            raise ValueError(f"candidates: the directory {directory} holds no *.safetensors candidate file")
        return files
    files = [Path(c) for c in candidates]
    if not files:
        raise ValueError("candidates must name at least one candidate file, got an empty list")
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"candidates: no such file {missing}")
    return files


def _read_candidate(path: Path) -> tuple[dict[str, torch.Tensor], dict, str]:
    """(state_dict, held-out metadata, sha256) of a candidate file."""
    from safetensors.torch import load as load_tensors

    data = path.read_bytes()
    try:
        size = int.from_bytes(data[:8], "little")
        header = json.loads(data[8:8 + size].decode("utf-8"))
        meta = json.loads(header.get("__metadata__", {}).get("toolbox", "{}"))
        tensors = load_tensors(data)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, RuntimeError) as error:
        raise ValueError(f"candidates: {path} is not a safetensors candidate file ({error})") from error
    if "iteration" not in meta:
        match = _ITERATION.search(path.name)
        if match is None:
            raise ValueError(f"candidates: {path} records no iteration and is not named iteration_NNNNN.safetensors")
        meta["iteration"] = int(match.group(1))
    return tensors, meta, hashlib.sha256(data).hexdigest()


def _template_spec(scenario, stage: str, files: list[Path], spec: NetworkSpec | None,
                   tensors: dict[str, torch.Tensor]) -> NetworkSpec:
    """The spec every candidate is loaded into: ``spec``, else the finished stage's beside the candidates directory
    (``<work>/<stage>.json``), else the scenario's own network of that stage (its feature set and activation: value
    iteration's) with the input size, width and depth of the candidates' weights (``tensors``, the first's; a
    training run in progress may use another width than the shipped network)."""
    if spec is not None:
        return spec
    meta_path = files[0].parent.parent / f"{stage}.json"
    if files[0].parent.name == f"{stage}.candidates" and meta_path.exists():
        return NetworkSpec.from_dict(json.loads(meta_path.read_text())["spec"])
    try:
        own = getattr(getattr(scenario, stage, None), "spec", None)
    except (FileNotFoundError, ValueError, KeyError):  # the scenario ships no such network
        own = None
    if not isinstance(own, NetworkSpec):
        raise ValueError(f"spec: the candidates' network spec is unknown (no {meta_path} and scenario "
                         f"{getattr(scenario, 'name', '?')!r} has no {stage} network with a spec); pass spec=")
    weights = [tensors[k] for k in sorted((k for k in tensors if re.fullmatch(r"body\.layers\.\d+\.weight", k)),
                                          key=lambda k: int(k.split(".")[2]))]
    if len(weights) < 2 or any(w.ndim != 2 for w in weights):
        return own  # not an MLP body: loading reports what does not fit
    return dataclasses.replace(own, input_dim=int(weights[0].shape[1]), width=int(weights[0].shape[0]),
                               depth=len(weights) - 1)  # output_dim stays 1: a several-head V does not load


def _load_candidate(scenario, spec: NetworkSpec, tensors: dict[str, torch.Tensor], path: Path) -> torch.nn.Module:
    net = build_network(spec, scenario.feature_function(spec.features))
    try:
        net.load_state_dict(tensors)
    except RuntimeError as error:
        raise ValueError(f"candidates: {path} does not fit the network spec {spec.to_dict()} (selection compares "
                         f"plain ValueNetwork candidates; pass spec=): {error}") from error
    return net.eval().requires_grad_(False)


@dataclass
class _Setup:
    """What every candidate's measurement shares."""

    scenario: Any
    physical: bool
    filter_name: str
    fallback: str
    fallback_network: Any
    adversary: Any
    members: tuple[str, ...] | None
    mpc_plans: int
    mpc_pieces: int
    opponent_model: str
    delta: float
    n_starts: int
    seed: int
    coverage_states: torch.Tensor
    executor: Any
    shard_size: int
    progress: bool
    played: list[str] = field(default_factory=list)


def _measure(setup: _Setup, path: Path, spec: NetworkSpec, read: tuple[dict, dict, str]) -> CandidateRow:
    """One candidate (``read``: what `_read_candidate` read from ``path``): its coverage, then the league on its
    starts."""
    from toolbox.filters import make_filter

    start = time.perf_counter()
    tensors, meta, sha = read
    value = _load_candidate(setup.scenario, spec, tensors, path)
    with torch.no_grad():
        v = value(setup.coverage_states)
    if bool(torch.isnan(v).any()):
        raise ValueError(f"candidates: V of {path} is NaN on {int(torch.isnan(v).sum())} of the coverage states")
    coverage = float((v >= setup.delta).double().mean())
    score = meta.get("score")
    base = CandidateRow(iteration=int(meta["iteration"]), file=path.name, sha256=sha, coverage=coverage,
                        heldout_score=float(score) if isinstance(score, (int, float)) else float("nan"), members=(),
                        worst=float("nan"))
    sc = setup.scenario
    try:
        initial = sample_region(sc, SafeSetRegion(value, setup.delta), setup.n_starts,
                                stream(setup.seed, SELECTION_STREAM), progress=setup.progress).initial
    except RegionSamplingError:  # its message: the measured acceptance rate, which the coverage column reports
        return dataclasses.replace(base, eligible=False, wall_time_s=round(time.perf_counter() - start, 1),
                                   note=f"Ω_δ too small to draw {setup.n_starts} starts")
    flt = make_filter(sc, setup.filter_name, level=setup.delta, physical=setup.physical, fallback=setup.fallback,
                      value=value, fallback_network=setup.fallback_network)
    pool = default_members(sc, flt, adversary=setup.adversary, mpc_plans=setup.mpc_plans,
                           mpc_pieces=setup.mpc_pieces, seed=stream(setup.seed, "selection_plans"),
                           opponent_model=setup.opponent_model, include_lead_pursuit=lead_pursuit_applies(sc),
                           mpc_constants=search_constants(sc.opponent_control_dim))
    chosen = (select_members(pool, list(setup.members)) if setup.members is not None
              else [m for m in pool if not m.name.startswith("const_")])
    if not chosen:
        raise ValueError(f"members: {setup.members!r} selects no league member")
    setup.played[:] = [m.name for m in chosen]
    evaluate = member_outcomes(sc, flt, initial, executor=setup.executor, shard_size=setup.shard_size)
    result = League(sc, flt, chosen).run(initial, evaluate=evaluate)
    return dataclasses.replace(base, members=tuple((m.name, m.safe_rate) for m in result.members),
                               worst=result.best_response.safe_rate, wall_time_s=round(time.perf_counter() - start, 1))


def _choose(rows: list[CandidateRow], fraction: float) -> tuple[list[CandidateRow], float, int | None]:
    """The rows with eligibility applied, the median coverage of the candidates the league played (all of them if
    none), and the chosen iteration (see the module docstring)."""
    played = [r.coverage for r in rows if r.members] or [r.coverage for r in rows]
    reference = statistics.median(played)
    out = []
    for r in rows:
        if r.eligible and r.coverage < fraction * reference:
            r = dataclasses.replace(r, eligible=False, note=f"coverage below {fraction:g} × the median")
        out.append(r)
    eligible = [r for r in out if r.eligible]
    best = max(eligible, key=lambda r: (r.worst, r.coverage, r.iteration)) if eligible else None
    return out, reference, None if best is None else best.iteration


def _default_adversary(scenario):
    """The scenario's learned adversary (as ``toolbox attack`` plays it, against either filter), or None where it
    ships none."""
    from toolbox.scenarios.capabilities import ProvidesNetworks, supports

    if not supports(scenario, ProvidesNetworks):
        return None
    try:
        return scenario.adversary
    except (FileNotFoundError, ValueError, KeyError):
        return None


def _check_arguments(n_starts, n_coverage, seed, stage, delta, coverage_fraction, mpc_budget, n_constants: int
                     ) -> tuple[int, int, int, tuple[int, int]]:
    """The checked (n_starts, n_coverage, seed, (plans, pieces)) of `select_value`; a ValueError names a bad one."""
    n = check_positive_int(n_starts, "n_starts")
    n_cov = check_positive_int(n_coverage, "n_coverage")
    if stage not in ("value", "physical_value"):
        raise ValueError(f"stage must be 'value' or 'physical_value', got {stage!r}")
    if not (isinstance(delta, (int, float)) and math.isfinite(delta)):
        raise ValueError(f"delta must be a finite number, got {delta!r}")
    if not (isinstance(coverage_fraction, (int, float)) and 0.0 < coverage_fraction <= 1.0):
        raise ValueError(f"coverage_fraction must be in (0, 1], got {coverage_fraction!r}")
    if len(tuple(mpc_budget)) != 2:
        raise ValueError(f"mpc_budget must be (plans, pieces), got {mpc_budget!r}")
    plans, pieces = (check_positive_int(v, k) for v, k in zip(mpc_budget, ("mpc_budget plans", "mpc_budget pieces")))
    if plans < n_constants:
        raise ValueError(f"mpc_budget plans must be at least the search's {n_constants} constant plans, got {plans}")
    return n, n_cov, check_seed(seed), (plans, pieces)


def select_value(scenario, candidates: str | Path | Sequence[str | Path], *, n_starts: int = 200, seed: int = 0,
                 members: Sequence[str] | None = None, filter_name: str = "switch", delta: float = 0.0,
                 mpc_budget: tuple[int, int] | None = None, workers: int | None = None, progress: bool = True,
                 n_coverage: int = 20000, coverage_fraction: float = 0.8, opponent_model: str = "typed",
                 fallback: str = "exact", stage: str = "value", spec: NetworkSpec | None = None,
                 adversary: Any = None, fallback_network: Any = None, shard_size: int = 500,
                 log: Callable[[str], None] | None = print) -> SelectionReport:
    """Play the league against each candidate V and choose one (see the module docstring for the rule).

    Args:
        scenario: a registered name or a scenario object.
        candidates: a directory of candidate files (``<work>/<stage>.candidates``), or a list of paths.
        n_starts: starts per candidate, drawn in its own Ω_δ.
        seed: the user's seed (streams ``selection``, ``selection_coverage``, ``selection_plans``).
        members: member names or groups (`toolbox.conformal.league_shards.MEMBER_GROUPS`); None: every member
            but the constant plans, which the search plays among its plans.
        filter_name: the filter each V is deployed in (`toolbox.filters.make_filter`).
        delta: δ, the filter's level and Ω_δ's.
        mpc_budget: (M plans, P pieces) of the model-predictive search, M at least its constant plans
            (`search_constants`); None: (max(16, constants + 7), 4).
        workers: rollout processes; 0 in this process, None one per available core. The report is the same.
        progress: the rejection sampler's progress bars.
        n_coverage: P_0 states of each candidate's coverage.
        coverage_fraction: the eligibility bar, in (0, 1], as a fraction of the median coverage.
        opponent_model: ``"typed"`` or ``"free"``.
        fallback: π^shield, ``"exact"`` or ``"network"``.
        stage: ``"value"`` (BeliefSF) or ``"physical_value"`` (the physical baseline).
        spec: the candidates' network spec (default: ``<work>/<stage>.json``, else the scenario's own network's
            with the width and depth of the candidates' weights).
        adversary: the learned league member (default: the scenario's, left out where it ships none).
        fallback_network: π_net (default: the scenario's).
        shard_size: starts per shard of a feedback member.
        log: one line per measured candidate (None: silent).

    Returns:
        The `SelectionReport`.

    Raises:
        ValueError: a bad ``n_starts``, ``n_coverage``, ``seed``, ``delta``, ``coverage_fraction``, ``mpc_budget``
            or ``stage``; an empty directory or list; a file that is not a candidate or does not fit the spec; a
            spec of several outputs; two candidates of one iteration; a V that is NaN on P_0; members that select
            no member.
    """
    from toolbox.rollout.opponents import check_opponent_model
    from toolbox.synthesis.pipeline import resolve_scenario

    check_opponent_model(opponent_model)
    files = candidate_files(candidates)
    sc = resolve_scenario(scenario)
    n_constants = len(search_constants(sc.opponent_control_dim))
    budget = (max(16, n_constants + 7), 4) if mpc_budget is None else mpc_budget
    n, n_cov, seed, (plans, pieces) = _check_arguments(n_starts, n_coverage, seed, stage, delta, coverage_fraction,
                                                       budget, n_constants)
    read_all = sorted(((f, _read_candidate(f)) for f in files), key=lambda pr: int(pr[1][1]["iteration"]))
    iterations = [int(read[1]["iteration"]) for _, read in read_all]
    if len(set(iterations)) != len(iterations):
        raise ValueError(f"candidates: two files of one iteration among {[str(f) for f in files]}")
    template = _template_spec(sc, stage, files, spec, read_all[0][1][0])
    if template.kind != "value" or template.output_dim != 1:
        raise ValueError(f"spec: selection compares plain ValueNetwork candidates (kind 'value', one output), got "
                         f"{template.to_dict()}")
    physical = stage == "physical_value"
    start = time.perf_counter()
    coverage_states = sc.sample_initial_states(n_cov, generator(seed, "selection_coverage")).states
    n_workers = worker_count(workers)
    executor = spawn_pool(n_workers) if n_workers > 0 else None
    setup = _Setup(sc, physical, filter_name, fallback, fallback_network,
                   _default_adversary(sc) if adversary is None else adversary,
                   None if members is None else tuple(members), plans, pieces, opponent_model, float(delta), n, seed,
                   coverage_states, executor, check_positive_int(shard_size, "shard_size"), progress)
    rows = []
    try:
        for path, read in read_all:
            rows.append(_measure(setup, path, template, read))
            if log is not None:
                r = rows[-1]
                log(f"iteration {r.iteration}: coverage {r.coverage:.4f}, per-start worst {r.worst:.4f} "
                    f"({r.wall_time_s:.0f} s)")
    finally:
        if executor is not None:
            executor.shutdown()
    chosen_rows, reference, chosen = _choose(rows, float(coverage_fraction))
    return SelectionReport(scenario=sc.name, stage=stage, stream=SELECTION_STREAM, seed=seed, n_starts=n,
                           n_coverage=n_cov, delta=float(delta), filter=filter_name, opponent_model=opponent_model,
                           members=tuple(setup.played), mpc_plans=plans if "mpc_search" in setup.played else 0,
                           mpc_pieces=pieces if "mpc_search" in setup.played else 0,
                           mpc_constants=n_constants if "mpc_search" in setup.played else 0,
                           coverage_fraction=float(coverage_fraction), reference_coverage=reference,
                           rows=tuple(chosen_rows), chosen_iteration=chosen, commit=git_commit(),
                           wall_time_s=round(time.perf_counter() - start, 1))


def write_selected(report: SelectionReport, work_dir: str | Path, stage: str = "value", *,
                   candidates: str | Path | None = None) -> Path:
    """Make the chosen candidate the finished artifact of ``stage`` in ``work_dir``.

    ``<work>/<stage>.safetensors`` (and ``.json``) get the chosen weights, in the finished stage's network spec, with
    its metadata kept (command, seed, commit, cache key, metrics) plus ``"selection": report.to_dict()``. The value
    stages have no network input, so their cache key does not depend on the weights: ``toolbox train --work-dir W``
    finds the stage finished and trains the downstream stages (fallback, adversary, h_L) from the selected V.

    Args:
        report: a `select_value` report of this stage's candidates.
        work_dir: the training work directory.
        stage: the stage whose artifact is replaced.
        candidates: the directory holding the chosen file (default ``<work>/<stage>.candidates``).

    Returns:
        The artifact's path.

    Raises:
        ValueError: no eligible candidate; the stage is not finished in ``work_dir`` (nothing to replace); the report
            is of another stage or scenario; the chosen file is missing or its content is not the one measured; or a
            finished downstream stage was trained from another V (delete it first: the pipeline would refuse it).
    """
    work = Path(work_dir)
    row = report.chosen
    if report.stage != stage:
        raise ValueError(f"stage: the report compares {report.stage!r} candidates, not {stage!r}")
    artifact = check_finished_stage(work, stage)
    meta = json.loads(artifact.with_suffix(".json").read_text())
    if meta.get("scenario") != report.scenario:
        raise ValueError(f"report: it selects for scenario {report.scenario!r}, {artifact} is of {meta.get('scenario')!r}")
    path = Path(candidates or work / f"{stage}.candidates") / row.file
    if not path.is_file():
        raise ValueError(f"candidates: the chosen candidate {path} does not exist")
    tensors, _, sha = _read_candidate(path)
    if sha != row.sha256:
        raise ValueError(f"candidates: {path} is not the file the report measured (sha256 {sha[:12]} ≠ {row.sha256[:12]})")
    net = build_network(NetworkSpec.from_dict(meta["spec"]), _unused_features)  # only its weights are written
    try:
        net.load_state_dict(tensors)
    except RuntimeError as error:
        raise ValueError(f"candidates: {path} does not fit the network spec of {artifact}: {error}") from error
    stale = _stale_downstream(work, stage, network_hash(net))
    if stale:
        raise ValueError(f"work_dir: {', '.join(stale)} in {work} were trained from the previous {stage}; delete them "
                         f"(with their .json) so that `toolbox train` retrains them from the selected one")
    meta.pop("spec", None)
    meta["selection"] = report.to_dict()
    save_network(net, artifact, meta)
    return artifact


def check_finished_stage(work_dir: str | Path, stage: str = "value") -> Path:
    """The artifact `write_selected` would replace: ``<work>/<stage>.safetensors``.

    Raises:
        ValueError: the stage is not finished in ``work_dir`` (no artifact with its ``.json``).
    """
    artifact = Path(work_dir) / f"{stage}.safetensors"
    if not (artifact.exists() and artifact.with_suffix(".json").exists()):
        raise ValueError(f"work_dir: stage {stage!r} is not finished in {work_dir} (no {artifact.name} with its .json): "
                         f"let `toolbox train` finish it, then select")
    return artifact


def _unused_features(states: torch.Tensor) -> torch.Tensor:
    """The feature map of a network that is written, never evaluated (a network's hash does not read its features)."""
    raise RuntimeError("this network is only written; load it with its scenario's features to evaluate it")


def _stale_downstream(work: Path, stage: str, new_hash: str) -> list[str]:
    """The finished stages of ``work`` that record ``stage`` as an input with another hash than ``new_hash``."""
    stale = []
    for meta_path in sorted(work.glob("*.json")):
        try:
            inputs = json.loads(meta_path.read_text()).get("inputs") or {}
        except (ValueError, AttributeError):
            continue
        recorded = inputs.get(stage) if isinstance(inputs, dict) else None
        # a "shipped:" hash is stale too: with the stage finished here the pipeline hashes the work dir's network
        if recorded is not None and recorded != new_hash and meta_path.with_suffix(".safetensors").exists():
            stale.append(meta_path.stem)
    return stale
