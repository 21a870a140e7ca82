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
        features=None,                 # optional: {"belief_features": φ, ...}, CasADi Functions z -> φ(z)
        ego_candidates=None,           # optional: E(z), a CasADi Function z -> (m_e × I), with task_candidate_index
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

from toolbox.checks import check_positive_int
from toolbox.dynamics.joint import InteractionSystem
from toolbox.scenarios.base import InteractionScenario, check_information_view
from toolbox.scenarios.features import (DEFAULT_FEATURES, constant_task_index, default_feature_functions,
                                        default_training_states, grid_points, prior_box)
from toolbox.symbolic.adapters import SingleOutput, outputs
from toolbox.scenarios.presentation import Presentation, check_presentation

__all__ = ["ScenarioDeclaration", "DeclaredScenario", "StateLayout", "FeatureMaps", "REQUIRED_LAYOUT_PARTS"]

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
        features: the feature maps the networks read, a mapping from name to a CasADi Function of one
            (n_z, 1) input and one column output, or None. Each declared name replaces the default of that
            name; the defaults (``"belief_features"``, ``"inference_features"``, ``"physical_features"``) are
            derived from the declaration as :mod:`toolbox.scenarios.features` states.
        ego_candidates: E(z) of the max–min, a CasADi Function of one (n_z, 1) input and one (m_e × I) output
            (column i the i-th ego action), or None for the default (the 3^m_e grid over the ego control box
            plus the task action, which is not listed twice when π_task is a constant grid point).
        task_candidate_index: the column of ``ego_candidates`` that is the task action; required with
            ``ego_candidates``, else None.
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
    features: Mapping[str, ca.Function] | None = None
    ego_candidates: ca.Function | None = None
    task_candidate_index: int | None = None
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
        if self.features is not None:
            object.__setattr__(self, "features", _check_features(self.features, int(self.system.state_dim)))
        _check_ego_candidates(self.ego_candidates, self.task_candidate_index, int(self.system.state_dim),
                              int(self.system.ego.control_dim))
        check_presentation(self.presentation, int(self.system.state_dim))

    def functions(self) -> dict[str, ca.Function]:
        """Every declared CasADi Function, by name: F and its halves, the hypotheses' Û, its membership test,
        the type boxes and belief update, g, π_task, the information view (the identity if none), and the
        declared feature maps (``"feature NAME"``) and ego candidates, where declared."""
        from toolbox.scenarios.base import identity_view

        s, h = self.system, self.system.hypotheses
        functions = {"joint_step": s.joint_step(), "ego_step": s.ego_step(), "opponent_step": s.opponent_step(),
                     "inferred_bound": h.inferred_bound(), "inferred_bound_contains": h.inferred_bound_contains(),
                     "type_box": h.type_box, "true_type_box": h.true_type_box(), "belief_update": h.belief_update(),
                     "plausible": h.plausible(), "margin": self.margin, "task_policy": self.task_policy,
                     "information_view": (self.information_view if self.information_view is not None
                                          else identity_view(int(s.state_dim)))}
        for name, feature in (self.features or {}).items():
            functions["feature " + name] = feature
        if self.ego_candidates is not None:
            functions["ego_candidates"] = self.ego_candidates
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
        if self.task_candidate_index is not None:
            add("task_candidate_index", str(int(self.task_candidate_index)))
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


def _check_features(features, state_dim: int) -> Mapping[str, ca.Function]:
    if not isinstance(features, Mapping):
        raise ValueError(f"features must be a mapping from feature-set names to casadi.Functions z -> φ(z), got "
                         f"{type(features).__name__}")
    for name, function in features.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"features' names must be nonempty strings, got {name!r}")
        if not isinstance(function, ca.Function):
            raise ValueError(f"features[{name!r}] must be a casadi.Function z -> φ(z), got {type(function).__name__}")
        if (function.n_in() != 1 or function.n_out() != 1 or function.size_in(0) != (state_dim, 1)
                or function.size2_out(0) != 1 or function.numel_out(0) < 1):
            raise ValueError(f"features[{name!r}] must map one ({state_dim}, 1) input to one (d, 1) column, got "
                             f"inputs {[function.size_in(i) for i in range(function.n_in())]} and outputs "
                             f"{[function.size_out(i) for i in range(function.n_out())]}")
    return features if isinstance(features, FeatureMaps) else FeatureMaps(features)


