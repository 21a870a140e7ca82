"""``toolbox simulate``: N batched closed-loop trials of the running example, with a summary."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from toolbox.rollout import NominalOpponent, rollout
from toolbox.scenarios.capabilities import FilterNetworks, ProvidesNetworks, require

__all__ = ["SimulationSummary", "simulate"]


@dataclass(frozen=True)
class SimulationSummary:
    """Rates over N closed-loop trials (safe rate and completion counted independently)."""

    n: int
    seed: int
    filter: str
    opponent: str
    safe_rate: float
    completion_rate: float
    inference_failure_rate: float
    safe_rate_given_inference_held: float
    intervention_rate: float
    solver_failures: int
    wall_time_s: float
    scenario: str = "vehicle_pedestrian"
    opponent_model: str = "typed"
    mean_progress: float = float("nan")

    def to_dict(self) -> dict:
        return asdict(self)

    def report(self) -> str:
        return "\n".join([
            f"scenario {self.scenario}, N = {self.n}, seed = {self.seed}, T = 100 steps, "
            f"{self.opponent_model} opponent model",
            f"ego:      task policy with {self.filter}",
            f"opponent: {self.opponent}",
            f"safe rate              {100 * self.safe_rate:7.2f} %",
            f"  when inference held  {100 * self.safe_rate_given_inference_held:7.2f} %",
            f"task completion        {100 * self.completion_rate:7.2f} %",
            f"inference failure rate {100 * self.inference_failure_rate:7.2f} %",
            f"intervention rate      {100 * self.intervention_rate:7.2f} % of steps",
            f"progress by T          {self.mean_progress:7.1f}",
            f"solver failures        {self.solver_failures}",
            f"wall time              {self.wall_time_s:7.1f} s",
        ])


def simulate(*, n_samples: int, seed: int, filter_name: str = "none", level: float = 0.0,
             opponent_name: str = "nominal", physical: bool = False, progress: bool = True,
             fallback: str = "exact", scenario: str = "vehicle_pedestrian",
             opponent_model: str = "typed") -> SimulationSummary:
    """Closed-loop trials from P_0 of the registered ``scenario``'s task policy (optionally filtered)
    against an opponent (as :meth:`~toolbox.scenarios.InteractionScenario.sampled_opponent` makes it act).

    ``n_samples`` is N, the number of trials. ``fallback`` selects π^shield of the filter: "exact" (max–min
    over E(z) plus the network) or "network".

    Raises:
        ValueError: if ``n_samples`` is not a positive integer, or on an unknown name.
    """
    from tqdm.auto import tqdm

    from toolbox import scenarios
    from toolbox.checks import check_positive_int
    from toolbox.rollout.opponents import FreeOpponent, check_opponent_model, free_adversary

    n = check_positive_int(n_samples, "n_samples")
    check_opponent_model(opponent_model)
    free = opponent_model == "free"
    sc = scenarios.get(scenario)
    rng = np.random.default_rng(seed)
    init = sc.sample_initial_states(n, rng)
    if filter_name == "none":
        flt, ftext = None, "no filter"
    else:
        from toolbox.filters import make_filter

        flt = make_filter(sc, filter_name, level=level, physical=physical, fallback=fallback)
        ftext = flt.describe()
    if opponent_name == "nominal":
        opp = sc.sampled_opponent(FreeOpponent(sc, NominalOpponent(sc)) if free else NominalOpponent(sc))
        otext = opp.describe() + (" (scripted)" if free else " (scripted; projected into A*)")
    elif opponent_name == "greedy":
        from toolbox.rollout import GreedyOpponent
        from toolbox.rollout.league import filtered_task_policy

        value = require(sc, FilterNetworks, purpose="the greedy opponent").value
        opp = sc.sampled_opponent(GreedyOpponent(sc, value, filtered_task_policy(sc, flt), opponent_model=opponent_model))
        otext = opp.describe() + ", anticipating the filtered ego action"
    elif opponent_name == "adversary" and free:
        from toolbox.filters import make_filter

        target = flt if flt is not None else make_filter(sc, "switch", level=level, physical=physical, fallback=fallback)
        opp = sc.sampled_opponent(free_adversary(sc, target))
        otext = opp.describe() + (" (of the filter's V)" if flt is not None else " (of the shipped switch filter's V)")
    elif opponent_name == "adversary":
        opp = require(sc, ProvidesNetworks, purpose="the shipped adversary").adversary
        otext = "shipped adversarial policy π_o(z, θ*), projected into A*"
    else:
        raise ValueError(f"opponent_name must be nominal, adversary or greedy, got {opponent_name!r}")
    start = time.perf_counter()
    with tqdm(total=sc.horizon, desc="simulate", unit="step", disable=not progress) as bar:
        result = rollout(sc, flt, opp, init, progress=bar.update)
    elapsed = time.perf_counter() - start
    held = ~result.inference_failed
    safe_held = float((~result.unsafe[held]).float().mean()) if bool(held.any()) else float("nan")
    return SimulationSummary(
        n=n, seed=seed, filter=ftext, opponent=otext, safe_rate=result.safe_rate,
        completion_rate=result.completion_rate, inference_failure_rate=result.inference_failure_rate,
        safe_rate_given_inference_held=safe_held,
        intervention_rate=float(result.interventions.float().mean()) / sc.horizon,
        solver_failures=int(result.solver_failures.sum()), wall_time_s=elapsed, scenario=scenario,
        opponent_model=opponent_model, mean_progress=result.mean_progress,
    )
