"""Regions of information space that certificates hold on, and i.i.d. sampling from P_0 restricted to them.

Two regions, one per verification method:

* `SafeSetRegion`: Ω_δ = {z | V(z) ≥ δ}, the learned safe set (DirectCP, paper Sec. 4.1);
* `TrustedInferenceRegion`: Ω_δ|h = {z | V(z) ≥ δ, h_L(z) ≥ 0} (JIST, paper Def. 2).

``region.contains(states)`` is also the deployment-time check of Algorithm 2: a verified filter
is used from z_0 only if ``region.contains(z_0)``. A NaN value or inference score is never inside
(it is counted in `RegionMembership`), so a broken network shrinks the region instead of widening it.

`sample_region` draws N i.i.d. initial states from P_0 conditioned on a region by rejection
sampling. Its determinism contract: the states depend only on ``(seed, n)``. Proposals come in
blocks of `PROPOSAL_BLOCK_SIZE` draws from P_0; block ``i`` uses the generator of the ``i``-th
child of ``numpy.random.SeedSequence(seed).spawn``; blocks are tested one by one, in order, each
as one batch of exactly `PROPOSAL_BLOCK_SIZE` rows; accepted states are kept in proposal order and
the first N are returned. So a smaller N gives a prefix of a larger one, and nothing depends on
how the caller later shards or distributes the states.
"""

from __future__ import annotations

import abc
import warnings
from dataclasses import dataclass
from typing import Callable, Iterator, Optional, Union

import numpy as np
import torch

from toolbox.checks import check_level as _check_level
from toolbox.checks import check_positive_int as _check_positive_int
from toolbox.streams import seed_sequence
from toolbox.scenarios.base import InitialStates, InteractionScenario

__all__ = [
    "DEFAULT_MAX_DRAWS_PER_SAMPLE",
    "PROPOSAL_BLOCK_SIZE",
    "Region",
    "RegionMembership",
    "RegionSample",
    "RegionSamplingError",
    "SafeSetRegion",
    "TrustedInferenceRegion",
    "evaluate_on_states",
    "proposal_generator",
    "region_for",
    "sample_region",
    "too_rare_message",
]

PROPOSAL_BLOCK_SIZE = 2048
"""Draws from P_0 per proposal block. Part of the determinism contract: changing it changes which states a seed
gives, so it is a constant, not an argument."""

DEFAULT_MAX_DRAWS_PER_SAMPLE = 200
"""``max_draws`` of the region samplers defaults to this × N."""

StateFunction = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class RegionMembership:
    """Which states of a batch lie in a region, and which were rejected because of a NaN.

    Attributes:
        inside: (…,) bool, the state is in the region.
        nan_value: (…,) bool, V(z) was NaN (such a state is not inside).
        nan_score: (…,) bool, h_L(z) was NaN (such a state is not inside); all False for Ω_δ.
    """

    inside: torch.Tensor
    nan_value: torch.Tensor
    nan_score: torch.Tensor

    @property
    def nan(self) -> torch.Tensor:
        """(…,) bool, V or h_L was NaN."""
        return self.nan_value | self.nan_score

    @property
    def n_inside(self) -> int:
        """Number of states in the region."""
        return int(self.inside.sum())

    @property
    def n_nan(self) -> int:
        """Number of states rejected because V or h_L was NaN."""
        return int(self.nan.sum())


