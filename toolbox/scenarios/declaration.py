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
        layout={"ego": slice(0, 5), "opponent": slice(5, 7), "belief": slice(7, 18)},  # optional named slices
        training_states=None,          # optional: (n, rng) -> (n, n_z) states for learning only
        parameters=None,               # optional: the frozen parameters (their repr is hashed)
        version="1",                   # optional: bump it when something the hashed sources call changes
        presentation=None,             # optional: how the study's figures draw it (not hashed; a default is derived)
    )
    declaration.fingerprint()                         # a hex digest of all of the above (cache keys, bundles)
    scenario = DeclaredScenario(declaration)          # the batched numerics every layer above uses

Every :class:`~toolbox.scenarios.base.InteractionScenario` has one (:attr:`InteractionScenario.declaration`),
so a scenario written as a subclass and one built from a declaration are interchangeable: the
declaration of a shipped scenario builds an equivalent scenario (``tests/test_scenario_contract.py``).
What only some scenarios add (networks, training, a physical baseline) stays in the capability
protocols of :mod:`toolbox.scenarios.capabilities`.
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Callable

import casadi as ca
import numpy as np
import torch

from toolbox.dynamics.joint import InteractionSystem
from toolbox.scenarios.base import InteractionScenario, check_information_view
from toolbox.scenarios.presentation import Presentation, check_presentation

__all__ = ["ScenarioDeclaration", "DeclaredScenario", "StateLayout", "REQUIRED_LAYOUT_PARTS"]

REQUIRED_LAYOUT_PARTS = ("ego", "opponent", "belief")
"""The parts every declared layout names."""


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
        layout: named slices of z (read-only after construction), or None; when given, at least
            ``"ego"``, ``"opponent"`` and ``"belief"`` (:data:`REQUIRED_LAYOUT_PARTS`), each a nonempty slice
            with step 1 inside [0, n_z); other parts (e.g. ``"estimate"``) are free.
        training_states: ``(n, numpy Generator) -> (n, n_z) states`` from a box wider than P_0, for learning
            only, or None.
        parameters: the scenario's frozen parameters (any object with a faithful ``repr``, e.g. a frozen
            dataclass), or None; only hashed (:meth:`fingerprint`).
        version: a string the user bumps when something the hashed sources do not show changes (e.g. a
            helper the prior calls), or None; hashed, and it stands in for a source ``inspect`` cannot read.
        presentation: how the study's figures draw the scenario (:class:`~toolbox.scenarios.presentation.Presentation`:
            the slice's reference state, axes and window, the boundaries drawn, the horizon), or None (derived,
            :func:`~toolbox.scenarios.presentation.resolve_presentation`); not hashed, it changes figures only.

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
    layout: Mapping[str, slice] | None = None
    training_states: Callable[[int, np.random.Generator], Any] | None = None
    parameters: Any = None
    version: str | None = None
    presentation: Presentation | None = None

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
        if self.layout is not None:
            object.__setattr__(self, "layout", _check_layout(self.layout, int(self.system.state_dim)))
        if self.training_states is not None and not callable(self.training_states):
            raise ValueError(f"training_states must be callable (n, rng) -> states or None, got "
                             f"{type(self.training_states).__name__}")
        if self.version is not None and not isinstance(self.version, str):
            raise ValueError(f"version must be a string or None, got {self.version!r}")
        check_presentation(self.presentation, int(self.system.state_dim))

    def functions(self) -> dict[str, ca.Function]:
        """Every declared CasADi Function, by name: F and its halves, the hypotheses' Û, its membership test,
        the type boxes and belief update, g, π_task and the information view (the identity if none)."""
        from toolbox.scenarios.base import identity_view

        s, h = self.system, self.system.hypotheses
        functions = {"joint_step": s.joint_step(), "ego_step": s.ego_step(), "opponent_step": s.opponent_step(),
                     "inferred_bound": h.inferred_bound(), "inferred_bound_contains": h.inferred_bound_contains(),
                     "type_box": h.type_box, "true_type_box": h.true_type_box(), "belief_update": h.belief_update(),
                     "plausible": h.plausible(), "margin": self.margin, "task_policy": self.task_policy,
                     "information_view": (self.information_view if self.information_view is not None
                                          else identity_view(int(s.state_dim)))}
        return functions

    def fingerprint(self) -> str:
        """A hex digest (SHA-256) of what the scenario computes: the serialised CasADi Functions
        (:meth:`functions`, ``Function.serialize()``), the source of ``draw_prior``, ``task_completed`` and
        ``training_states`` (``inspect.getsource``; ``version`` where the source is unavailable), the
        horizon, the layout, the parameters' repr, the plausibility thresholds and ``version``.

        An edit of the dynamics, margin, task policy, view, parameters or prior's source changes it; the
        name does not enter it (a renamed scenario computes the same). What the hashed sources call is not
        read: bump ``version`` when it changes.

        Raises:
            ValueError: a callable whose source ``inspect`` cannot read, and no ``version``.
        """
        digest = hashlib.sha256()

        def add(label: str, text: str) -> None:
            data = text.encode("utf-8")
            digest.update(f"{label}:{len(data)}:".encode("utf-8"))
            digest.update(data)

        for name, function in self.functions().items():
            add("function " + name, function.serialize())
        for name in ("draw_prior", "task_completed", "training_states"):
            fn = getattr(self, name)
            add("source " + name, "None" if fn is None else self._source(name, fn))
        add("horizon", str(int(self.horizon)))
        add("layout", "None" if self.layout is None else repr(sorted((k, (v.start, v.stop))
                                                                     for k, v in self.layout.items())))
        add("thresholds", repr(tuple(float(t) for t in self.system.hypotheses.thresholds)))
        add("parameters", repr(self.parameters))
        add("version", repr(self.version))
        return digest.hexdigest()

    def _source(self, name: str, fn) -> str:
        try:
            return inspect.getsource(getattr(fn, "__func__", fn))
        except (OSError, TypeError) as error:
            if self.version is None:
                raise ValueError(f"the source of {name} is unavailable ({error}); declare a version to hash "
                                 "instead") from error
            return "version " + self.version

    @property
    def state_dim(self) -> int:
        """n_z."""
        return int(self.system.state_dim)

    @property
    def hypotheses(self):
        """The type hypotheses θ and their belief filter (``system.hypotheses``)."""
        return self.system.hypotheses


