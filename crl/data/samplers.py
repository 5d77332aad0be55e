"""A replay-buffer sampler that draws rows in proportion to fixed weights.

TorchRL's :class:`~torchrl.data.PrioritizedSampler` does this with a sum tree, but needs TorchRL's
compiled extension (``SumSegmentTreeFp32``), which the CPU wheels here lack; for weights fixed at
construction, ``torch.multinomial`` over the storage is all that is needed.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["WeightedSampler", "first_steps_weights"]


class WeightedSampler(Sampler):
    """Sample storage indices with replacement, row ``i`` with probability ``weights[i] / weights.sum()``.

    Example:
        >>> from torchrl.data import ReplayBuffer, TensorStorage
        >>> rows = TensorDict({"x": torch.arange(4)}, batch_size=[4])
        >>> buffer = ReplayBuffer(storage=TensorStorage(rows), sampler=WeightedSampler(torch.tensor([3., 1, 0, 0])), batch_size=8)
        >>> set(buffer.sample()["x"].tolist()) <= {0, 1}
        True
    """

    def __init__(self, weights: torch.Tensor):
        weights = torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
        if not (torch.isfinite(weights).all() and (weights >= 0).all() and weights.sum() > 0):
            raise ValueError("sampling weights must be finite, >= 0 and not all zero")
        self.weights = weights

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) != len(self.weights):
            raise ValueError(f"the storage holds {len(storage)} rows but the sampler has {len(self.weights)} weights")
        return torch.multinomial(self.weights, batch_size, replacement=True), {}

    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:  # the weights are rebuilt from the data, as the storage is
        ...

    def loads(self, path) -> None:
        ...

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return


def first_steps_weights(steps: torch.Tensor, first: int, share: float) -> torch.Tensor:
    """Row weights under which the rows of each demo's first ``first`` steps (``steps < first``)
    make up ``share`` of the draws in expectation, the other rows sharing the rest uniformly."""
    if not 0.0 < share < 1.0:
        raise ValueError(f"curriculum.first_steps_share={share} must be in (0, 1) (0 turns it off)")
    early = steps < first
    n_early, n_rest = int(early.sum()), int((~early).sum())
    if n_early == 0 or n_rest == 0:
        raise ValueError(f"curriculum.first_steps={first}: {n_early} of {len(steps)} rows fall in the first steps; "
                         "oversampling needs rows both inside and outside them")
    weights = torch.ones(len(steps), dtype=torch.float64)
    weights[early] = share * n_rest / ((1.0 - share) * n_early)
    return weights
