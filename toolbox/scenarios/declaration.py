"""A scenario declared in one frozen object: what the interaction is, before any numerics.

    declaration = ScenarioDeclaration(
        name="my_system",
        system=joint_system,           # F(z, u_e, u_o): the dynamics and, in system.hypotheses, the types θ and f_L
        margin=g,                      # g(z) ≥ 0 is safe (CasADi Function)
        task_policy=pi_task,           # π_task(z) (CasADi Function)
        draw_prior=draw,               # P_0 before its rejection on g: (n, rng) -> (z_0 (n, n_z), θ* (n,))
        horizon=100,                   # T
        task_completed=done,           # (B, n_z) -> (B,) bool
        information_view=None,         # optional: what F and Û read, z -> z (CasADi Function; default the identity)
    )
    scenario = DeclaredScenario(declaration)          # the batched numerics every layer above uses

Every :class:`~toolbox.scenarios.base.InteractionScenario` has one (:attr:`InteractionScenario.declaration`),
so a scenario written as a subclass and one built from a declaration are interchangeable: the
declaration of a shipped scenario builds an equivalent scenario (``tests/test_scenario_contract.py``).
What only some scenarios add (networks, training, a physical baseline) stays in the capability
protocols of :mod:`toolbox.scenarios.capabilities`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
import torch

from toolbox.dynamics.joint import InteractionSystem
from toolbox.scenarios.base import InteractionScenario, check_information_view

__all__ = ["ScenarioDeclaration", "DeclaredScenario"]


@dataclass(frozen=True, eq=False)
class ScenarioDeclaration:
    """The frozen declaration of an interaction scenario.

    Attributes:
        name: the scenario's name (its registry key, recorded in certificates).
        system: the joint system (:class:`~toolbox.dynamics.joint.InteractionSystem`): the ego and opponent
            dynamics and, as ``system.hypotheses``, the type hypotheses θ and the belief update f_L.
        margin: g(z), a CasADi Function of the state; g ≥ 0 is safe.
        task_policy: π_task(z), a CasADi Function of the state.
        draw_prior: P_0 before its rejection on g, ``(n, numpy Generator) -> (z_0 (n, n_z), θ* (n,))`` numpy arrays.
        horizon: T, the number of steps of a trial.
        task_completed: ``(B, n_z) states -> (B,) bool``, the task is complete.
        information_view: what F and Û read, a CasADi Function z -> z of size n_z, or None (the default: the
            identity). Every backend composes it into F and Û (see
            :class:`~toolbox.scenarios.base.InteractionScenario`); the simulator's step and g read z itself.

    Raises:
        ValueError: naming the field that is missing or of the wrong kind.
    """

    name: str
    system: InteractionSystem
    margin: ca.Function
    task_policy: ca.Function
    draw_prior: Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]]
    horizon: int
    task_completed: Callable[[torch.Tensor], torch.Tensor]
    information_view: ca.Function | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a nonempty string, got {self.name!r}")
        for field in ("joint_step", "hypotheses", "state_dim", "physical_dim"):
            if not hasattr(self.system, field):
                raise ValueError(f"system must be an InteractionSystem (it has no {field!r}), got "
                                 f"{type(self.system).__name__}")
        for field in ("margin", "task_policy"):
            if not isinstance(getattr(self, field), ca.Function):
                raise ValueError(f"{field} must be a casadi.Function of the state, got "
                                 f"{type(getattr(self, field)).__name__}")
        for field in ("draw_prior", "task_completed"):
            if not callable(getattr(self, field)):
                raise ValueError(f"{field} must be callable, got {type(getattr(self, field)).__name__}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon <= 0:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon!r}")
        check_information_view(self.information_view, int(self.system.state_dim))

    @property
    def hypotheses(self):
        """The type hypotheses θ and their belief filter (``system.hypotheses``)."""
        return self.system.hypotheses


class DeclaredScenario(InteractionScenario):
    """An :class:`~toolbox.scenarios.base.InteractionScenario` built from a :class:`ScenarioDeclaration`.

    Args:
        declaration: what the scenario is.
        dtype: of states and numerics.
        device: of states and numerics.
        compile: fuse the lowered programs with ``torch.compile`` (see ``InteractionScenario``).

    Example:
        >>> sc = DeclaredScenario(scenarios.get("corridor").declaration)    # doctest: +SKIP
    """

    def __init__(self, declaration: ScenarioDeclaration, *, dtype: torch.dtype = torch.float32,
                 device: str | torch.device = "cpu", compile: bool | None = None) -> None:
        if not isinstance(declaration, ScenarioDeclaration):
            raise ValueError(f"declaration must be a ScenarioDeclaration, got {type(declaration).__name__}")
        self._declaration = declaration
        self.name = declaration.name
        super().__init__(declaration.system, declaration.margin, declaration.task_policy,
                         horizon=int(declaration.horizon), dtype=dtype, device=device, compile=compile,
                         information_view=declaration.information_view)

    @property
    def declaration(self) -> ScenarioDeclaration:
        return self._declaration

    def draw_prior(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return self._declaration.draw_prior(n, rng)

    def task_completed(self, states: torch.Tensor) -> torch.Tensor:
        return self._declaration.task_completed(states)
