"""Count a policy's forward pass with ``torch.utils.flop_counter`` on the meta device.

The meta device holds shapes, not data, so a 7B-parameter model builds in a fraction of a second
and costs no memory. Figures are MACs (multiply-accumulates, FLOPs / 2): the convention of the
``thop`` library that the paper uses for its "FLOPs".
"""

from __future__ import annotations

import copy

import torch
from torch.utils.flop_counter import FlopCounterMode

from crl.modules.config import PolicyConfig
from crl.modules.text import resolve_text_encoder
from crl.modules.vla import CompressorVLA

__all__ = ["count_macs"]

PARTS = {"vision": "vision_tower", "compressor": "compressor", "projector": "multi_modal_projector", "llm": "language_model"}


def count_macs(config: PolicyConfig, text_tokens: int = 20) -> dict[str, float]:
    """MACs of one chunk prediction (one forward pass, batch 1), in total and per part.

    LoRA adapters are left out (``finetune="frozen"``): at inference they merge into the weights.

    Example:
        >>> macs = count_macs(PolicyConfig(action_dim=4))
        >>> sorted(macs)[:3]
        ['compressor', 'head', 'llm']
    """
    config = copy.deepcopy(config)
    config.llm.finetune = config.vision.finetune = "frozen"
    text_macs = _text_encoder_macs(config, text_tokens) if config.text_encoder.enabled else (0.0, 0.0)
    config.text_encoder = type(config.text_encoder)()  # the LLM's embeddings in its place: the same token count
    with torch.device("meta"):
        model = CompressorVLA(config)
        size = config.vision.image_size
        images = {c: torch.empty(1, 3, size, size) for c in config.cameras}
        state = torch.empty(1, config.proprio_dim) if config.proprio_dim else None
        instruction = ["x" * text_tokens]  # the byte tokenizer: one token per character
        with FlopCounterMode(display=False) as counter:
            model(images, state, instruction)
    by_module = counter.get_flop_counts()
    total = counter.get_total_flops()
    macs = {part: sum(by_module.get(f"CompressorVLA.{name}", {}).values()) / 2 for part, name in PARTS.items()}
    macs["total"] = total / 2
    macs["head"] = macs["total"] - sum(macs[p] for p in PARTS)  # action head, proprio projector
    # the encoder is not in total: frozen, it runs once per distinct instruction (finetune=full|lora: twice per
    # training step, for L_pooled and for the LLM's instruction tokens); its projector runs on every pass, twice
    macs["text_encoder_per_instruction"], macs["text_projector"] = text_macs[0], 2 * text_macs[1]
    macs["total"] += macs["text_projector"]
    macs["llm_tokens"] = 1 + model.tokens_per_image * len(config.cameras) + (config.proprio_dim > 0) + text_tokens + config.chunk_size * config.action_dim
    return macs


def _text_encoder_macs(config: PolicyConfig, text_tokens: int) -> tuple[float, float]:
    """MACs of one pass of a pretrained text encoder over ``text_tokens`` tokens, on random weights
    of its architecture (on the CPU: its attention-mask code reads values, which meta tensors lack),
    and of one pass of its projector to the LLM width."""
    from transformers import AutoConfig

    from crl.modules.text import build_text_model

    text = config.text_encoder
    hf_config = text.hf_config or AutoConfig.from_pretrained(resolve_text_encoder(text.pretrained)).to_dict()
    model = build_text_model(None, hf_config).eval()
    ids = torch.ones(1, text_tokens, dtype=torch.long)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(input_ids=ids, attention_mask=torch.ones_like(ids))
    width = config.llm.hf_config.get("hidden_size", config.llm.hidden_size)
    return counter.get_total_flops() / 2, float(text_tokens * model.config.hidden_size * width)
