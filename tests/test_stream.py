"""The streaming verifier (issue 13, deliverable 4): same states and certificate as sampling everything first,
a bounded number of shards in flight, counts-only mode, and progress in rollouts per second."""

from concurrent.futures import Future

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import sample_region, verify
from toolbox.conformal.regions import SafeSetRegion
from toolbox.conformal.sampler import StreamingSampler
from toolbox.filters import make_filter


@pytest.fixture(scope="module")
def corridor():
    return scenarios.get("corridor")


@pytest.fixture(scope="module")
def switch(corridor):
    return make_filter(corridor, "switch", level=0.1)


@pytest.mark.parametrize("n, shard_size", [(1, 1), (100, 7), (3000, 1000), (5000, 2048), (4500, 5000)])
def test_streamed_shards_are_the_sampled_states_in_order(corridor, n, shard_size):
    region = SafeSetRegion(corridor.value, 0.1)
    reference = sample_region(corridor, region, n, 3)
    sampler = StreamingSampler(corridor, region, n, 3, shard_size, None)
    shards = list(sampler)
    assert [index for index, _, _ in shards] == list(range(len(shards)))
    assert all(len(states) == shard_size for _, states, _ in shards[:-1]) and 0 < len(shards[-1][1]) <= shard_size
    assert np.array_equal(np.concatenate([s for _, s, _ in shards]), reference.initial.states.numpy())
    assert np.array_equal(np.concatenate([t for _, _, t in shards]), reference.initial.true_types.numpy())
    assert sampler.acceptance_rate == reference.acceptance_rate and sampler.n_drawn == reference.n_drawn


def test_counts_only_gives_the_same_certificate(corridor, switch):
    options = dict(method="directcp", n_samples=500, confidence=1e-3, seed=1, shard_size=64, progress=False)
    full = verify(corridor, switch, **options)
    counts = verify(corridor, switch, keep_trials=False, **options)
    assert counts.certificate.same_result_as(full.certificate)
    assert full.certificate.n_failures == int(full.rollouts.unsafe.sum()) > 0
    assert counts.rollouts is None and counts.initial_states is None
    with pytest.raises(TypeError, match="return_rollouts"):  # the old keyword is gone, not silently ignored
        verify(corridor, switch, keep_trials=False, return_rollouts=True, **options)


class LazyExecutor:
    """Runs a task only when its result is asked for; records how many were submitted but not yet gathered."""

    def __init__(self):
        self.outstanding = 0
        self.most_outstanding = 0

    def submit(self, fn, *args):
        self.outstanding += 1
        self.most_outstanding = max(self.most_outstanding, self.outstanding)
        executor = self

        class _Lazy(Future):
            def result(self, timeout=None):
                if not self.done():
                    executor.outstanding -= 1
                    self.set_result(fn(*args))
                return super().result(timeout)

        return _Lazy()


def test_at_most_max_in_flight_shards_are_outstanding(corridor, switch):
    executor = LazyExecutor()
    options = dict(method="directcp", n_samples=300, confidence=1e-3, seed=1, shard_size=10, progress=False)
    lazy = verify(corridor, switch, executor=executor, max_in_flight=3, **options)
    assert executor.most_outstanding == 3
    assert lazy.certificate.same_result_as(verify(corridor, switch, **options).certificate)


def test_progress_shows_rollouts_per_second(corridor, switch, capsys):
    verify(corridor, switch, method="directcp", n_samples=200, confidence=1e-3, seed=1, shard_size=50, progress=True)
    err = capsys.readouterr().err
    assert "rollouts" in err and "rollout/s" in err, err[-500:]


def test_bad_streaming_arguments_name_themselves(corridor, switch):
    options = dict(method="directcp", n_samples=10, confidence=1e-3, seed=1, progress=False)
    with pytest.raises(ValueError, match="retries"):
        verify(corridor, switch, retries=-1, **options)
    with pytest.raises(ValueError, match="max_in_flight"):
        verify(corridor, switch, max_in_flight=0, **options)
    assert torch.get_num_threads() == 1
