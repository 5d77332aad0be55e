"""crl.data.samplers: weighted draws through a real TorchRL replay buffer."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer, TensorStorage

from crl.data.samplers import WeightedSampler, first_steps_weights


class TestWeightedSampler:
    def test_rows_are_drawn_in_proportion_to_their_weights(self):
        rows = TensorDict({"x": torch.arange(4)}, batch_size=[4])
        torch.manual_seed(0)
        buffer = ReplayBuffer(storage=TensorStorage(rows), sampler=WeightedSampler(torch.tensor([6.0, 3.0, 1.0, 0.0])), batch_size=20_000)
        counts = torch.bincount(buffer.sample()["x"], minlength=4).double() / 20_000
        torch.testing.assert_close(counts, torch.tensor([0.6, 0.3, 0.1, 0.0], dtype=torch.float64), atol=0.015, rtol=0)
        torch.manual_seed(0)
        again = ReplayBuffer(storage=TensorStorage(rows), sampler=WeightedSampler(torch.tensor([6.0, 3.0, 1.0, 0.0])), batch_size=50)
        first = again.sample()["x"]
        torch.manual_seed(0)
        assert torch.equal(again.sample()["x"], first)  # the global RNG decides, as RandomSampler's draws (resume repeats them)

    def test_bad_weights_and_a_storage_of_another_size_are_refused(self):
        with pytest.raises(ValueError, match="finite, >= 0 and not all zero"):
            WeightedSampler(torch.tensor([0.0, 0.0]))
        with pytest.raises(ValueError, match="finite, >= 0"):
            WeightedSampler(torch.tensor([1.0, -1.0]))
        rows = TensorDict({"x": torch.arange(3)}, batch_size=[3])
        with pytest.raises(ValueError, match="the storage holds 3 rows but the sampler has 2 weights"):
            ReplayBuffer(storage=TensorStorage(rows), sampler=WeightedSampler(torch.ones(2)), batch_size=2).sample()


class TestFirstStepsWeights:
    def test_the_first_steps_rows_get_the_share_asked_for(self):
        steps = torch.tensor([0, 4, 8, 12, 0, 4, 8, 12, 16, 20])  # two demos; 2 of 10 rows at step 0
        weights = first_steps_weights(steps, 4, 0.5)
        assert float(weights[steps < 4].sum() / weights.sum()) == pytest.approx(0.5)
        assert (weights[steps >= 4] == 1).all()
        assert float(first_steps_weights(steps, 5, 0.25)[steps < 5].sum() / first_steps_weights(steps, 5, 0.25).sum()) == pytest.approx(0.25)
        with pytest.raises(ValueError, match=r"first_steps_share=1.0 must be in \(0, 1\)"):
            first_steps_weights(steps, 4, 1.0)
        with pytest.raises(ValueError, match="curriculum.first_steps=100: 10 of 10 rows fall in the first steps"):
            first_steps_weights(steps, 100, 0.5)
