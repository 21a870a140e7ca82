"""The learned safety value as a constraint inside an MPC: CasADi ``Opti`` with IPOPT, as a certifiable filter.

At a state z with task action u_task, the MPC solves over the ego controls u_0, …, u_{H−1} and a slack s

    min   Σ_t ‖u_t − u_task‖²  +  q Σ_{t=1..H} ‖x_t − x̄_t‖²  +  ρ s
    s.t.  V(F(z, u_0, u_o^k)) ≥ δ + margin − s     for every valid candidate u_o^k of Û(z)   (paper eq. 5)
          u_t in the ego control box,  s ≥ 0,

where x_t is the ego's own state under u_0, …, u_{t−1} (x_1 is the ego part of F) and x̄_t the same under
clip(u_task) held constant (the task's predicted ego path; the cost is zero there). V is the CasADi Function of
the learned network, :func:`toolbox.networks.to_casadi` (its feature map composed in); F is
``scenario.system.joint_step()``, split into its ego part ``ego_step()`` (symbolic in u_0) and its opponent and
belief part ``opponent_step()`` (numeric: z is known, so the k successors (x_o', b') are evaluated once per
solve). ρ s is an exact penalty: where the hard problem is feasible the slack is 0, and where it is not IPOPT
still converges (to the action with the best worst case), and the row is reported infeasible.

Each call, per row (:meth:`MPCFilter.solve`):

1. clip(u_task) is checked as the switch filter checks it (``toolbox.filters.SwitchFilter``, the same V, π^shield,
   bound and δ). Where it passes it is kept: u_t = clip(u_task) with s = 0 has zero cost, so it *is* the MPC's
   optimum, and no NLP is solved.
2. Where it fails and π^shield's action passes the constraint (``screen``: the NLP has a known feasible point),
   the NLP is solved from a guess that depends only on the row: u_0 = π^shield(z), u_t = clip(u_task) for
   t ≥ 1, s = the violation at u_0. With ``active_set`` (constraint generation) the NLP first carries the
   candidates of lowest value at the guess and is re-solved with every candidate the solution violates, until
   none does. Rows that the screen leaves out get π^shield (status ``FALLBACK``), as in the switch filter.
3. A solution with s ≤ ``slack_tolerance`` is re-checked with the certified batched check (min over the same
   candidates of V(F(z, u_0*, u_o^k)) ≥ δ, :func:`toolbox.filters.worst_successor_value`) and applied if it
   passes (status ``PROJECTED``). π^shield acts otherwise, and the row says why: IPOPT failed or the problem
   is infeasible (``QP_INFEASIBLE``), the re-check failed (``QP_REJECTED``) or V was NaN (``NAN_VALUE``).
   ``FilterOutput.n_solver_failures`` and the rollouts' ``solver_failures`` count the first two, so
   ``verify`` records them in the certificate.

Determinism (the certificate must not depend on the shard size): a row's decision depends only on its own
(z, u_task). There is no warm start from a previous call: the filter protocol's ``filter(states,
task_actions)`` does not say which row of the previous call, if any, is this row's past, and a warm start
from the previous row of a batch would make a trial's outcome depend on its neighbours in the shard. The
guess of step 2 is the deterministic warm start: π^shield's action, the max–min over the ego candidates.
The re-check of step 3 is the batched torch check, evaluated in canonical row blocks, so it is
row-independent too (``tests/test_mpc.py`` checks the certificate for two shard sizes).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.checks import check_positive_int
from toolbox.filters import FilterOutput, FilterStatus, SafetyFilter, SwitchFilter, worst_successor_value
from toolbox.filters.kernel import clip_to_box, control_box
from toolbox.checks import check_level
from toolbox.filters.protocol import run_filter

__all__ = ["MPCSettings", "MPCDecision", "MPCFilter", "make_mpc_filter", "SOLVED_STATUSES"]

SOLVED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
"""IPOPT return statuses whose solution is used (after the slack test and the re-check)."""

_INITIAL_GUESSES = ("fallback", "task")
_HESSIANS = ("limited-memory", "exact")


@dataclass(frozen=True)
class MPCSettings:
    """How the MPC is posed and solved.

    Attributes:
        horizon: H, the number of ego controls optimised (u_0 … u_{H−1}); the value constraint is on the first
            step only. 1 is the nonlinear twin of the QP filter's projection.
        state_weight: q, weight of the ego-state tracking term Σ ‖x_t − x̄_t‖² (the scenario's units, unscaled);
            0 tracks the task action only.
        penalty: ρ, the exact-penalty weight of the slack s (cost per unit of V below δ + margin).
        margin: the MPC constrains V ≥ δ + margin, so that its solution passes the certified re-check at δ
            despite IPOPT's tolerance and float32 rounding.
        slack_tolerance: a solution with s above this is infeasible (π^shield acts).
        max_iterations: IPOPT's ``max_iter``.
        tolerance: IPOPT's ``tol``.
        hessian: "limited-memory" (L-BFGS, first derivatives of V only) or "exact" (second derivatives
            through V by CasADi's AD).
        initial_guess: u_0's starting point: "fallback" (π^shield(z)) or "task" (clip(u_task)).
        screen: solve only where π^shield's action satisfies the constraint (worst case ≥ δ + margin), i.e.
            where the NLP has a known feasible point; elsewhere π^shield acts without a solve (status
            ``FALLBACK``, as the switch filter's), because no action is known to pass the check.
        active_set: constraint generation: pose the NLP with the ``initial_active`` candidates of lowest value
            at the guess, check every valid candidate at the solution (CasADi, float64), add the violated
            ones and re-solve from the solution, at most ``max_rounds`` times. The solution satisfies the
            constraint at every valid candidate; the NLP carries only those that were binding or violated.
            False poses every valid candidate in one NLP.
        initial_active: candidates in the first round of ``active_set``.
        max_rounds: rounds of ``active_set``; a row still violating after them is a solver failure.
    """

    horizon: int = 1
    state_weight: float = 0.0
    penalty: float = 1.0e4
    margin: float = 1.0e-3
    slack_tolerance: float = 1.0e-6
    max_iterations: int = 100
    tolerance: float = 1.0e-4
    hessian: str = "limited-memory"
    initial_guess: str = "fallback"
    screen: bool = True
    active_set: bool = True
    initial_active: int = 2
    max_rounds: int = 8

    def __post_init__(self) -> None:
        check_positive_int(self.horizon, "horizon")
        check_positive_int(self.max_iterations, "max_iterations")
        check_positive_int(self.initial_active, "initial_active")
        check_positive_int(self.max_rounds, "max_rounds")
        for name in ("screen", "active_set"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("state_weight", "margin", "slack_tolerance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                      and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("penalty", "tolerance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                      and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.hessian not in _HESSIANS:
            raise ValueError(f"hessian must be one of {_HESSIANS}, got {self.hessian!r}")
        if self.initial_guess not in _INITIAL_GUESSES:
            raise ValueError(f"initial_guess must be one of {_INITIAL_GUESSES}, got {self.initial_guess!r}")


@dataclass(frozen=True)
class MPCDecision:
    """What the MPC filter did on a batch, with the solver's record of every row it solved.

    Attributes:
        output: the :class:`~toolbox.filters.FilterOutput` (what ``filter`` returns).
        solved: (B,) bool, the rows on which IPOPT ran (clip(u_task) failed the check).
        solver_status: one IPOPT return status per row ("" where no NLP was solved).
        iterations: (B,) IPOPT iterations (−1 where no NLP was solved).
        slack: (B,) the optimal slack s (NaN where no NLP was solved).
        solve_time_s: (B,) wall time of the row's solve, every round of constraint generation included (NaN where
            no NLP was solved).
        solve_cpu_s: (B,) the same in this thread's CPU time (less sensitive than wall time to a loaded machine).
        n_candidates: (B,) the distinct valid candidates of Û(z) (0 where no NLP was solved); the solution
            is checked at all of them.
        n_constrained: (B,) how many of them the last NLP carried (all of them without ``active_set``).
    """

    output: FilterOutput
    solved: np.ndarray
    solver_status: tuple[str, ...]
    iterations: np.ndarray
    slack: np.ndarray
    solve_time_s: np.ndarray
    solve_cpu_s: np.ndarray
    n_candidates: np.ndarray
    n_constrained: np.ndarray

    @property
    def n_solves(self) -> int:
        """Rows on which IPOPT ran."""
        return int(self.solved.sum())

    @property
    def n_solver_failures(self) -> int:
        """Rows whose IPOPT solve was not used: infeasible, failed or rejected by the re-check."""
        return self.output.n_solver_failures


class _Problem:
    """The NLP for k candidates, posed once in ``Opti`` and solved for every row with k distinct candidates."""

    def __init__(self, scenario, value_function: ca.Function, k: int, settings: MPCSettings,
                 box: tuple[np.ndarray, np.ndarray]) -> None:
        system = scenario.system
        n_e, m_e = system.ego.state_dim, system.ego.control_dim
        n, H = system.state_dim, settings.horizon
        opti = ca.Opti()
        self.U = opti.variable(m_e, H)
        self.s = opti.variable()
        self.z = opti.parameter(n)
        self.u_task = opti.parameter(m_e)
        self.rest = opti.parameter(n - n_e, k)  # (x_o', b') = opponent_step(z, u_o^k), one column per candidate
        self.reference = opti.parameter(n_e, H)  # x̄_1 … x̄_H
        self.bound = opti.parameter()  # δ + margin
        z, u0, rest = ca.MX.sym("z", n), ca.MX.sym("u_0", m_e), ca.MX.sym("rest", n - n_e, k)
        (x1,) = system.ego_step().call([z, u0])  # x_1, the ego part of F(z, u_0, ·)
        successors = ca.vertcat(ca.repmat(x1, 1, k), rest)  # F(z, u_0, u_o^k), one column per candidate
        self.values = ca.Function("mpc_constraint_values", [z, u0, rest],
                                  [value_function.map(k, "serial")(successors)], ["z", "u_0", "rest"], ["V"])
        (x_next,) = system.ego_step().call([self.z, self.U[:, 0]])
        (values,) = self.values.call([self.z, self.U[:, 0], self.rest])
        cost = ca.sumsqr(self.U - ca.repmat(self.u_task, 1, H)) + settings.penalty * self.s
        if settings.state_weight > 0:
            x, tracking = x_next, ca.sumsqr(x_next - self.reference[:, 0])
            for t in range(1, H):
                (x,) = system.ego.step.call([x, self.U[:, t]])
                tracking += ca.sumsqr(x - self.reference[:, t])
            cost += settings.state_weight * tracking
        opti.minimize(cost)
        opti.subject_to(ca.vec(values) >= self.bound - self.s)  # V(F(z, u_0, u_o^k)) ≥ δ + margin − s, every k
        opti.subject_to(self.s >= 0)
        low, high = box
        for t in range(H):
            opti.subject_to(opti.bounded(low, self.U[:, t], high))
        # Solved by IPOPT's nlpsol on Opti's own canonical form (x, p, f, g, lbg, ubg): the same NLP and iterates,
        # a failed solve returns its status instead of raising, and there is no per-solve Opti bookkeeping.
        self.opti = opti
        self.solver = ca.nlpsol("mpc_ipopt", "ipopt", {"x": opti.x, "p": opti.p, "f": opti.f, "g": opti.g},
                                {"print_time": False, "error_on_fail": False,
                                 "ipopt": {"print_level": 0, "sb": "yes", "max_iter": settings.max_iterations,
                                           "tol": settings.tolerance, "constr_viol_tol": settings.tolerance,
                                           "hessian_approximation": settings.hessian}})
        self.pack_parameters = ca.Function("pack_p", [self.z, self.u_task, self.rest, self.reference, self.bound],
                                           [opti.p])
        self.pack_variables = ca.Function("pack_x", [self.U, self.s], [opti.x])
        self.unpack_variables = ca.Function("unpack_x", [opti.x], [self.U, self.s])
        self.constraint_bounds = ca.Function("bounds_g", [opti.p], [opti.lbg, opti.ubg])

    def solve(self, z, u_task, rest, reference, bound: float, guess) -> tuple[np.ndarray, float, str, int]:
        """(U* (m_e × H), s*, IPOPT's return status, iterations) from the initial guess ``guess`` (m_e × H)."""
        p = self.pack_parameters(z, u_task, rest, reference, bound)
        violation = bound - float(np.min(np.asarray(self.values(z, guess[:, 0], rest))))
        x0 = self.pack_variables(guess, max(violation, 0.0) + 1e-3)
        lbg, ubg = self.constraint_bounds(p)
        result = self.solver(x0=x0, p=p, lbg=lbg, ubg=ubg)  # a failed solve returns: its status is counted
        stats = self.solver.stats()
        U, slack = self.unpack_variables(result["x"])
        return (np.asarray(U, dtype=np.float64).reshape(self.U.shape), float(slack),
                str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1)))


def _value_function(value, value_function) -> ca.Function:
    """V as a CasADi Function z -> V: the one given, or :func:`toolbox.networks.to_casadi` of the network."""
    if value_function is None:
        from toolbox.networks import to_casadi

        try:
            value_function = to_casadi(value)
        except (TypeError, ValueError) as error:
            raise ValueError(f"the MPC needs V as a CasADi Function, and toolbox.networks.to_casadi cannot export "
                             f"this V ({error}); pass value_function= (a casadi.Function z -> V)") from error
    if not isinstance(value_function, ca.Function):
        raise ValueError(f"value_function must be a casadi.Function z -> V, got {type(value_function).__name__}")
    return value_function


class MPCFilter(SafetyFilter):
    """A safety filter that solves an MPC with the learned safety constraint at every step (see the module doc).

    Args:
        scenario: the interaction scenario (its ``system`` gives F, its ego and opponent parts and the box).
        value: V, the learned value (the certified check and ``verify``'s region use it).
        fallback: π^shield, a callable (B, n) -> (B, m_e) (e.g. ``toolbox.filters.make_fallback(scenario)``).
        level: δ.
        bound: the opponent set (default: the scenario's inferred bound Û(z)).
        settings: :class:`MPCSettings`.
        value_function: V as a CasADi Function z -> V (default: ``toolbox.networks.to_casadi(value)``); it must
            equal ``value`` (the re-check uses ``value``, so a different one only costs rejected solves).

    Raises:
        ValueError: a bad level, settings of the wrong type, a scenario without a joint system, a V that cannot
            be exported to CasADi or a ``value_function`` of the wrong shape.

    Example:
        >>> mpc = MPCFilter(sc, sc.value, make_fallback(sc), level=0.1)             # doctest: +SKIP
        >>> verification = verify(sc, mpc, method="directcp", n_samples=100, confidence=1e-3, seed=0)  # doctest: +SKIP
    """

    def __init__(self, scenario, value, fallback, *, level: float = 0.0, bound=None,
                 settings: MPCSettings | None = None, value_function: ca.Function | None = None) -> None:
        settings = MPCSettings() if settings is None else settings
        if not isinstance(settings, MPCSettings):
            raise ValueError(f"settings must be an MPCSettings, got {type(settings).__name__}")
        system = getattr(scenario, "system", None)
        if system is None or not all(callable(getattr(system, name, None)) for name in ("joint_step", "ego_step",
                                                                                         "opponent_step")):
            raise ValueError(f"scenario {getattr(scenario, 'name', type(scenario).__name__)!r} has no joint system "
                             "with joint_step, ego_step and opponent_step; the MPC needs F and its ego part")
        self.scenario = scenario
        self.value = value
        self.fallback = fallback
        self.level = check_level(level)
        self.bound = bound if bound is not None else scenario.inferred_bound()
        self.settings = settings
        self.value_function = _value_function(value, value_function)
        n = scenario.state_dim
        if (self.value_function.n_in() != 1 or self.value_function.numel_in(0) != n
                or self.value_function.n_out() < 1 or self.value_function.numel_out(0) != 1):
            raise ValueError(f"value_function must map z ({n},) to a scalar V, got {self.value_function}")
        self._switch = SwitchFilter(scenario, value, fallback, level=self.level, bound=self.bound)
        self._box = control_box(scenario)
        self._setup()

    def _setup(self) -> None:
        low, high = (np.asarray(b, dtype=np.float64) for b in (self.scenario.system.ego.control_low,
                                                                self.scenario.system.ego.control_high))
        self._box_numpy = (low, high)
        self._problems: dict[int, _Problem] = {}
        self._lock = threading.Lock()
        self._opponent_step = self.scenario.system.opponent_step()
        self._ego_step = self.scenario.system.ego_step()
        self._ego_dynamics = self.scenario.system.ego.step

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for name in ("_problems", "_lock", "_opponent_step", "_ego_step", "_ego_dynamics", "_box_numpy"):
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._setup()

    def with_level(self, level: float) -> "MPCFilter":
        return MPCFilter(self.scenario, self.value, self.fallback, level=level, bound=self.bound,
                         settings=self.settings, value_function=self.value_function)

    def describe(self) -> str:
        s = self.settings
        name = getattr(self.value, "describe", lambda: type(self.value).__name__)()
        shield = getattr(self.fallback, "describe", None)
        shield = f", π^shield: {shield()}" if callable(shield) else ""
        generation = (f"constraint generation ({s.initial_active} first, ≤ {s.max_rounds} rounds)" if s.active_set
                      else "every candidate")
        return (f"MPC filter (IPOPT), δ={self.level:g}, H={s.horizon}, q={s.state_weight:g}, ρ={s.penalty:g}, "
                f"margin={s.margin:g}, slack ≤ {s.slack_tolerance:g}, tol={s.tolerance:g}, max_iter={s.max_iterations}, "
                f"hessian={s.hessian}, guess={s.initial_guess}, {'screened, ' if s.screen else ''}{generation}, "
                f"V: {name}, bound: {self.bound.describe()}{shield}")

    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        """Filter a batch (B, n), (B, m_e) or one state (n,), (m_e,); see :meth:`solve` for the solver's record."""
        return self.solve(states, task_actions).output

    def solve(self, states: torch.Tensor, task_actions: torch.Tensor) -> MPCDecision:
        """The MPC's decision at each state, with IPOPT's status, iterations, slack and solve time per row.

        Args:
            states: (B, n) information states, or one state (n,).
            task_actions: (B, m_e) task actions, or one (m_e,).

        Returns:
            The :class:`MPCDecision`; its ``output`` is squeezed for one state, the per-row arrays are not.

        Raises:
            ValueError: bad inputs (:func:`~toolbox.filters.protocol.check_filter_inputs`).
        """
        record: dict = {}
        output = run_filter(self.scenario, states, task_actions, lambda z, u: self._decide(z, u, record))
        B = 1 if output.actions.ndim == 1 else output.actions.shape[0]
        if not record:
            record = _empty_record(B)
        return MPCDecision(output=output, **record)

    def _decide(self, states: torch.Tensor, task_actions: torch.Tensor, record: dict) -> FilterOutput:
        B = states.shape[0]
        record.update(_empty_record(B))
        checked, _ = clip_to_box(self._box, task_actions)
        out = self._switch.filter(states, task_actions)  # step 1: the switch filter's check of clip(u_task)
        rows = torch.nonzero(out.status == FilterStatus.FALLBACK)[:, 0]
        target = self.level + self.settings.margin  # δ + margin
        if rows.numel() and self.settings.screen:  # a known feasible point: π^shield's action passes
            shield_worst = worst_successor_value(self.scenario, self.value, self.bound, states[rows], out.actions[rows])
            rows = rows[shield_worst >= target]  # NaN compares False
        if rows.numel() == 0:
            return out
        actions, value, status = out.actions.clone(), out.value.clone(), out.status.clone()
        candidates, mask = self.bound.candidates(states[rows])
        z64, task64, checked64, shield64 = (x[rows].detach().to("cpu", torch.float64).numpy()
                                            for x in (states, task_actions, checked, out.actions))
        candidates64 = candidates.detach().to("cpu", torch.float64).numpy()
        mask_numpy = mask.detach().cpu().numpy()
        solutions = np.full((rows.numel(), task_actions.shape[1]), np.nan)
        for j in range(rows.numel()):  # step 2, one NLP per row (from the row's own data only)
            i = int(rows[j])
            valid = np.unique(candidates64[j][mask_numpy[j]], axis=0)  # distinct valid u_o^k (sorted: canonical)
            guess_u0 = shield64[j] if self.settings.initial_guess == "fallback" else checked64[j]
            solution = self._solve_row(z64[j], task64[j], checked64[j], guess_u0, valid, target)
            record["solved"][i] = True
            record["solver_status"][i] = solution.status
            record["iterations"][i] = solution.iterations
            record["slack"][i] = solution.slack
            record["solve_time_s"][i] = solution.seconds
            record["solve_cpu_s"][i] = solution.cpu_seconds
            record["n_candidates"][i] = valid.shape[0]
            record["n_constrained"][i] = solution.n_constrained
            if solution.usable(self.settings.slack_tolerance):
                solutions[j] = np.clip(solution.u0, *self._box_numpy)
            else:
                status[i] = FilterStatus.QP_INFEASIBLE  # π^shield's action (from step 1) stays
        solved = np.flatnonzero(np.isfinite(solutions).all(axis=1))
        if solved.size:  # step 3: the certified batched check at u_0*
            at = rows[torch.as_tensor(solved)]
            u_star = torch.as_tensor(solutions[solved], dtype=task_actions.dtype, device=task_actions.device)
            worst = worst_successor_value(self.scenario, self.value, self.bound, states[at], u_star)
            passed = worst >= self.level
            nan = torch.isnan(worst)
            status[at] = torch.where(passed, int(FilterStatus.PROJECTED),
                                     torch.where(nan, int(FilterStatus.NAN_VALUE),
                                                 int(FilterStatus.QP_REJECTED))).to(status.dtype)
            actions[at[passed]] = u_star[passed]
            value[at[passed]] = worst[passed].to(value.dtype)
        intervened = (status != FilterStatus.TASK) & (status != FilterStatus.TASK_CLIPPED)
        return FilterOutput(actions=actions, intervened=intervened, value=value, status=status)

    def _candidate_values(self, z: np.ndarray, u0: np.ndarray, rest: np.ndarray) -> np.ndarray:
        """(k,) V(F(z, u_0, u_o^k)) at every valid candidate: F by CasADi, V by the torch network (as the re-check)."""
        x1 = np.asarray(self._ego_step(z, u0), dtype=np.float64).ravel()
        successors = np.vstack([np.repeat(x1[:, None], rest.shape[1], axis=1), rest]).T
        with torch.no_grad():
            values = self.value(torch.as_tensor(successors, dtype=self.scenario.dtype, device=self.scenario.device))
        return values.detach().to("cpu", torch.float64).numpy().ravel()

    def _problem(self, k: int) -> "_Problem":
        problem = self._problems.get(k)
        if problem is None:
            problem = self._problems[k] = _Problem(self.scenario, self.value_function, k, self.settings,
                                                   self._box_numpy)
        return problem

    def _solve_row(self, z, u_task, checked, guess_u0, valid, target: float) -> "_RowSolution":
        """One row's NLP (with constraint generation if ``settings.active_set``)."""
        settings = self.settings
        k, H = valid.shape[0], settings.horizon
        rest = np.asarray(self._opponent_step.map(k, "serial")(z, valid.T)).reshape(-1, k)  # (x_o', b') per u_o^k
        reference = np.empty((self.scenario.system.ego.state_dim, H))
        x = z[:reference.shape[0]]
        for t in range(H):  # x̄_t: the ego under clip(u_task) held constant
            x = np.asarray(self._ego_dynamics(x, checked), dtype=np.float64).ravel()
            reference[:, t] = x
        guess = np.repeat(checked[:, None], H, axis=1)
        guess[:, 0] = guess_u0
        with self._lock:  # the Opti objects are not re-entrant
            start, start_cpu = time.perf_counter(), time.thread_time()
            if settings.active_set:
                at_guess = self._candidate_values(z, guess_u0, rest)
                active = np.sort(np.argsort(at_guess, kind="stable")[:settings.initial_active])
            else:
                active = np.arange(k)
            iterations, rounds = 0, settings.max_rounds if settings.active_set else 1
            for _ in range(rounds):
                U, slack, status, n_iter = self._problem(active.size).solve(z, u_task, rest[:, active], reference,
                                                                           target, guess)
                iterations += n_iter
                u0 = U[:, 0]
                if status not in SOLVED_STATUSES or not np.isfinite(U).all() or not settings.active_set:
                    break
                values = self._candidate_values(z, u0, rest)
                violated = np.setdiff1d(np.flatnonzero(values < target - slack - settings.slack_tolerance), active)
                if violated.size == 0:
                    break
                active, guess = np.union1d(active, violated), U
            else:
                status = "Active_Set_Not_Converged"
            seconds, cpu_seconds = time.perf_counter() - start, time.thread_time() - start_cpu
        return _RowSolution(u0=u0, slack=slack, status=status, iterations=iterations, seconds=seconds,
                            cpu_seconds=cpu_seconds, n_constrained=int(active.size))


@dataclass(frozen=True)
class _RowSolution:
    u0: np.ndarray
    slack: float
    status: str
    iterations: int
    seconds: float
    cpu_seconds: float
    n_constrained: int

    def usable(self, slack_tolerance: float) -> bool:
        return self.status in SOLVED_STATUSES and self.slack <= slack_tolerance and bool(np.isfinite(self.u0).all())


def _empty_record(B: int) -> dict:
    return {"solved": np.zeros(B, dtype=bool), "solver_status": [""] * B, "iterations": np.full(B, -1),
            "slack": np.full(B, np.nan), "solve_time_s": np.full(B, np.nan),
            "solve_cpu_s": np.full(B, np.nan), "n_candidates": np.zeros(B, dtype=int),
            "n_constrained": np.zeros(B, dtype=int)}


def make_mpc_filter(scenario, *, level: float = 0.0, fallback: str = "exact", settings: MPCSettings | None = None,
                    bound=None, value=None, fallback_network=None, value_function: ca.Function | None = None
                    ) -> MPCFilter:
    """The MPC filter with the scenario's V and π^shield, as ``toolbox.filters.make_filter`` builds the others.

    Args:
        scenario: a scenario with networks of its own, or any scenario given ``value`` and ``fallback_network``.
        level: δ.
        fallback: π^shield: "exact" (the max–min over E(z), :class:`~toolbox.filters.MaxMinFallback`) or "network".
        settings: :class:`MPCSettings`.
        bound: the opponent set (default Û(z)).
        value: V (default ``scenario.value``).
        fallback_network: π_net (default ``scenario.fallback``).
        value_function: V as a CasADi Function (default ``toolbox.networks.to_casadi(value)``).
    """
    from toolbox.filters import make_fallback

    shield = make_fallback(scenario, fallback=fallback, bound=bound, value=value, fallback_network=fallback_network)
    if value is None:
        value = scenario.value  # make_fallback checked the capability
    return MPCFilter(scenario, value, shield, level=level, bound=bound, settings=settings,
                     value_function=value_function)
