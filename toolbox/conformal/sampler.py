"""The streaming region sampler of `verify`: `sample_region`'s N states, handed out shard by shard.

The same proposal blocks (`toolbox.conformal.regions.proposal_generator`), tested in the same order and
stopped at the same block as `toolbox.conformal.regions.sample_region`, so the concatenated shards are
exactly its N states and the acceptance rate is the same number; only up to one shard plus one proposal
block of states is held at a time, so memory is bounded by the shard size, not by N.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Iterator, Optional

import numpy as np

from toolbox.checks import check_positive_int
from toolbox.streams import seed_sequence

if TYPE_CHECKING:
    from toolbox.conformal.regions import Region
    from toolbox.scenarios.base import InteractionScenario

__all__ = ["StreamingSampler"]


class StreamingSampler:
    """Iterating gives ``(index, states, true_types)`` numpy shards of S states (the last one may be shorter).

    Args:
        scenario: supplies P_0.
        region: the region the states are drawn from.
        n: N, the number of states (a positive integer).
        seed: the seed of the proposal stream (as for `sample_region`).
        shard_size: S, the states per shard (a positive integer).
        max_draws: give up after this many P_0 draws (`RegionSamplingError`); defaults to 200 × N.

    Attributes:
        n_accepted: proposals accepted so far (all of the accepted blocks, also beyond N).
        n_drawn: proposals drawn so far.
        n_nan: proposals rejected because V or h_L was NaN.
        n_blocks: proposal blocks drawn so far.
    """

    def __init__(self, scenario: InteractionScenario, region: Region, n: int, seed: int, shard_size: int,
                 max_draws: Optional[int]) -> None:
        from toolbox.conformal.regions import DEFAULT_MAX_DRAWS_PER_SAMPLE

        self.scenario, self.region = scenario, region
        self.n = check_positive_int(n, "n_samples")
        self.shard_size = check_positive_int(shard_size, "shard_size")
        self.root = seed_sequence(seed)
        self.cap = DEFAULT_MAX_DRAWS_PER_SAMPLE * self.n if max_draws is None else check_positive_int(max_draws,
                                                                                                     "max_draws")
        self.n_accepted = self.n_drawn = self.n_nan = self.n_blocks = 0

    @property
    def acceptance_rate(self) -> float:
        """The fraction of the proposals drawn that the region accepted."""
        return self.n_accepted / self.n_drawn

    def __iter__(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        states: list[np.ndarray] = []
        types: list[np.ndarray] = []
        buffered = emitted = index = 0
        while emitted < self.n:
            size = min(self.shard_size, self.n - emitted)
            while buffered < size and self.n_accepted < self.n:
                block_states, block_types = self._next_block(self.n - (emitted + buffered))
                states.append(block_states)
                types.append(block_types)
                buffered += len(block_states)
            all_states, all_types = np.concatenate(states), np.concatenate(types)
            yield index, all_states[:size].copy(), all_types[:size].copy()
            states, types = [all_states[size:]], [all_types[size:]]
            buffered -= size
            emitted += size
            index += 1

    def _next_block(self, wanted: int) -> tuple[np.ndarray, np.ndarray]:
        """The accepted states of the next proposal block, at most ``wanted`` of them (numpy copies)."""
        from toolbox.conformal.regions import (PROPOSAL_BLOCK_SIZE, RegionSamplingError, proposal_generator,
                                               too_rare_message)

        if self.n_drawn >= self.cap:
            raise RegionSamplingError(too_rare_message(self.region, self.n, self.n_accepted, self.n_drawn, self.cap))
        block = self.scenario.sample_initial_states(PROPOSAL_BLOCK_SIZE, proposal_generator(self.root, self.n_blocks))
        membership = self.region.classify(block.states)
        keep = membership.inside
        self.n_nan += membership.n_nan
        self.n_accepted += int(keep.sum())
        self.n_drawn += len(block)
        self.n_blocks += 1
        take = min(int(keep.sum()), wanted)
        return (block.states[keep][:take].detach().cpu().numpy().copy(),
                block.true_types[keep][:take].detach().cpu().numpy().copy())

    def warn_nan(self, stacklevel: int = 2) -> None:
        """Warn (RuntimeWarning, at ``stacklevel`` as for `warnings.warn`) if any proposal was rejected because
        V or h_L was NaN."""
        if self.n_nan:
            warnings.warn(f"{self.n_nan} of {self.n_drawn} proposals were rejected from {self.region.describe()} "
                          f"because V or h_L was NaN", RuntimeWarning, stacklevel=stacklevel + 1)