class Region(abc.ABC):
    """A subset of information space, decided by a batched membership test.

    Attributes:
        value: V, a callable (…, n) -> (…).
        level: δ, the safe-set level.
    """

    value: StateFunction
    level: float

    @property
    @abc.abstractmethod
    def method(self) -> str:
        """The verification method whose certificate holds on this region: "directcp" or "jist"."""

    @property
    @abc.abstractmethod
    def symbol(self) -> str:
        """The region's name in the paper's notation, e.g. "Ω_δ"."""

    @abc.abstractmethod
    def classify(self, states: torch.Tensor) -> RegionMembership:
        """Membership of each state, with the NaN rejections.

        Args:
            states: (…, n) information states.

        Returns:
            The membership; ``inside`` has shape (…,).
        """

    def contains(self, states: torch.Tensor) -> torch.Tensor:
        """(…,) bool: whether each state lies in the region (NaN V or h_L: not inside).

        This is the check of Algorithm 2: deploy the verified filter from z_0 only if it is inside.

        Args:
            states: (…, n) information states, e.g. one z_0 of shape (n,) or a batch (B, n).
        """
        return self.classify(states).inside

    @abc.abstractmethod
    def with_level(self, level: float) -> "Region":
        """The same region at another δ."""

    def describe(self) -> str:
        """A one-line description, e.g. ``"Ω_δ = {V ≥ 0.1}"``."""
        return f"{self.symbol} = {{{self._condition()}}}"

    @abc.abstractmethod
    def _condition(self) -> str: ...

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.describe()})"


@dataclass(frozen=True, eq=False, repr=False)
class SafeSetRegion(Region):
    """Ω_δ = {z | V(z) ≥ δ}: the learned safe set, where DirectCP certifies (paper Sec. 4.1).

    Args:
        value: V, a callable (…, n) -> (…) (e.g. a `toolbox.networks.ValueNetwork`).
        level: δ, a finite number.
    """

    value: StateFunction
    level: float

    def __post_init__(self) -> None:
        _check_callable(self.value, "value")
        object.__setattr__(self, "level", _check_level(self.level))

    @property
    def method(self) -> str:
        return "directcp"

    @property
    def symbol(self) -> str:
        return "Ω_δ"

    @torch.no_grad()
    def classify(self, states: torch.Tensor) -> RegionMembership:
        V = evaluate_on_states(self.value, states, "value")
        nan_value = torch.isnan(V)
        inside = (V >= self.level) & ~nan_value  # Ω_δ = {V ≥ δ}; NaN compares False, made explicit
        return RegionMembership(inside=inside, nan_value=nan_value, nan_score=torch.zeros_like(nan_value))

    def with_level(self, level: float) -> "SafeSetRegion":
        return SafeSetRegion(self.value, level)

    def _condition(self) -> str:
        return f"V ≥ {self.level:g}"


@dataclass(frozen=True, eq=False, repr=False)
class TrustedInferenceRegion(Region):
    """Ω_δ|h = {z | V(z) ≥ δ, h_L(z) ≥ 0}: the trusted inference region, where JIST certifies (paper Def. 2).

    Args:
        value: V, a callable (…, n) -> (…).
        level: δ, a finite number.
        inference_score: h_L, a callable (…, n) -> (…), ≥ 0 where inference is predicted to hold.
    """

    value: StateFunction
    level: float
    inference_score: StateFunction

    def __post_init__(self) -> None:
        _check_callable(self.value, "value")
        _check_callable(self.inference_score, "inference_score")
        object.__setattr__(self, "level", _check_level(self.level))

    @property
    def method(self) -> str:
        return "jist"

    @property
    def symbol(self) -> str:
        return "Ω_δ|h"

    @torch.no_grad()
    def classify(self, states: torch.Tensor) -> RegionMembership:
        V = evaluate_on_states(self.value, states, "value")
        h = evaluate_on_states(self.inference_score, states, "inference_score")
        nan_value, nan_score = torch.isnan(V), torch.isnan(h)
        inside = (V >= self.level) & (h >= 0) & ~nan_value & ~nan_score  # Def. 2
        return RegionMembership(inside=inside, nan_value=nan_value, nan_score=nan_score)

    def with_level(self, level: float) -> "TrustedInferenceRegion":
        return TrustedInferenceRegion(self.value, level, self.inference_score)

    def _condition(self) -> str:
        return f"V ≥ {self.level:g}, h_L ≥ 0"


