"""Compressor-VLA as TensorDict modules: an encoder, a decoder, the policy, the closed-loop actor.

- :class:`CompressorVLAEncoder` reads ``("observation", "image", <camera>)`` and
  ``language_instruction``; writes the compressed visual tokens at
  ``("vla_observation", "visual_tokens")`` (and, on request, the STC / SRC attention maps).
- :class:`CompressorVLADecoder` reads those tokens, ``("observation", "state")`` and the
  instruction; writes ``("vla_action", "chunk")`` (env units), ``("vla_action",
  "chunk_normalized")`` and ``action`` (the chunk's first step).
- :class:`CompressorVLAPolicy` is the two in sequence, a ``TensorDictSequential``; a replay buffer
  that stores the encoder's tokens can train the decoder alone.
- :func:`make_closed_loop_actor` wraps the policy in TorchRL's ``MultiStepActorWrapper`` to run a
  chunk step by step, re-planning every ``replan_interval`` steps.

Not built on ``torchrl.modules.vla.VLAWrapperBase``: that base class has one ``_predict`` from
observation to chunk, and this policy's point is the split in two at the compressed tokens.
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from crl import keys
from crl.modules.config import PolicyConfig
from crl.modules.vla import CompressorVLA

__all__ = [
    "CompressorVLAEncoder", "CompressorVLADecoder", "CompressorVLAPolicy", "ChunkedActor", "make_closed_loop_actor", "with_init_tracker",
    "instruction_list",
]


def _get(td: TensorDictBase, key, reader: TensorDictModuleBase):
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"{type(reader).__name__} needs {key!r} in its input; it reads {reader.in_keys}")
    return value


def _share(half: TensorDictModuleBase, model: CompressorVLA, parts: dict) -> None:
    """Register only the ``parts`` of ``model`` that ``half`` runs, so that ``half.parameters()`` is
    what trains when that half trains alone; ``half.model`` still reaches the whole network."""
    object.__setattr__(half, "model", model)  # not a submodule: its parameters are not all ours
    for name, part in parts.items():
        setattr(half, name, part)


def _finite(value, key, reader: TensorDictModuleBase):
    """``value``, refused when it holds NaN or inf (integer frames always pass)."""
    if value.is_floating_point() and not torch.isfinite(value).all():
        bad = int((~torch.isfinite(value)).sum())
        raise ValueError(f"{type(reader).__name__}: {key!r} holds {bad} non-finite value(s) (NaN or inf); "
                         "the policy would return non-finite actions")
    return value


def _instructions(td: TensorDictBase, n: int, reader: TensorDictModuleBase) -> list[str]:
    """The instruction of each of the ``n`` flattened batch elements, as a list of strings."""
    return instruction_list(_get(td, keys.INSTRUCTION_KEY, reader), n)


def instruction_list(value, n: int) -> list[str]:
    """An instruction entry (one string, or a list / ``NonTensorStack`` of them, nested for
    multi-dim batches) as one string per each of ``n`` flattened batch elements."""
    if isinstance(value, str):
        return [value] * n
    texts = value.tolist() if hasattr(value, "tolist") else list(value)
    flat: list = []
    stack = [texts]
    while stack:  # flatten nested lists (multi-dim batches) in order
        item = stack.pop()
        if isinstance(item, (list, tuple)):
            stack.extend(reversed(item))
        else:
            flat.append(item)
    if len(flat) == 1 and n > 1:
        flat = flat * n
    if len(flat) != n:
        raise ValueError(f"got {len(flat)} instructions for a batch of {n}")
    return flat


class CompressorVLAEncoder(TensorDictModuleBase):
    """Vision tower + instruction-guided compressor as a TensorDict module.

    Args:
        model: the :class:`CompressorVLA` network (shared with the decoder).
        return_attention: also write the STC / SRC attention maps (``crl.keys.STC_ATTENTION_KEY``,
            ``crl.keys.SRC_ATTENTION_KEY``), for the paper's attention visualisations.

    Any leading batch shape works: ``[]`` for one env, ``[N]`` for N envs or a replay sample.
    """

    def __init__(self, model: CompressorVLA, *, return_attention: bool = False):
        super().__init__()
        _share(self, model, model.encoder_modules())
        self.return_attention = return_attention
        self.in_keys = [(*keys.IMAGE_KEY, c) for c in model.config.cameras] + [keys.INSTRUCTION_KEY]
        self.out_keys = [keys.VISUAL_TOKENS_KEY]
        if return_attention:
            maps = model.config.compressor.spec.attention
            self.out_keys += [keys.STC_ATTENTION_KEY] * ("stc" in maps) + [keys.SRC_ATTENTION_KEY] * ("src" in maps)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        n = batch_shape.numel()
        images = {}
        for key in self.in_keys[:-1]:
            image = _finite(_get(tensordict, key, self), key, self)
            images[key[-1]] = image.reshape(n, *image.shape[len(batch_shape):]).to(self.model.device, non_blocking=True)
        tokens, weights = self.model.encode(images, _instructions(tensordict, n, self), need_weights=self.return_attention)
        tensordict.set(keys.VISUAL_TOKENS_KEY, tokens.reshape(*batch_shape, *tokens.shape[1:]))
        if self.return_attention:
            for name, key in (("stc_attention", keys.STC_ATTENTION_KEY), ("src_attention", keys.SRC_ATTENTION_KEY)):
                if name in weights:
                    tensordict.set(key, weights[name].reshape(*batch_shape, *weights[name].shape[1:]))
        return tensordict


class CompressorVLADecoder(TensorDictModuleBase):
    """LLM backbone + L1 action head as a TensorDict module (OFT parallel decoding of a chunk)."""

    def __init__(self, model: CompressorVLA):
        super().__init__()
        _share(self, model, model.decoder_modules())
        self.in_keys = [keys.VISUAL_TOKENS_KEY] + ([keys.STATE_KEY] if model.config.proprio_dim else []) + [keys.INSTRUCTION_KEY]
        self.out_keys = [keys.ACTION_CHUNK_KEY, keys.ACTION_CHUNK_NORMALIZED_KEY, keys.ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        n = batch_shape.numel()
        tokens = _get(tensordict, keys.VISUAL_TOKENS_KEY, self)
        tokens = tokens.reshape(n, *tokens.shape[len(batch_shape):]).to(self.model.device, non_blocking=True)
        state = None
        if self.model.config.proprio_dim:
            state = _finite(_get(tensordict, keys.STATE_KEY, self), keys.STATE_KEY, self)
            state = state.reshape(n, state.shape[-1]).to(self.model.device, tokens.dtype, non_blocking=True)
        chunk = self.model.decode(tokens, state, _instructions(tensordict, n, self))  # (n, chunk, A), normalised
        actions = self.model.denormalise_actions(chunk)
        tensordict.set(keys.ACTION_CHUNK_NORMALIZED_KEY, chunk.reshape(*batch_shape, *chunk.shape[1:]))
        tensordict.set(keys.ACTION_CHUNK_KEY, actions.reshape(*batch_shape, *actions.shape[1:]))
        tensordict.set(keys.ACTION_KEY, actions[:, 0].reshape(*batch_shape, actions.shape[-1]))
        return tensordict


class CompressorVLAPolicy(TensorDictSequential):
    """The whole policy: encoder then decoder, one TensorDict module.

    Example:
        >>> from crl.modules import CompressorVLAPolicy, PolicyConfig
        >>> policy = CompressorVLAPolicy(PolicyConfig(action_dim=4, proprio_dim=20))
        >>> policy.in_keys[:2], policy.out_keys[-1]
        ([('observation', 'image', 'base_camera'), 'language_instruction'], 'action')
    """

    def __init__(self, config_or_model: PolicyConfig | CompressorVLA, *, return_attention: bool = False):
        model = config_or_model if isinstance(config_or_model, CompressorVLA) else CompressorVLA(config_or_model)
        super().__init__(CompressorVLAEncoder(model, return_attention=return_attention), CompressorVLADecoder(model))
        self.model = model

    @property
    def encoder(self) -> CompressorVLAEncoder:
        return self.module[0]

    @property
    def decoder(self) -> CompressorVLADecoder:
        return self.module[1]

    @property
    def config(self) -> PolicyConfig:
        return self.model.config

    def save_pretrained(self, directory: str | os.PathLike):
        return self.model.save_pretrained(directory)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, *, return_attention: bool = False) -> CompressorVLAPolicy:
        return cls(CompressorVLA.from_pretrained(directory), return_attention=return_attention)


class ChunkedActor(MultiStepActorWrapper):
    """TorchRL's ``MultiStepActorWrapper``, also for an unbatched env (batch size ``[]``).

    The TorchRL wrapper selects the envs to re-plan with ``tensordict[is_init]``, which on a
    0-dim tensordict adds a dimension and corrupts the cached chunk; here one env is run as a
    batch of one and the result written back.
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            return super().forward(tensordict)
        return tensordict.update(super().forward(tensordict.unsqueeze(0)).squeeze(0))


def make_closed_loop_actor(policy: CompressorVLAPolicy, replan_interval: int | None = None) -> MultiStepActorWrapper:
    """Execute each predicted chunk step by step, re-planning every ``replan_interval`` steps.

    ``None`` runs the whole chunk before re-planning. The env needs TorchRL's ``InitTracker``
    (``is_init``) so a reset discards the rest of a chunk: see :func:`with_init_tracker`.

    Example:
        >>> env = with_init_tracker(make_env("PickCube", image_size=64))
        >>> actor = make_closed_loop_actor(policy, replan_interval=4)
        >>> env.rollout(20, actor)
    """
    chunk = policy.config.chunk_size
    if replan_interval is not None and not 1 <= replan_interval <= chunk:
        raise ValueError(f"replan_interval={replan_interval} must be in [1, chunk_size={chunk}]")
    return ChunkedActor(
        policy, n_steps=chunk, action_keys=[keys.ACTION_KEY], chunk_keys=[keys.ACTION_CHUNK_KEY], replan_interval=replan_interval
    )


def with_init_tracker(env: EnvBase) -> TransformedEnv:
    """``env`` with an ``InitTracker`` (the ``is_init`` flag chunked actors and collectors use)."""
    return TransformedEnv(env, InitTracker())