def _check_ego_candidates(function, index, state_dim: int, ego_control_dim: int) -> None:
    if function is None:
        if index is not None:
            raise ValueError(f"task_candidate_index is given ({index!r}) without ego_candidates; declare both or "
                             "neither")
        return
    if not isinstance(function, ca.Function):
        raise ValueError(f"ego_candidates must be a casadi.Function z -> (m_e × I) or None, got "
                         f"{type(function).__name__}")
    if (function.n_in() != 1 or function.n_out() != 1 or function.size_in(0) != (state_dim, 1)
            or function.size1_out(0) != ego_control_dim):
        raise ValueError(f"ego_candidates must map one ({state_dim}, 1) input to one ({ego_control_dim} × I) "
                         f"output, got inputs {[function.size_in(i) for i in range(function.n_in())]} and "
                         f"outputs {[function.size_out(i) for i in range(function.n_out())]}")
    n_candidates = int(function.size2_out(0))
    if (isinstance(index, bool) or not isinstance(index, (int, np.integer))
            or not 0 <= int(index) < n_candidates):
        raise ValueError(f"task_candidate_index must be the column of ego_candidates that is the task action, an "
                         f"integer in [0, {n_candidates}), got {index!r}")


class _ReadOnlyMapping(Mapping):
    def __init__(self, parts: Mapping) -> None:
        self._parts = dict(parts)

    def __getitem__(self, key: str):
        return self._parts[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._parts)

    def __len__(self) -> int:
        return len(self._parts)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._parts!r})"


class FeatureMaps(_ReadOnlyMapping):
    """Declared feature maps by name, read-only (and picklable): ``features["belief_features"]`` is a
    ``casadi.Function`` z -> φ(z).

    Args:
        parts: a mapping from feature-set names to Functions.
    """


class StateLayout(_ReadOnlyMapping):
    """Named slices of z, read-only (and picklable): ``layout["ego"]`` is a ``slice``.

    Args:
        parts: a mapping from part names to slices.
    """