def region_for(method: str, value: StateFunction, level: float,
               inference_score: Optional[StateFunction] = None) -> Region:
    """The region a method certifies on: Ω_δ for ``"directcp"``, Ω_δ|h for ``"jist"``.

    Args:
        method: ``"directcp"`` or ``"jist"`` (case-insensitive).
        value: V.
        level: δ.
        inference_score: h_L; required for ``"jist"``, ignored for ``"directcp"``.

    Raises:
        ValueError: on an unknown method, or ``"jist"`` without ``inference_score``.
    """
    name = method.lower() if isinstance(method, str) else method
    if name == "directcp":
        return SafeSetRegion(value, level)
    if name == "jist":
        if inference_score is None:
            raise ValueError("inference_score is required for method='jist' (Ω_δ|h needs h_L), got None")
        return TrustedInferenceRegion(value, level, inference_score)
    raise ValueError(f"method must be 'directcp' or 'jist', got {method!r}")


class RegionSamplingError(RuntimeError):
    """The region accepts too small a fraction of P_0 to reach N samples within ``max_draws``."""


@dataclass(frozen=True, eq=False)
class RegionSample:
    """N i.i.d. initial states from P_0 restricted to a region, and how many draws they took.

    Unpacks as ``initial, acceptance_rate, n_drawn = sample_region(...)``.

    Attributes:
        initial: the N accepted initial states and true types, in proposal order
            (``initial.n_drawn`` equals ``n_drawn``).
        acceptance_rate: accepted / drawn over the proposal blocks used, an estimate of P_0(region).
        n_drawn: number of P_0 draws in the blocks used (a multiple of `PROPOSAL_BLOCK_SIZE`).
        n_accepted: number of those draws inside the region (≥ N; the first N are kept).
        n_nan: number of those draws rejected because V or h_L was NaN.
        n_blocks: number of proposal blocks used.
    """

    initial: InitialStates
    acceptance_rate: float
    n_drawn: int
    n_accepted: int
    n_nan: int
    n_blocks: int

    def __iter__(self) -> Iterator:
        return iter((self.initial, self.acceptance_rate, self.n_drawn))


def proposal_generator(seed: Union[int, np.random.SeedSequence], block: int) -> np.random.Generator:
    """The generator of proposal block ``block``: the ``block``-th child of ``SeedSequence(seed).spawn``.

    Built directly from the child's spawn key, so block ``i`` never depends on how many blocks came
    before it or on any spawning state.

    Args:
        seed: a non-negative integer, or a SeedSequence whose children are used.
        block: the block index, ≥ 0.
    """
    root = seed_sequence(seed)
    child = np.random.SeedSequence(root.entropy, spawn_key=tuple(root.spawn_key) + (int(block),),
                                   pool_size=root.pool_size)
    return np.random.default_rng(child)


