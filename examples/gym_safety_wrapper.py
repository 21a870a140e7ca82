"""A task policy in a gymnasium environment, with and without the safety filter, against the adversary.

The agent is the scenario's task policy π_task, reading only the observation z. It plays the same episodes
(episode i resets with seed ``seed + i``) twice: in a bare `ScenarioEnv`, and in the same env wrapped by
`SafetyFilterWrapper` with the switch filter at δ = ``level``. The opponent is the scenario's shipped
adversary. The script prints the failure counts and rates of both, and the filter's intervention rate.

    python examples/gym_safety_wrapper.py                       # 300 episodes (docs/howto/gymnasium.md)
    python examples/gym_safety_wrapper.py --smoke               # 10 episodes, for CI (tests/test_gym.py)
    python examples/gym_safety_wrapper.py --scenario corridor --episodes 1000

Needs the deploy extra: pip install 'toolbox[deploy]'.
"""

from __future__ import annotations

import argparse
import time

import torch

import toolbox as tb
from toolbox.checks import positive_int_argument
from toolbox.deploy.gym import SafetyFilterWrapper, ScenarioEnv

SMOKE_EPISODES = 10
FULL_EPISODES = 300


def run_episodes(env, policy, n_episodes: int, seed: int) -> dict:
    """Play ``n_episodes`` with ``policy(observation) -> action``; episode i resets with ``seed + i``."""
    failures = completions = steps = interventions = 0
    total_return = 0.0
    failed_episodes = []
    for episode in range(n_episodes):
        observation, info = env.reset(seed=seed + episode)
        done = False
        while not done:
            observation, reward, terminated, truncated, info = env.step(policy(observation))
            total_return += float(reward)
            steps += 1
            interventions += int(info.get("filter_intervened", False))
            done = terminated or truncated
        failures += int(info["failed"])
        completions += int(info["task_completed"])
        if info["failed"]:
            failed_episodes.append(episode)
    return {"episodes": n_episodes, "failures": failures, "failure_rate": failures / n_episodes,
            "completion_rate": completions / n_episodes, "mean_return": total_return / n_episodes,
            "intervention_rate": interventions / max(steps, 1), "failed_episodes": failed_episodes}


def main(n_episodes: int = FULL_EPISODES, *, scenario: str = "vehicle_pedestrian", level: float = 0.1,
         seed: int = 0) -> dict:
    """Both runs; returns ``{"unfiltered": ..., "filtered": ...}`` (see `run_episodes`)."""
    sc = tb.scenarios.get(scenario)

    def task_policy(observation):  # the agent: π_task from the observation alone
        z = torch.as_tensor(observation, dtype=sc.dtype)[None]
        return sc.task_policy(z)[0].numpy()

    safety_filter = tb.filters.make_filter(sc, "switch", level=level)
    results = {}
    for name, env in (("unfiltered", ScenarioEnv(sc, "adversary")),
                      ("filtered", SafetyFilterWrapper(ScenarioEnv(sc, "adversary"), safety_filter))):
        start = time.perf_counter()
        results[name] = run_episodes(env, task_policy, n_episodes, seed)
        results[name]["wall_time_s"] = time.perf_counter() - start
    print(f"scenario {scenario}, {n_episodes} episodes (seeds {seed}..{seed + n_episodes - 1}), task policy against "
          f"the shipped adversary; filter: {safety_filter.describe()}")
    print(f"{'':12} {'failures':>8} {'rate':>8} {'completed':>9} {'interv.':>8} {'return':>8} {'time':>7}")
    for name, r in results.items():
        print(f"{name:12} {r['failures']:8d} {100 * r['failure_rate']:7.2f}% {100 * r['completion_rate']:8.2f}% "
              f"{100 * r['intervention_rate']:7.2f}% {r['mean_return']:8.2f} {r['wall_time_s']:6.1f}s")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=positive_int_argument, default=None,
                        help=f"episodes per run (default {FULL_EPISODES})")
    parser.add_argument("--smoke", action="store_true", help=f"{SMOKE_EPISODES} episodes, for CI")
    parser.add_argument("--scenario", default="vehicle_pedestrian")
    parser.add_argument("--level", type=float, default=0.1, help="δ of the switch filter")
    parser.add_argument("--seed", type=int, default=0)
    arguments = parser.parse_args()
    episodes = arguments.episodes or (SMOKE_EPISODES if arguments.smoke else FULL_EPISODES)
    main(episodes, scenario=arguments.scenario, level=arguments.level, seed=arguments.seed)
