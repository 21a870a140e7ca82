"""Small games with exact values: the oracle of the toolbox's own Bellman operator, and what V gets wrong.

Three games, each declared with the public API (:class:`~toolbox.scenarios.ScenarioDeclaration`) and solved by
:func:`toolbox.synthesis.oracle.solve_oracle` on a grid:

* ``corridor`` (4-D: x_e, x_o, b(calm), b(rogue)): the shipped corridor's declaration, with training states. Its
  values are known in closed form: with the rogue type implausible V = 1 − max(|r|, 0.1) (the calm game), with
  it plausible every state of P_0 is lost within the horizon. The positions move on a 5 cm lattice, so the
  oracle is exact.
* ``pursuit`` (4-D: x_e, x_o, b(left), b(right)): the ego must stay within 1 m of an opponent whose hidden type
  drifts left (U = [−1.5, 0.5] m/s) or right ([−0.5, 1.5]); the ego's |u_e| ≤ 1 m/s cancels neither type's
  escape in its own direction, so the belief decides which side is lost. The boxes' centres differ, so the
  belief moves (one step changes its log-odds by u_o), and positions and log-odds live on lattices the grid
  holds (5 cm, 0.5): the oracle is exact on P_0, whose beliefs and positions are drawn on those lattices.
* ``crossing`` (5-D: p, v, y, b(cross), b(wait), T = 20): a 1-D double-integrator car (a ∈ [−4, 2] m/s²) drives
  through a crossing where a pedestrian either crosses ([0.5, 1.5] m/s) or waits ([−0.5, 0.5]). The successors
  fall between the nodes, so the oracle is the exact value of the grid game, and its distance to the true one
  is measured by refining the grid.

``python examples/oracle_games.py`` solves each game at its full resolution, prints the oracle's facts and the
sign errors of the closed-form and oracle-derived values, and, with ``--train SECONDS``, trains V with
:func:`~toolbox.synthesis.value_iteration.train_value` for that many seconds and reports its sign errors (the
baseline of issue 21): see docs/concepts/oracle.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
import torch

from toolbox.belief.hypotheses import BoxTypeHypotheses
from toolbox.dynamics.joint import InteractionSystem
from toolbox.dynamics.particle import velocity_particle
from toolbox.dynamics.system import DiscreteSystem
from toolbox.scenarios.corridor import CorridorScenario
from toolbox.scenarios.declaration import DeclaredScenario, ScenarioDeclaration
from toolbox.synthesis.oracle import OracleGrid, OracleValue, solve_oracle
from toolbox.synthesis.sign_errors import SignErrors, sign_errors

__all__ = ["OracleGame", "corridor_game", "pursuit_game", "crossing_game", "GAMES", "logit_nodes", "main"]


@dataclass(frozen=True)
class OracleGame:
    """A small game with its oracle grid.

    Attributes:
        name: the game's name.
        declaration: the game, declared with the public API.
        grid: ``(scenario, resolution) -> OracleGrid``; resolution 1 is the full grid, 2 halves every axis' nodes.
        horizon: T, the steps to go of the true value.
        notes: what is known about its values.
    """

    name: str
    declaration: ScenarioDeclaration
    grid: Callable[[DeclaredScenario, int], OracleGrid]
    horizon: int
    notes: str = ""

    def scenario(self, dtype: torch.dtype = torch.float64) -> DeclaredScenario:
        """The game's scenario (float64 by default: the oracle's lattices stay exact)."""
        return DeclaredScenario(self.declaration, dtype=dtype)

    def solve(self, scenario: DeclaredScenario | None = None, *, resolution: int = 1, gamma: float = 1.0,
              horizon: int | None = None, progress: bool = True, **options) -> OracleValue:
        """The oracle at γ (default 1) with ``horizon`` steps to go (default: the game's T)."""
        sc = scenario or self.scenario()
        steps = self.horizon if horizon is None and gamma == 1.0 else horizon
        return solve_oracle(sc, self.grid(sc, resolution), gamma=gamma, horizon=steps, progress=progress, **options)


def _lattice(low: float, high: float, step: float) -> np.ndarray:
    return np.round(low + step * np.arange(int(round((high - low) / step)) + 1), 10)


def logit_nodes(low: float, high: float, step: float) -> np.ndarray:
    """Beliefs b = 1 / (1 + e^(−l)) on the log-odds lattice l ∈ [low, high] with ``step``."""
    return 1.0 / (1.0 + np.exp(-_lattice(low, high, step)))


# ---- the corridor ----------------------------------------------------------------------------------------------
def _corridor_training_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """x_o ~ U[−5, 5], r ~ U[−1.5, 1.5], b(rogue) ~ U[0, 1]: wider than P_0 in r and the belief."""
    x_o = rng.uniform(-5.0, 5.0, n)
    r = rng.uniform(-1.5, 1.5, n)
    b = rng.uniform(0.0, 1.0, n)
    return np.column_stack([x_o + r, x_o, 1.0 - b, b])


def _corridor_grid(scenario: DeclaredScenario, resolution: int) -> OracleGrid:
    """x_e, x_o on the 5 cm lattice over [−6, 6] (every successor is a node), b(rogue) at 0, just below ε, ε, 1:
    V is constant in b on either side of ε, so its interpolation is exact there."""
    eps = float(scenario.default_thresholds[0])
    x = _lattice(-6.0, 6.0, 0.05 * resolution)
    return OracleGrid(scenario, [x, x], [[0.0, eps - 1e-9, eps, 1.0]])


def corridor_game() -> OracleGame:
    """The shipped corridor, made trainable by a declared training distribution."""
    base = CorridorScenario().declaration
    declaration = dataclasses.replace(base, training_states=_corridor_training_states, version="oracle-1")
    return OracleGame(name="corridor", declaration=declaration, grid=_corridor_grid, horizon=base.horizon,
                      notes="b(rogue) < ε: V = 1 − max(|r|, 0.1); b(rogue) ≥ ε: V < 0 on |r| ≤ 1 (every rogue trial "
                            "fails); at γ = 0.8 V ≥ 0 on |r| ≤ 0.4 with rogue plausible")


# ---- the pursuit with a hidden drift ------------------------------------------------------------------------------
@dataclass(frozen=True)
class PursuitParameters:
    """The pursuit game: an ego keeps within ``reach_m`` of an opponent that drifts left or right."""

    dt_s: float = 0.1
    ego_speed_mps: float = 1.0
    fast_mps: float = 1.5            # the drift type's speed in its own direction
    slow_mps: float = 0.5            # and the other way
    sigma_mps: float = 1.0           # the likelihood's σ: one step moves the log-odds by u_o (centres ±0.5)
    threshold: float = 0.1           # ε
    reach_m: float = 1.0
    task_mps: float = 0.5            # π_task: patrol right at half speed
    horizon_steps: int = 10
    prior_logit_max: float = 3.0     # b_0's log-odds on the 0.5 lattice in [−this, this]


def _pursuit_training_states(n: int, rng: np.random.Generator) -> np.ndarray:
    x_o = rng.uniform(-1.0, 1.0, n)
    r = rng.uniform(-1.5, 1.5, n)
    b = 1.0 / (1.0 + np.exp(-rng.uniform(-6.0, 6.0, n)))
    return np.column_stack([x_o + r, x_o, 1.0 - b, b])


def _pursuit_prior(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """x_o, r on the 5 cm lattice (x_o ∈ [−0.5, 0.5], r ∈ [−1, 1]), log-odds of b(right) on the 0.5 lattice in
    [−3, 3], θ* ~ b_0."""
    x_o = 0.05 * rng.integers(-10, 11, n)
    r = 0.05 * rng.integers(-20, 21, n)
    b = 1.0 / (1.0 + np.exp(-0.5 * rng.integers(-6, 7, n)))
    theta = (rng.uniform(size=n) < b).astype(np.int64)
    return np.column_stack([x_o + r, x_o, 1.0 - b, b]), theta


def _pursuit_done(states: torch.Tensor) -> torch.Tensor:
    return states[..., 0] >= 2.0


def _pursuit_grid(scenario: DeclaredScenario, resolution: int) -> OracleGrid:
    """x_e on the 5 cm lattice over [−2.6, 2.6] and x_o over [−2.1, 2.1] (T = 10 steps of at most 10 and 15 cm
    from P_0 stay inside), b(right) at 0, 1 and on the log-odds lattice [−13.5, 13.5] step 0.5 (one step moves the
    log-odds by u_o ∈ 0.5 ℤ; the belief floor keeps it inside [0, 1])."""
    beliefs = np.concatenate([[0.0], logit_nodes(-13.5, 13.5, 0.5 * resolution), [1.0]])
    return OracleGrid(scenario, [_lattice(-2.6, 2.6, 0.05 * resolution), _lattice(-2.1, 2.1, 0.05 * resolution)],
                      [beliefs])


def pursuit_declaration(p: PursuitParameters | None = None) -> ScenarioDeclaration:
    """The pursuit game declared with the public API."""
    p = p or PursuitParameters()
    ego = dataclasses.replace(velocity_particle(dt_s=p.dt_s, velocity_low_mps=(-p.ego_speed_mps,),
                                                velocity_high_mps=(p.ego_speed_mps,), dimension=1),
                              state_names=("x_e",), control_names=("u_e",))
    opponent = dataclasses.replace(velocity_particle(dt_s=p.dt_s, velocity_low_mps=(-p.fast_mps,),
                                                     velocity_high_mps=(p.fast_mps,), dimension=1),
                                   state_names=("x_o",), control_names=("u_o",))
    x = ca.SX.sym("x", 2)
    type_box = ca.Function("type_box", [x], [ca.SX(ca.DM([[-p.fast_mps], [-p.slow_mps]])),
                                             ca.SX(ca.DM([[p.slow_mps], [p.fast_mps]]))], ["x"], ["low", "high"])
    hypotheses = BoxTypeHypotheses(family_names=("drift",), member_names=(("left", "right"),), type_box=type_box,
                                   likelihood_sigma=p.sigma_mps, thresholds=(p.threshold,))
    z = ca.SX.sym("z", 4)
    margin = ca.Function("margin", [z], [p.reach_m - ca.fabs(z[0] - z[1])], ["z"], ["g"])
    task = ca.Function("task_policy", [z], [ca.SX(p.task_mps)], ["z"], ["u_e"])
    return ScenarioDeclaration(
        name="oracle_pursuit", system=InteractionSystem(ego=ego, opponent=opponent, hypotheses=hypotheses),
        margin=margin, task_policy=task, draw_prior=_pursuit_prior, horizon=p.horizon_steps,
        task_completed=_pursuit_done, layout={"ego": slice(0, 1), "opponent": slice(1, 2), "belief": slice(2, 4)},
        training_states=_pursuit_training_states, parameters=p, version="1")


def pursuit_game() -> OracleGame:
    """The pursuit with a hidden drift (the issue's '4-D game of our own')."""
    return OracleGame(name="pursuit", declaration=pursuit_declaration(), grid=_pursuit_grid, horizon=10,
                      notes="exact on P_0 (positions and log-odds on the grid's lattices)")


# ---- the crossing ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CrossingParameters:
    """A 1-D car (double integrator) at a crossing, and a pedestrian who crosses or waits."""

    dt_s: float = 0.1
    accel_low: float = -4.0
    accel_high: float = 2.0
    speed_max_mps: float = 5.0
    pedestrian_low_mps: float = -0.5
    pedestrian_high_mps: float = 1.5
    cross: tuple[float, float] = (0.5, 1.5)
    wait: tuple[float, float] = (-0.5, 0.5)
    sigma_mps: float = 0.5
    threshold: float = 0.1
    car_half_m: float = 1.5          # collision iff |p| < this and |y| < pedestrian_half_m
    pedestrian_half_m: float = 1.0
    horizon_steps: int = 20


def _crossing_prior(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """p ~ U[−6, −2], v ~ U[3, 5], y ~ U[−3.5, −2], the log-odds of b(wait) in {−2, 0, 2}, θ* ~ b_0."""
    p = rng.uniform(-6.0, -2.0, n)
    v = rng.uniform(3.0, 5.0, n)
    y = rng.uniform(-3.5, -2.0, n)
    wait = 1.0 / (1.0 + np.exp(-2.0 * rng.integers(-1, 2, n)))
    theta = np.where(rng.uniform(size=n) < wait, 1, 0)
    return np.column_stack([p, v, y, 1.0 - wait, wait]), theta


def _crossing_training_states(n: int, rng: np.random.Generator) -> np.ndarray:
    p = rng.uniform(-9.0, 2.0, n)
    v = rng.uniform(0.0, 5.0, n)
    y = rng.uniform(-4.0, 2.0, n)
    b = 1.0 / (1.0 + np.exp(-rng.uniform(-6.0, 6.0, n)))
    return np.column_stack([p, v, y, b, 1.0 - b])


def _crossing_done(states: torch.Tensor) -> torch.Tensor:
    return states[..., 0] >= 3.0


def _crossing_grid(scenario: DeclaredScenario, resolution: int) -> OracleGrid:
    """p ∈ [−7, 9] at 25 cm, v ∈ [0, 5] at 0.5 m/s, y ∈ [−5, 2] at 25 cm (``resolution`` multiplies each
    spacing), b(wait) at 0, 1 and on the log-odds lattice [−14, 14] step 2 (one step moves the log-odds by
    2 − 4 u_o ∈ 2 ℤ at the candidates)."""
    h = 0.25 * resolution
    beliefs = np.concatenate([[0.0], logit_nodes(-14.0, 14.0, 2.0), [1.0]])
    return OracleGrid(scenario, [_lattice(-7.0, 9.0, h), _lattice(0.0, 5.0, 2 * h), _lattice(-5.0, 2.0, h)],
                      [beliefs])


def crossing_declaration(c: CrossingParameters | None = None) -> ScenarioDeclaration:
    """The crossing game declared with the public API (the belief's first member is "cross")."""
    c = c or CrossingParameters()
    s, a = ca.SX.sym("s", 2), ca.SX.sym("a", 1)
    a_clip = ca.fmin(ca.fmax(a, c.accel_low), c.accel_high)
    v_next = ca.fmin(ca.fmax(s[1] + c.dt_s * a_clip, 0.0), c.speed_max_mps)
    car = DiscreteSystem(step=ca.Function("car_step", [s, a], [ca.vertcat(s[0] + c.dt_s * s[1], v_next)],
                                          ["x", "u"], ["x_next"]),
                         state_names=("p", "v"), control_names=("a",), control_low=(c.accel_low,),
                         control_high=(c.accel_high,), dt_s=c.dt_s)
    pedestrian = dataclasses.replace(velocity_particle(dt_s=c.dt_s, velocity_low_mps=(c.pedestrian_low_mps,),
                                                       velocity_high_mps=(c.pedestrian_high_mps,), dimension=1),
                                     state_names=("y",), control_names=("u_y",))
    x = ca.SX.sym("x", 3)
    type_box = ca.Function("type_box", [x], [ca.SX(ca.DM([[c.cross[0]], [c.wait[0]]])),
                                             ca.SX(ca.DM([[c.cross[1]], [c.wait[1]]]))], ["x"], ["low", "high"])
    hypotheses = BoxTypeHypotheses(family_names=("intent",), member_names=(("cross", "wait"),), type_box=type_box,
                                   likelihood_sigma=c.sigma_mps, thresholds=(c.threshold,))
    z = ca.SX.sym("z", 5)
    g = ca.fmin(ca.fmax(ca.fabs(z[0]) - c.car_half_m, ca.fabs(z[2]) - c.pedestrian_half_m), 1.0)
    margin = ca.Function("margin", [z], [g], ["z"], ["g"])
    task = ca.Function("task_policy", [z], [ca.SX(0.0)], ["z"], ["u_e"])  # cruise
    return ScenarioDeclaration(
        name="oracle_crossing", system=InteractionSystem(ego=car, opponent=pedestrian, hypotheses=hypotheses),
        margin=margin, task_policy=task, draw_prior=_crossing_prior, horizon=c.horizon_steps,
        task_completed=_crossing_done, layout={"ego": slice(0, 2), "opponent": slice(2, 3), "belief": slice(3, 5)},
        training_states=_crossing_training_states, parameters=c, version="1")


def crossing_game() -> OracleGame:
    """The double-integrator car at a crossing with a pedestrian of two intents."""
    return OracleGame(name="crossing", declaration=crossing_declaration(), grid=_crossing_grid, horizon=20,
                      notes="the grid game's exact value; its gap to the true one measured by refinement")


GAMES: dict[str, Callable[[], OracleGame]] = {"corridor": corridor_game, "pursuit": pursuit_game,
                                              "crossing": crossing_game}


# ---- measurements ----------------------------------------------------------------------------------------------
def reliable_states(oracle: OracleValue, states: torch.Tensor) -> torch.Tensor:
    """The rows of ``states`` whose value the grid's edge never entered."""
    return states[oracle.edge_depth(states) >= oracle.iterations]


def measure(value, oracle: OracleValue, scenario: DeclaredScenario, *, n: int = 4000, band: float = 0.1,
            seed: int = 0) -> dict[str, SignErrors]:
    """V's sign errors on P_0 and on the band |V*| < band of the grid's nodes (edge-free rows only)."""
    p0 = reliable_states(oracle, scenario.sample_initial_states(n, seed).states)
    nodes = reliable_states(oracle, oracle.grid.states().to(scenario.dtype))
    return {"p0": sign_errors(value, oracle, p0), "band": sign_errors(value, oracle, nodes, band=band)}


class _TrainableGame(DeclaredScenario):
    """A declared game with the training capability, for a toolbox whose declared scenarios lack it: features
    (z, g, the plausibility indicators) and the declared training states."""

    FEATURES = ("belief_features",)

    def feature_function(self, name: str):
        from toolbox.symbolic.adapters import SingleOutput

        if name not in self.FEATURES:
            raise ValueError(f"unknown feature set {name!r}; expected one of {self.FEATURES}")
        d = self.declaration
        z = ca.SX.sym("z", d.state_dim)
        (g,) = d.margin.call([z])[:1]
        np_ = int(d.system.physical_dim)
        eps = d.system.hypotheses.thresholds
        slices = d.system.hypotheses.family_slices()
        plausible = [ca.if_else(z[np_ + s.start + m] >= eps[f], 1.0, 0.0) for f, s in enumerate(slices)
                     for m in range(s.stop - s.start)]
        return SingleOutput(self.lower(ca.Function("features", [z], [ca.vertcat(z, g, *plausible)], ["z"], ["phi"])))

    def draw_training_states(self, n: int, rng: np.random.Generator) -> torch.Tensor:
        assert self.declaration.training_states is not None
        return torch.as_tensor(self.declaration.training_states(n, rng), dtype=self.dtype, device=self.device)


def train_baseline(game: OracleGame, seconds: float, *, seed: int = 0, log=print, **overrides):
    """V from :func:`~toolbox.synthesis.value_iteration.train_value` with the short preset's value settings and a
    budget of ``seconds`` (float32, as the pipeline trains); ``overrides`` replace settings fields (e.g. the
    conservative options of :mod:`toolbox.synthesis.conservative`)."""
    from toolbox.synthesis.pipeline import PRESETS
    from toolbox.synthesis.value_iteration import train_value

    from toolbox.scenarios.capabilities import Trainable, supports

    settings = dataclasses.replace(PRESETS["short"].value, time_budget_s=float(seconds), seed=seed, **overrides)
    sc = game.scenario(torch.float32)
    if not supports(sc, Trainable):
        sc = _TrainableGame(game.declaration, dtype=torch.float32)
    return train_value(sc, settings, progress=False, log=log), settings


def parse_overrides(items: list[str]) -> dict:
    """``["field=literal", ...]`` -> ``{field: value}`` (each value a Python literal; a bare word is a string).

    Raises:
        ValueError: an item without ``=``.
    """
    import ast

    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        try:
            out[key.strip()] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key.strip()] = text
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="*", default=list(GAMES), choices=list(GAMES))
    parser.add_argument("--resolution", type=int, default=1, help="1: the full grid; 2: every other node")
    parser.add_argument("--train", type=float, default=0.0, help="also train V for this many seconds per game")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="with --train: replace a value-iteration settings field (a Python literal), e.g. "
                             "--set value_head=min_margin --set horizon_heads=10")
    parser.add_argument("--json", default=None, help="write the measurements here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    report: dict = {}
    for name in args.games:
        game = GAMES[name]()
        sc = game.scenario()
        start = time.perf_counter()
        oracle = game.solve(sc, resolution=args.resolution)
        entry: dict = {"nodes": oracle.grid.size, "seconds": round(time.perf_counter() - start, 1),
                       "iterations": oracle.iterations}
        coarse = game.solve(sc, resolution=2 * args.resolution, progress=False)
        p0 = reliable_states(oracle, sc.sample_initial_states(4000, 0).states)
        entry["refinement_gap_p0"] = float((coarse(p0) - oracle(p0)).abs().max())
        entry["p0_lost_fraction"] = float((oracle(p0) < 0).double().mean())
        bias = {"oracle": oracle, "coarse_oracle": coarse, "oracle+0.05": lambda z: oracle(z) + 0.05,
                "oracle-0.05": lambda z: oracle(z) - 0.05}
        for label, v in bias.items():
            entry[label] = {k: s.as_dict() for k, s in measure(v, oracle, sc).items()}
        if args.train > 0:
            result, settings = train_baseline(game, args.train, log=lambda s: None, **parse_overrides(args.set))
            net = result.value
            entry["trained"] = {"seconds": args.train, "iterations": result.iterations, "targets": result.targets,
                                "best_score": result.best_score,
                                **{k: s.as_dict() for k, s in measure(lambda z: net(z.float()).double(), oracle, sc)
                                   .items()}}
        report[name] = entry
        print(json.dumps({name: entry}, indent=1, default=lambda o: None if isinstance(o, float) and math.isnan(o)
                         else str(o)))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return report


if __name__ == "__main__":
    main()