def sample_region(
    scenario: InteractionScenario,
    region: Optional[Region],
    n_samples: Optional[int] = None,
    seed: Union[int, np.random.SeedSequence, None] = None,
    *,
    max_draws: Optional[int] = None,
    progress: bool = True,
) -> RegionSample:
    """Draw N i.i.d. initial states from P_0 restricted to ``region``, by rejection sampling.

    Block ``i`` of `PROPOSAL_BLOCK_SIZE` draws comes from ``scenario.sample_initial_states`` with
    `proposal_generator` ``(seed, i)``; each block is tested by ``region.classify`` as one batch;
    accepted states are kept in order until N are reached. The result depends only on ``(seed, n)``
    (and the scenario and region): a smaller N gives a prefix of a larger one.

    Args:
        scenario: supplies P_0 (``sample_initial_states``).
        region: the region to condition on; ``None`` accepts every draw (plain P_0).
        n_samples: N, the number of states, a positive integer fixed in advance.
        seed: a non-negative integer (or a SeedSequence, for a stream of its own); required.
        max_draws: give up after this many P_0 draws; defaults to 200 × N.
        progress: show a tqdm bar over proposal blocks (``True`` by default, like every ``progress`` of the
            public API).

    Returns:
        The N states with the acceptance rate and draw counts; unpacks as
        ``(initial, acceptance_rate, n_drawn)``.

    Raises:
        ValueError: if ``n`` or ``max_draws`` is not a positive integer, or ``seed`` is invalid.
        RegionSamplingError: if N states are not reached within ``max_draws`` draws; the message
            names the region and the measured acceptance rate.

    Warns:
        RuntimeWarning: if any proposal was rejected because V or h_L was NaN.
    """
    if n_samples is None or seed is None:
        raise ValueError(f"sample_region needs n_samples and seed, got n_samples={n_samples!r}, seed={seed!r}")
    N = _check_positive_int(n_samples, "n_samples")
    cap = DEFAULT_MAX_DRAWS_PER_SAMPLE * N if max_draws is None else _check_positive_int(max_draws, "max_draws")
    root = seed_sequence(seed)
    accepted_states: list[torch.Tensor] = []
    accepted_types: list[torch.Tensor] = []
    n_accepted = n_drawn = n_nan = n_blocks = 0
    bar = _progress_bar(progress, total=None, desc=f"sampling {region.symbol if region else 'P_0'}",
                        unit="block")
    try:
        while n_accepted < N:
            if n_drawn >= cap:
                raise RegionSamplingError(too_rare_message(region, N, n_accepted, n_drawn, cap))
            block = scenario.sample_initial_states(PROPOSAL_BLOCK_SIZE, proposal_generator(root, n_blocks))
            if region is None:
                keep = torch.ones(len(block), dtype=torch.bool, device=block.states.device)
            else:
                membership = region.classify(block.states)
                keep = membership.inside
                n_nan += membership.n_nan
            accepted_states.append(block.states[keep])
            accepted_types.append(block.true_types[keep])
            n_accepted += int(keep.sum())
            n_drawn += len(block)
            n_blocks += 1
            bar.update(1)
    finally:
        bar.close()
    if n_nan and region is not None:  # only region.classify counts NaNs
        warnings.warn(f"{n_nan} of {n_drawn} proposals were rejected from {region.describe()} because V or h_L "
                      f"was NaN", RuntimeWarning, stacklevel=2)
    initial = InitialStates(states=torch.cat(accepted_states)[:N], true_types=torch.cat(accepted_types)[:N],
                            n_drawn=n_drawn)
    return RegionSample(initial=initial, acceptance_rate=n_accepted / n_drawn, n_drawn=n_drawn,
                        n_accepted=n_accepted, n_nan=n_nan, n_blocks=n_blocks)


def too_rare_message(region: Optional[Region], N: int, n_accepted: int, n_drawn: int, cap: int) -> str:
    """The `RegionSamplingError` message: ``region`` accepted ``n_accepted`` of ``n_drawn`` draws, short of N within ``cap``."""
    name = region.describe() if region is not None else "P_0"
    rate = n_accepted / n_drawn if n_drawn else 0.0
    if n_accepted:
        needed = f"N = {N} needs about {N / rate:.3g} draws"
    else:
        needed = f"N = {N} cannot be reached at this rate"
    return (f"region {name} accepted {n_accepted} of {n_drawn} draws from P_0 (acceptance rate {rate:.3g}); "
            f"{needed}, above max_draws = {cap}. Lower the level δ, check V and h_L, or raise max_draws")


def evaluate_on_states(function: StateFunction, states: torch.Tensor, name: str) -> torch.Tensor:
    """``function(states)`` as shape ``states.shape[:-1]`` (a trailing 1 is dropped), checked.

    Raises:
        ValueError: if ``states`` is not a floating tensor, or the output (of ``name``) is not a tensor of that shape.
    """
    if not isinstance(states, torch.Tensor) or states.ndim < 1 or not states.is_floating_point():
        raise ValueError(f"states must be a floating-point torch.Tensor of shape (…, n), got "
                         f"{getattr(states, 'shape', type(states).__name__)}")
    out = function(states)
    if not isinstance(out, torch.Tensor):
        raise ValueError(f"{name} must return a torch.Tensor, got {type(out).__name__}")
    batch = states.shape[:-1]
    if out.shape != batch and out.shape == (*batch, 1):
        out = out[..., 0]
    if out.shape != batch:
        raise ValueError(f"{name} must map states of shape {tuple(states.shape)} to shape {tuple(batch)}, "
                         f"got {tuple(out.shape)}")
    return out


def _check_callable(function: object, name: str) -> None:
    if not callable(function):
        raise ValueError(f"{name} must be a callable (…, n) -> (…), got {type(function).__name__}")


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(enabled: bool, **options):
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(**options)
