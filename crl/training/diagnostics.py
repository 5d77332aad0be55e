"""What a log row measures besides the loss: the gradient per module, and how much the predicted
chunk depends on each input (the instruction's words, each proprio entry). :class:`Diagnostics` is the
callback that measures them at each log step, between backward and the optimizer step."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import NonTensorStack, TensorDictBase

from crl import keys
from crl.modules.policy import CompressorVLAPolicy
from crl.training.loop import Callback

__all__ = ["Diagnostics", "module_grad_norms", "instruction_effect", "state_effects"]


class Diagnostics(Callback):
    """At the step of each log row: the gradient norm per module (``grad_norm.<module>``), :func:`instruction_effect`
    (where the batch's rows hold several instructions; the last measured value is kept until the next) and
    :func:`state_effects` per proprio entry of ``state_columns`` (``state_effect.<entry>``), measured on the batch
    just trained on, before the weights change. None of them under fsdp (a shard's norm is not its module's; the
    effects' forwards break the next checkpoint, see :meth:`after_backward`).

    Args:
        state_columns: proprio entry -> its columns of the state (the demo dataset's ``meta["state_columns"]``).
    """

    def __init__(self, state_columns: dict[str, Sequence[int]] | None = None):
        self.state_columns = state_columns or {}
        self.instruction_effect: float | None = None

    def after_backward(self, trainer, batch: TensorDictBase) -> None:
        # rank 0 measures; nothing under fsdp, where a shard's norm is not its module's and a no-grad forward between
        # backward and the optimizer step leaves the root unit's action_queries gathering to a tensor without data
        # (data_ptr 0; torch 2.13), which the next full-state checkpoint then fails to write (safetensors: "invalid
        # shape, data type, or offset")
        if (trainer.step + 1) % trainer.cfg.log_every or not trainer.dist.is_main or trainer.fsdp:
            return
        trainer.row.update({f"grad_norm.{name}": value for name, value in module_grad_norms(trainer.policy.model).items()})
        effect = instruction_effect(trainer.policy, batch)
        self.instruction_effect = effect if effect is not None else self.instruction_effect
        if self.instruction_effect is not None:
            trainer.row["instruction_effect"] = self.instruction_effect
        trainer.row.update({f"state_effect.{name}": value
                            for name, value in state_effects(trainer.policy, batch, self.state_columns).items()})


def module_grad_norms(model: torch.nn.Module) -> dict[str, float]:
    """The gradient's L2 norm per module: the policy's top-level modules, the compressor's one level
    down (``compressor.stc``, ``compressor.src``), each parameter in one entry; parameters without
    a gradient are left out. Read the share of each path in the update (a plateaued path's norm
    stays near zero while the others' do not).

    Example:
        >>> sorted(module_grad_norms(policy.model))  # after a backward pass
        ['action_head', 'action_queries', 'compressor.src', 'compressor.stc', 'language_model', ...]
    """
    squares: dict[str, torch.Tensor] = {}
    for name, param in model.named_parameters():
        if param.grad is None:
            continue
        parts = name.split(".")
        module = ".".join(parts[:2]) if parts[0] == "compressor" and len(parts) > 2 else parts[0]
        squares[module] = squares.get(module, 0.0) + param.grad.detach().float().pow(2).sum()
    return {module: float(total.sqrt()) for module, total in squares.items()}


@torch.no_grad()
def instruction_effect(policy: CompressorVLAPolicy, batch: TensorDictBase, rows: int = 16) -> float | None:
    """How much the predicted chunk depends on the words: the mean absolute change of the normalised
    chunk when each of the first ``rows`` rows of ``batch`` gets the next row's instruction instead of
    its own (rows whose texts differ; action-standard-deviation units). About 0: the policy ignores the
    instruction, the plateau of a multi-instruction dataset where a policy fits the rows without the
    words; ``None`` where no two rows' texts differ or the rows are not the policy's input (token rows).

    Example:
        >>> instruction_effect(policy, batch)  # colour-suite batches: ~0.01-0.03 on the plateau, 0.17-0.57 reading the words
    """
    if keys.INSTRUCTION_KEY not in batch.keys() or any(key not in batch.keys(True) for key in policy.in_keys):
        return None
    sample = batch[: min(rows, batch.shape[0])]
    words = sample.get_non_tensor(keys.INSTRUCTION_KEY)  # one string for every row, or one per row
    texts = [words] * sample.shape[0] if isinstance(words, str) else list(words)
    others = texts[1:] + texts[:1]
    differ = torch.tensor([a != b for a, b in zip(texts, others)])
    if not differ.any():
        return None
    was_training = policy.training
    policy.eval()
    try:
        own = policy(sample.select(*policy.in_keys).copy()).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
        swapped = sample.select(*policy.in_keys).copy()
        swapped.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(others))
        theirs = policy(swapped).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
    finally:
        policy.train(was_training)
    change = (own - theirs).abs().flatten(1).mean(1)  # per row
    return float(change[differ.to(change.device)].mean())


@torch.no_grad()
def state_effects(policy: CompressorVLAPolicy, batch: TensorDictBase, columns: dict[str, Sequence[int]],
                  rows: int = 16) -> dict[str, float]:
    """Does the chunk read each proprio entry? Per entry of ``columns`` (a name -> its columns of the
    state, the dataset's ``meta["state_columns"]``): the mean absolute change of the normalised chunk
    when each of the first ``rows`` rows gets the next row's value of that entry, as
    :func:`instruction_effect` does for the words (rows whose values differ; nothing where none do,
    or where the policy reads no state or the rows are not its input).

    Example:
        >>> state_effects(policy, batch, {"qpos": range(9), "goal_pos": range(16, 19)})
        {'qpos': 0.41, 'goal_pos': 0.006}  # a policy that grasps and never carries: it does not read the goal
    """
    if keys.STATE_KEY not in policy.in_keys or any(key not in batch.keys(True) for key in policy.in_keys):
        return {}
    sample = batch[: min(rows, batch.shape[0])].select(*policy.in_keys).copy()
    state = sample.get(keys.STATE_KEY)
    was_training = policy.training
    policy.eval()
    effects = {}
    try:
        own = policy(sample.copy()).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
        for name, cols in columns.items():
            cols = torch.as_tensor(list(cols), device=state.device)
            theirs = state.clone()
            theirs[:, cols] = state.roll(-1, 0)[:, cols]
            differ = (theirs[:, cols] != state[:, cols]).any(-1)
            if not differ.any():
                continue
            swapped = sample.copy()
            swapped.set(keys.STATE_KEY, theirs)
            change = (own - policy(swapped).get(keys.ACTION_CHUNK_NORMALIZED_KEY)).abs().flatten(1).mean(1)
            effects[name] = float(change[differ].mean())
    finally:
        policy.train(was_training)
    return effects