def _check_layout(layout, state_dim: int) -> Mapping[str, slice]:
    if not isinstance(layout, Mapping):
        raise ValueError(f"layout must be a mapping from part names to slices of z, got {type(layout).__name__}")
    missing = [part for part in REQUIRED_LAYOUT_PARTS if part not in layout]
    if missing:
        raise ValueError(f"layout must name the parts {REQUIRED_LAYOUT_PARTS}; missing {missing}")
    for key, part in layout.items():
        if (not isinstance(key, str) or not isinstance(part, slice) or part.step not in (None, 1)
                or not isinstance(part.start, int) or not isinstance(part.stop, int)
                or not (0 <= part.start < part.stop <= state_dim)):
            raise ValueError(f"layout[{key!r}] must be a slice(start, stop) with 0 <= start < stop <= {state_dim}, "
                             f"got {part!r}")
    return layout if isinstance(layout, StateLayout) else StateLayout(layout)


class StateLayout(Mapping):
    """Named slices of z, read-only (and picklable): ``layout["ego"]`` is a ``slice``.

    Args:
        parts: a mapping from part names to slices.
    """

    def __init__(self, parts: Mapping[str, slice]) -> None:
        self._parts = dict(parts)

    def __getitem__(self, key: str) -> slice:
        return self._parts[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._parts)

    def __len__(self) -> int:
        return len(self._parts)

    def __repr__(self) -> str:
        return f"StateLayout({self._parts!r})"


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
        if declaration.layout is not None:
            self.layout = declaration.layout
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
