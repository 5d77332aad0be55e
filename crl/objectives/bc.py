"""Behaviour cloning of action chunks: TorchRL's ``BCLoss`` (L1, pad mask) in normalised units."""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.objectives import BCLoss

from crl import keys

__all__ = ["ChunkBCLoss"]


class ChunkBCLoss(BCLoss):
    """L1 between the predicted and demonstrated chunks, padded steps excluded (OpenVLA-OFT's loss).

    A thin ``BCLoss`` subclass: the demonstrated chunk (``("vla_action", "chunk")``, env units) is
    normalised with the policy's own statistics and compared with the policy's normalised
    prediction (``("vla_action", "chunk_normalized")``), so every action dimension weighs the
    same whatever its scale (gripper +-1 against 5 mm position deltas). Padded steps past an
    episode's end (``action_is_pad``) are masked out by ``BCLoss`` itself.

    Returns ``loss_bc``.

    Example:
        >>> loss = ChunkBCLoss(policy)
        >>> loss(batch)["loss_bc"].backward()
    """

    def __init__(self, policy, *, target_key=keys.ACTION_CHUNK_KEY):
        super().__init__(policy, loss_function="l1")
        self.set_keys(action=keys.ACTION_CHUNK_NORMALIZED_KEY, pad_mask=keys.ACTION_IS_PAD_KEY)
        self._target_key = target_key
        # a bound method, not a submodule: the policy's parameters stay registered once, in BCLoss
        object.__setattr__(self, "_normalise", policy.model.normalise_actions)

    @property
    def in_keys(self):
        return [k for k in super().in_keys if k != keys.ACTION_CHUNK_NORMALIZED_KEY] + [self._target_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target = tensordict.get(self._target_key, None)
        if target is None:
            raise KeyError(f"ChunkBCLoss needs the demonstrated chunk at {self._target_key!r}")
        if keys.ACTION_IS_PAD_KEY not in tensordict.keys():
            raise KeyError(f"ChunkBCLoss needs {keys.ACTION_IS_PAD_KEY!r}, which steps of each chunk run past the episode's end "
                           "(all False where none do); without it padded steps would be trained as actions")
        tensordict = tensordict.copy()
        tensordict.set(keys.ACTION_CHUNK_NORMALIZED_KEY, self._normalise(target))
        return super().forward(tensordict)