class DeclaredScenario(InteractionScenario):
    """An :class:`~toolbox.scenarios.base.InteractionScenario` built from a :class:`ScenarioDeclaration`.

    It is always trainable (:class:`~toolbox.scenarios.capabilities.Trainable`): its feature maps
    (:attr:`FEATURES`, :meth:`feature_function`) and training states (:meth:`draw_training_states`) are the
    declared ones, else the defaults :mod:`toolbox.scenarios.features` derives from the declaration. It
    declares its own ego candidates (:class:`~toolbox.scenarios.capabilities.CustomEgoCandidates`) where the
    declaration gives ``ego_candidates``, or where π_task is a constant point of the default grid (then the
    grid alone, the task action at its grid index); otherwise the default grid plus the task action applies.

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
        declared = tuple(declaration.features or ())
        self.FEATURES: tuple[str, ...] = tuple(DEFAULT_FEATURES) + tuple(n for n in declared
                                                                         if n not in DEFAULT_FEATURES)
        self._feature_cache: dict = {}
        self._ego_function: ca.Function | None = None
        if declaration.ego_candidates is not None:
            self._ego_function = declaration.ego_candidates
            index = int(declaration.task_candidate_index)  # type: ignore[arg-type]  # checked with ego_candidates
        else:
            grid = grid_points(self.ego_control_low, self.ego_control_high)
            found = constant_task_index(declaration.task_policy, grid, self.dtype)
            if found is not None:  # the task action is a grid point: the grid alone
                z = ca.SX.sym("z", self.state_dim)
                constant = ca.DM(grid.to(self.dtype).to(torch.float64).numpy().T)
                self._ego_function = ca.Function("ego_candidates", [z], [ca.SX(constant)], ["z"], ["candidates"])
            index = -1 if found is None else found
        if self._ego_function is not None:
            self._ego_twin = self.lower(self._ego_function)
            # instance attributes: the CustomEgoCandidates capability is looked up statically, per scenario
            self.task_candidate_index = index
            self.ego_action_candidates = self._declared_ego_candidates
            self.ego_action_candidates_function = self._declared_ego_candidates_function

    @property
    def declaration(self) -> ScenarioDeclaration:
        return self._declaration

    def draw_prior(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return self._declaration.draw_prior(n, rng)

    def task_completed(self, states: torch.Tensor) -> torch.Tensor:
        return self._declaration.task_completed(states)

    def describe_type(self, true_type: int) -> str:
        """The joint type ``true_type`` by its declared member names, one per family (e.g. ``"cross"``, or
        ``"heavy, pad 2"`` for two families), as the study's figures title it.

        Raises:
            ValueError: ``true_type`` is not an index in ``[0, n_types)``.
        """
        hypotheses = self.system.hypotheses
        index = int(true_type)
        if not 0 <= index < hypotheses.n_types:
            raise ValueError(f"true_type must be a joint type index in [0, {hypotheses.n_types}), got {true_type}")
        members = hypotheses.joint_types()[index]
        return ", ".join(names[m] for names, m in zip(hypotheses.member_names, members))

    # ---- training: features and states ----------------------------------------------------------------
    def feature_functions(self) -> dict[str, ca.Function]:
        """Every feature map as a CasADi Function, by name (:attr:`FEATURES`): the declared ones, and the
        defaults of :mod:`toolbox.scenarios.features` for the names not declared."""
        if "casadi" not in self._feature_cache:
            declared = dict(self._declaration.features or {})
            defaults = {} if all(n in declared for n in DEFAULT_FEATURES) else \
                default_feature_functions(self._declaration)
            self._feature_cache["casadi"] = {n: declared[n] if n in declared else defaults[n] for n in self.FEATURES}
        return self._feature_cache["casadi"]

    def _feature_casadi(self, name: str) -> ca.Function:
        if not isinstance(name, str) or name not in self.FEATURES:
            raise ValueError(f"unknown feature set {name!r}; scenario {self.name!r} provides {self.FEATURES}")
        return self.feature_functions()[name]

    def feature_function(self, name: str):
        """The lowered feature map ``name`` (one of :attr:`FEATURES`): (…, n_z) -> (…, d), with the
        ``.interval(lo, hi)`` mode of every lowered feature map
        (:class:`~toolbox.symbolic.adapters.SingleOutput`), and the CasADi Function as ``.twin.function``.

        Raises:
            ValueError: ``name`` is not one of :attr:`FEATURES` (the message names them).
        """
        function = self._feature_casadi(name)
        key = "lowered:" + name
        if key not in self._feature_cache:
            self._feature_cache[key] = SingleOutput(self.lower(function))
        return self._feature_cache[key]

    def separable_features(self, name: str):
        """The feature map ``name`` split into the entries that read the ego's state and those that read only the
        rest (:class:`~toolbox.symbolic.separable.SeparableFeatures`), for value iteration.

        Raises:
            ValueError: ``name`` is not one of :attr:`FEATURES`.
        """
        function = self._feature_casadi(name)
        key = "separable:" + name
        if key not in self._feature_cache:
            from toolbox.symbolic.separable import SeparableFeatures, separate

            self._feature_cache[key] = SeparableFeatures(separate(function, int(self.system.ego.state_dim)))
        return self._feature_cache[key]

    def draw_training_states(self, n: int, rng: np.random.Generator) -> torch.Tensor:
        """n states for learning only, (n, n_z) in the scenario's dtype: the declared ``training_states``, else
        P_0 widened with sharpened beliefs (:func:`toolbox.scenarios.features.default_training_states`).

        Raises:
            ValueError: ``n`` is not a positive integer, or the declared ``training_states`` returns states of
                another shape or non-finite values.
        """
        n = check_positive_int(n, "n")
        declared = self._declaration.training_states
        if declared is not None:
            z = declared(n, rng)
        else:
            if "prior_box" not in self._feature_cache:  # P_0's box is drawn once (a fixed seed), not per call
                self._feature_cache["prior_box"] = prior_box(self._declaration)[:2]
            z = default_training_states(self._declaration, n, rng, self._feature_cache["prior_box"])
        states = torch.as_tensor(np.asarray(z, dtype=np.float64) if not isinstance(z, torch.Tensor) else z)
        if tuple(states.shape) != (n, self.state_dim) or not bool(torch.isfinite(states).all()):
            raise ValueError(f"training_states must return finite states of shape ({n}, {self.state_dim}), got "
                             f"{tuple(states.shape)}" + ("" if bool(torch.isfinite(states).all())
                                                         else " with non-finite values"))
        return states.to(dtype=self.dtype, device=self.device)

    # ---- ego candidates (only where declared, or the task action is a grid point) -----------------------
    def _declared_ego_candidates(self, states: torch.Tensor) -> torch.Tensor:
        """(B, I, m_e) ego actions: the declared E(z), or the grid alone (the task action is one of its points)."""
        (flat,) = outputs(self._ego_twin(states))
        I = int(self._ego_function.size2_out(0))  # type: ignore[union-attr]
        flat = flat.to(states.dtype).expand(*states.shape[:-1], flat.shape[-1])  # a constant E broadcasts
        return flat.reshape(*states.shape[:-1], I, self.ego_control_dim)  # column-major (m_e × I): one action a column

    def _declared_ego_candidates_function(self) -> ca.Function:
        """E(z) as the CasADi Function ``z (n_z) -> (m_e × I)``, for code generation and the one-state path."""
        return self._ego_function  # type: ignore[return-value]
