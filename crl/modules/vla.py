"""Compressor-VLA as one ``nn.Module``: vision tower -> compressor -> LLM backbone -> action head.

The data flow (paper Fig. 2 on OpenVLA-OFT)::

    images (per camera) --vision_tower--> X (B, N, Dv) --compressor(X, L_pooled)--> Z (B, T, Dv)
        --multi_modal_projector--> visual tokens (B, T, D)      [encode()]
    LLM input: [BOS, visual tokens of every camera, proprio token, instruction tokens,
                chunk * action_dim placeholder tokens]
    language_model (bidirectional among the placeholders, causal elsewhere, as OFT's parallel
    decoding) --> placeholder hidden states --action_head--> normalised chunk (B, chunk, A)   [decode()]

``L_pooled`` is the masked mean of the LLM's own input embeddings of the instruction, or, with
``text_encoder.pretrained`` set, of a pretrained sentence encoder's projected token features
(``crl.modules.text``), which then also are the instruction tokens of the LLM sequence.
Normalisation statistics (state and action mean/std) are buffers, so they travel with the weights.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from crl.io import staged_directory
from crl.modules.compressor import MLPProjector
from crl.modules.config import PolicyConfig
from crl.modules.heads import L1RegressionActionHead, ProprioProjector
from crl.modules.language import InstructionTokenizer, load_tokenizer, masked_mean
from crl.modules.text import PretrainedTextEncoder, build_text_model, resolve_text_encoder
from crl.modules.vision import ConvPatchStem, HFPatchEncoder, VisionTower

__all__ = ["CompressorVLA"]

CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_DIR = "config.json", "model.safetensors", "tokenizer"
SHARDED_WEIGHTS_DIR = "model.dcp"  # the weights as torch.distributed.checkpoint shards (train.checkpoint_format=sharded)
TEXT_TOKENIZER_DIR = "text_tokenizer"  # a pretrained text encoder's own tokenizer, beside the LLM's


class CompressorVLA(nn.Module):
    """The policy network. Build with ``CompressorVLA(PolicyConfig(...))``.

    Example:
        >>> model = CompressorVLA(PolicyConfig(action_dim=4, proprio_dim=20))
        >>> images = {"base_camera": torch.zeros(2, 3, 64, 64, dtype=torch.uint8)}
        >>> tokens, _ = model.encode(images, ["pick up the cube"] * 2)
        >>> tokens.shape  # 16 STC + (8/2)^2 SRC tokens
        torch.Size([2, 32, 128])
        >>> model.decode(tokens, torch.zeros(2, 20), ["pick up the cube"] * 2).shape
        torch.Size([2, 8, 4])
    """

    def __init__(self, config: PolicyConfig, *, _load_pretrained: bool = True):
        super().__init__()
        self.config = config
        llm_cfg, vis_cfg, comp_cfg = config.llm, config.vision, config.compressor

        self.tokenizer = load_tokenizer(llm_cfg.tokenizer or llm_cfg.pretrained)  # the LLM's: BOS, and instructions by default
        self.language_model = _build_llm(llm_cfg, len(self.tokenizer), _load_pretrained)
        width = self.language_model.config.hidden_size
        llm_cfg.hf_config = self.language_model.config.to_dict()
        self.text_encoder, text_cfg = None, config.text_encoder
        if text_cfg.enabled:
            model = build_text_model(text_cfg.pretrained if _load_pretrained else None, text_cfg.hf_config)
            text_cfg.hf_config = {k: v for k, v in model.config.to_dict().items() if k != "_name_or_path"}  # where, not what
            embedding_std = self.language_model.get_input_embeddings().weight.detach().float().std().item()
            self.text_encoder = PretrainedTextEncoder(model, width, cache=text_cfg.finetune == "frozen", init_std=embedding_std)
            source = text_cfg.tokenizer or (resolve_text_encoder(text_cfg.pretrained) if text_cfg.pretrained else None)
            if source is None:  # never the LLM's byte-level tokenizer for another model's vocabulary
                raise ValueError("text_encoder.hf_config without text_encoder.tokenizer: the encoder's own tokenizer is needed "
                                 "(a saved policy has it in text_tokenizer/)")
            tokenizer = load_tokenizer(source)
            # with the encoder's own special tokens ([CLS] ... [SEP] for BERT), as it was trained
            self.instructions = InstructionTokenizer(tokenizer, llm_cfg.max_instruction_tokens, special_tokens=True)
        else:
            self.instructions = InstructionTokenizer(self.tokenizer, llm_cfg.max_instruction_tokens)

        self.vision_tower = _build_vision(vis_cfg, _load_pretrained)
        dim, grid = self.vision_tower.dim, self.vision_tower.grid
        self.compressor = comp_cfg.spec.build(dim, width, comp_cfg)  # None: every patch through the projector
        self.multi_modal_projector = MLPProjector(dim, width)
        self.tokens_per_image = comp_cfg.tokens_per_image(grid)

        self.proprio_projector = ProprioProjector(width, config.proprio_dim) if config.proprio_dim else None
        self.action_queries = nn.Parameter(torch.randn(config.chunk_size * config.action_dim, width) * 0.02)
        self.action_head = L1RegressionActionHead(width, config.action_dim, config.head_hidden)
        self.register_buffer("state_mean", torch.zeros(config.proprio_dim))
        self.register_buffer("state_std", torch.ones(config.proprio_dim))
        self.register_buffer("action_mean", torch.zeros(config.action_dim))
        self.register_buffer("action_std", torch.ones(config.action_dim))

        self.language_model = _apply_finetune(self.language_model, llm_cfg, config, loaded=bool(llm_cfg.pretrained))
        if self.text_encoder is not None:
            if text_cfg.finetune == "lora" and not any(isinstance(m, nn.Linear) for m in self.text_encoder.model.modules()):
                raise ValueError(f"text_encoder.finetune='lora': {type(self.text_encoder.model).__name__} has no linear layer "
                                 "for LoRA to adapt (a static embedding); use 'frozen' or 'full'")
            self.text_encoder.model = _apply_finetune(self.text_encoder.model, text_cfg, config, loaded=True)
        for backbone in self.vision_tower.backbones:
            if isinstance(backbone, HFPatchEncoder):
                kind = backbone.kind
                backbone.model = _apply_finetune(backbone.model, vis_cfg, config, loaded=kind in vis_cfg.pretrained)
        # resolved: a saved policy rebuilds with the same (LoRA or not) structure and no source weights
        llm_cfg.finetune = _resolve(llm_cfg.finetune, bool(llm_cfg.pretrained))
        vis_cfg.finetune = _resolve(vis_cfg.finetune, bool(vis_cfg.pretrained))

    # -- the two halves ---------------------------------------------------------------------------

    def encoder_modules(self) -> dict[str, nn.Module]:
        """What :meth:`encode` runs: vision tower, compressor, projector and the LLM's input
        embeddings (the instruction's ``L_pooled`` for the compressor). Frozen, these are the
        encoder of a token replay buffer."""
        parts = {"vision_tower": self.vision_tower, "multi_modal_projector": self.multi_modal_projector,
                 "instruction_embeddings": self.text_encoder if self.text_encoder is not None
                 else self.language_model.get_input_embeddings()}
        if self.compressor is not None:
            parts["compressor"] = self.compressor
        return parts

    def decoder_modules(self) -> dict[str, nn.Module | nn.Parameter]:
        """What :meth:`decode` runs: the LLM (its input embeddings are shared with the encoder),
        the proprio projector, the action queries and the action head."""
        parts = {"language_model": self.language_model, "action_queries": self.action_queries, "action_head": self.action_head}
        if self.text_encoder is not None:  # the instruction tokens of the LLM sequence
            parts["text_encoder"] = self.text_encoder
        if self.proprio_projector is not None:
            parts["proprio_projector"] = self.proprio_projector
        return parts

    @property
    def device(self) -> torch.device:
        """Where the weights are: the policy halves move their inputs here (env observations arrive on the CPU)."""
        return self.action_queries.device

    def embed_instruction(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Instruction token embeddings in the LLM width, (B, L) -> (B, L, D): the LLM's input
        embeddings, or the pretrained text encoder's projected features."""
        if self.text_encoder is not None:
            return self.text_encoder(ids, mask)
        return self.language_model.get_input_embeddings()(ids)

    def pooled_instruction(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``L_pooled``: masked mean of :meth:`embed_instruction`, (B, L) -> (B, D)."""
        return masked_mean(self.embed_instruction(ids, mask), mask)

    def encode(self, images: dict[str, torch.Tensor], instructions: Sequence[str], need_weights: bool = False):
        """Camera frames + instructions -> compressed visual tokens in the LLM width.

        Args:
            images: ``{camera: (B, 3, S, S)}`` uint8 (or float in [0, 1]), one per ``config.cameras``.
            instructions: B strings.

        Returns:
            tokens (B, cameras * tokens_per_image, D) and, with ``need_weights``, a dict of
            ``stc_attention`` (B, cameras, k, N) / ``src_attention`` (B, cameras, windows, w*w).
        """
        missing = [c for c in self.config.cameras if c not in images]
        if missing:
            raise KeyError(f"missing camera image(s) {missing}; the policy reads {self.config.cameras}, got {sorted(images)}")
        frames = torch.stack([images[c] for c in self.config.cameras], dim=1)  # (B, C, 3, S, S)
        batch, cams = frames.shape[:2]
        x = self.vision_tower(frames.flatten(0, 1))  # (B*C, N, Dv)
        lang = None
        if self.compressor is not None:
            ids, mask = self.instructions(instructions, device=x.device)
            lang = self.pooled_instruction(ids, mask).repeat_interleave(cams, dim=0)  # (B*C, D)
            out = self.compressor(x, self.vision_tower.grid, lang, need_weights)
            z, weights = out.tokens, {"stc_attention": out.stc_attention, "src_attention": out.src_attention}
        else:
            z, weights = x, {}
        tokens = self.multi_modal_projector(z, self.vision_tower.grid).tokens  # (B*C, T, D)
        weights = {k: v.unflatten(0, (batch, cams)) for k, v in weights.items() if v is not None}
        return tokens.reshape(batch, cams * tokens.shape[1], -1), weights

    def decode(self, visual_tokens: torch.Tensor, state: torch.Tensor | None, instructions: Sequence[str], *,
               return_hidden: bool = False):
        """Visual tokens + proprio + instructions -> the normalised action chunk (B, chunk, A); with
        ``return_hidden``, also the LLM's last hidden states at the action queries (B, chunk*A, D), what a
        residual policy reads (:mod:`crl.finetune`) without another pass."""
        batch, device = visual_tokens.shape[0], visual_tokens.device
        embed = self.language_model.get_input_embeddings()
        ids, text_mask = self.instructions(instructions, device=device)
        bos = torch.full((batch, 1), self.tokenizer.bos_token_id, device=device)
        parts = [embed(bos), visual_tokens]
        if self.proprio_projector is not None:
            if state is None:
                raise KeyError("the policy was built with proprio_dim > 0 and needs the state")
            parts.append(self.proprio_projector(self.normalise_state(state)))
        prefix = torch.cat(parts, dim=1)  # (B, P, D)
        actions = self.action_queries.to(prefix.dtype).expand(batch, -1, -1)  # (B, chunk*A, D)
        text = self.embed_instruction(ids, text_mask).to(prefix.dtype)  # (B, L, D)
        sequence = torch.cat([prefix, text, actions], dim=1)  # (B, P + L + chunk*A, D)
        valid = torch.cat(
            [torch.ones(batch, prefix.shape[1], dtype=torch.bool, device=device), text_mask,
             torch.ones(batch, actions.shape[1], dtype=torch.bool, device=device)], dim=1
        )
        mask = _parallel_decoding_mask(valid, actions.shape[1]).to(sequence.dtype)
        positions = (valid.cumsum(-1) - 1).clamp_min(0)
        hidden = self.language_model(inputs_embeds=sequence, attention_mask=mask, position_ids=positions).last_hidden_state
        queries = hidden[:, -actions.shape[1] :]
        chunk = self.action_head(queries)
        return (chunk, queries) if return_hidden else chunk

    def forward(self, images, state, instructions) -> torch.Tensor:
        tokens, _ = self.encode(images, instructions)
        return self.decode(tokens, state, instructions)

    # -- normalisation ----------------------------------------------------------------------------

    def set_normalization(self, *, state_mean=None, state_std=None, action_mean=None, action_std=None) -> None:
        """Install dataset statistics (stds are floored at 1e-6 so constant entries stay finite)."""
        for name, value in dict(state_mean=state_mean, state_std=state_std, action_mean=action_mean, action_std=action_std).items():
            if value is None:
                continue
            buffer = getattr(self, name)
            value = torch.as_tensor(value, dtype=buffer.dtype).reshape(-1)
            if value.shape != buffer.shape:
                raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {tuple(buffer.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"{name} holds non-finite values ({value.tolist()}): normalisation would make every action NaN")
            buffer.copy_(value.clamp_min(1e-6) if name.endswith("std") else value)

    def fit_instruction_standardisation(self, instructions: Sequence[str]) -> None:
        """With a pretrained text encoder, standardise its features by those of ``instructions`` (a
        dataset's; :class:`crl.modules.text.PretrainedTextEncoder`). Without one, nothing to fit."""
        if self.text_encoder is None:
            return
        if not instructions:
            raise ValueError("fit_instruction_standardisation needs the dataset's instructions; got none")
        ids, mask = self.instructions(list(instructions), device=self.device)
        self.text_encoder.fit_standardisation(ids, mask)

    def normalise_state(self, state: torch.Tensor) -> torch.Tensor:
        if state.shape[-1] != self.config.proprio_dim:
            raise ValueError(f"state has size {state.shape[-1]}; the policy expects proprio_dim={self.config.proprio_dim}")
        return (state - self.state_mean) / self.state_std

    def normalise_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denormalise_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.action_std + self.action_mean

    # -- persistence ------------------------------------------------------------------------------

    def save_pretrained(self, directory: str | os.PathLike, *, state_dict: dict | None = None, weights: bool = True) -> Path:
        """Write ``config.json``, ``model.safetensors`` and ``tokenizer/`` (and a text encoder's
        ``text_tokenizer/``) atomically into ``directory``. ``state_dict``: the weights to write
        instead of this module's own (the full weights gathered from a sharded copy). ``weights=False``:
        all but the weights, which the caller writes as ``model.dcp/`` (sharded, :func:`crl.distributed.save_sharded`)."""
        from safetensors.torch import save_file

        with staged_directory(directory) as staging:
            (staging / CONFIG_FILE).write_text(json.dumps(self.config.to_dict(), indent=2))
            if weights:
                state = {k: v.detach().contiguous() for k, v in (state_dict if state_dict is not None else self.state_dict()).items()}
                save_file(state, str(staging / WEIGHTS_FILE))
            self.tokenizer.save_pretrained(str(staging / TOKENIZER_DIR))
            if self.text_encoder is not None:
                self.instructions.tokenizer.save_pretrained(str(staging / TEXT_TOKENIZER_DIR))
        return Path(directory)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, *, load_weights: bool = True) -> CompressorVLA:
        """Rebuild a policy saved by :meth:`save_pretrained`; outputs are identical. The weights are
        ``model.safetensors`` or, from a sharded checkpoint, ``model.dcp/`` (read in this process alone,
        the shards assembled into full tensors). ``load_weights=False``: the architecture and tokenizers
        only, weights as initialised (a sharded resume reads the shards into the sharded policy itself)."""
        from safetensors.torch import load_file

        directory = Path(directory)
        if not (directory / CONFIG_FILE).is_file():
            raise FileNotFoundError(f"no Compressor-VLA checkpoint at {directory} (expected {CONFIG_FILE} there)")
        try:
            config = PolicyConfig.from_dict(json.loads((directory / CONFIG_FILE).read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError, ValueError) as error:
            raise ValueError(f"{directory / CONFIG_FILE} is not a Compressor-VLA policy config: {error}") from None
        text = config.text_encoder.enabled
        sharded = not (directory / WEIGHTS_FILE).exists() and (directory / SHARDED_WEIGHTS_DIR / ".metadata").is_file()
        for needed in (SHARDED_WEIGHTS_DIR if sharded else WEIGHTS_FILE, TOKENIZER_DIR) + ((TEXT_TOKENIZER_DIR,) if text else ()):
            if not (directory / needed).exists():
                raise FileNotFoundError(f"{directory} is an incomplete policy: {needed} is missing")
        config.llm.tokenizer = str(directory / TOKENIZER_DIR)
        config.llm.pretrained, config.vision.pretrained = None, {}
        if text:  # rebuilt from its saved hf_config; the weights come from model.safetensors
            config.text_encoder.tokenizer, config.text_encoder.pretrained = str(directory / TEXT_TOKENIZER_DIR), None
        model = cls(config, _load_pretrained=False)
        if not load_weights:
            return model
        if sharded:
            return _load_sharded_weights(model, directory / SHARDED_WEIGHTS_DIR)
        try:
            weights = load_file(str(directory / WEIGHTS_FILE))
        except Exception as error:  # safetensors raises its own SafetensorError for a bad header
            raise ValueError(f"{directory / WEIGHTS_FILE} is not a readable safetensors file (truncated or corrupt?): {error}") from None
        try:
            model.load_state_dict(weights)
        except RuntimeError as error:
            raise ValueError(f"{directory / WEIGHTS_FILE} does not hold the weights {CONFIG_FILE} describes: "
                             f"{str(error).splitlines()[0]}") from None
        return model


def _load_sharded_weights(model: CompressorVLA, path: Path) -> CompressorVLA:
    """DCP shards -> ``model``'s own tensors, in this process only (``no_dist``: no process group
    needed, and none joined where one exists). Every entry must be there (DCP's planner is strict)."""
    import warnings

    import torch.distributed.checkpoint as dcp

    weights = model.state_dict()
    try:
        saved = set(dcp.FileSystemReader(str(path)).read_metadata().state_dict_metadata)
    except Exception as error:
        raise ValueError(f"{path} is not a readable DCP checkpoint (truncated or corrupt?): {error}") from None
    if saved != set(weights):  # as strict as load_state_dict: neither missing nor unexpected entries
        missing, unexpected = sorted(set(weights) - saved), sorted(saved - set(weights))
        raise ValueError(f"{path} does not hold the weights {CONFIG_FILE} describes: missing {missing[:3]}, unexpected {unexpected[:3]}"
                         + (" ..." if len(missing) > 3 or len(unexpected) > 3 else ""))
    try:
        with warnings.catch_warnings():  # "assuming the intent is to load in a single process": it is
            warnings.filterwarnings("ignore", message=".*in a single process", category=UserWarning)
            dcp.load(weights, checkpoint_id=str(path), no_dist=True)
    except Exception as error:  # DCP wraps per-rank failures in its own CheckpointException
        raise ValueError(f"{path} does not hold the weights {CONFIG_FILE} describes (or is unreadable): "
                         f"{str(error).strip().splitlines()[-1]}") from None
    model.load_state_dict(weights)
    return model


def _parallel_decoding_mask(valid: torch.Tensor, num_actions: int) -> torch.Tensor:
    """Additive attention mask (B, 1, T, T): causal, padding hidden, the last ``num_actions``
    (placeholder) tokens attending to each other both ways (OFT's parallel decoding)."""
    length = valid.shape[1]
    idx = torch.arange(length, device=valid.device)
    allowed = idx[None, :] <= idx[:, None]  # (T, T) causal: query row, key column
    is_action = idx >= length - num_actions
    allowed = allowed | (is_action[:, None] & is_action[None, :])
    allowed = allowed[None] & valid[:, None, :]  # (B, T, T): never attend to padding
    allowed = allowed | torch.eye(length, dtype=torch.bool, device=valid.device)  # padding rows see themselves
    mask = torch.zeros(allowed.shape, dtype=torch.float32, device=valid.device)
    return mask.masked_fill(~allowed, torch.finfo(torch.float32).min)[:, None]


def _build_llm(cfg, vocab_size: int, load_pretrained: bool):
    from transformers import LlamaConfig, LlamaModel

    if cfg.pretrained and load_pretrained:
        return LlamaModel.from_pretrained(cfg.pretrained)
    if cfg.hf_config:
        config = LlamaConfig(**{k: v for k, v in cfg.hf_config.items() if k not in ("model_type", "transformers_version")})
    else:
        config = LlamaConfig(
            vocab_size=vocab_size,
            hidden_size=cfg.hidden_size,
            intermediate_size=cfg.intermediate_size,
            num_hidden_layers=cfg.num_layers,
            num_attention_heads=cfg.num_heads,
            num_key_value_heads=cfg.num_heads,
            max_position_embeddings=2048,
        )
    return LlamaModel(config)


def _build_vision(cfg, load_pretrained: bool) -> VisionTower:
    backbones = []
    for kind in cfg.backbones:
        if kind == "conv":
            backbones.append(ConvPatchStem(cfg.image_size, cfg.patch_size, cfg.hidden_size))
            continue
        pretrained = cfg.pretrained.get(kind) if load_pretrained else None
        encoder = HFPatchEncoder.build(
            kind, pretrained=pretrained, hf_config=cfg.hf_configs.get(kind),
            image_size=cfg.image_size, patch_size=cfg.patch_size, hidden_size=cfg.hidden_size,
            num_layers=cfg.num_layers, num_heads=cfg.num_heads,
        )
        cfg.hf_configs[kind] = encoder.model.config.to_dict()
        backbones.append(encoder)
    tower = VisionTower(backbones, image_size=_image_size(backbones, cfg))
    # a pretrained backbone fixes the geometry: record it so token counts and env sizes follow
    cfg.image_size, cfg.patch_size = tower.image_size, tower.image_size // tower.grid[0]
    return tower


def _image_size(backbones, cfg) -> int:
    sizes = {b.model.config.image_size for b in backbones if isinstance(b, HFPatchEncoder)}
    if len(sizes) > 1:
        raise ValueError(f"fused vision backbones expect different image sizes {sorted(sizes)}")
    return sizes.pop() if sizes else cfg.image_size


def _resolve(finetune: str, loaded: bool) -> str:
    return ("lora" if loaded else "full") if finetune == "auto" else finetune


def _apply_finetune(model: nn.Module, part_cfg, config: PolicyConfig, *, loaded: bool) -> nn.Module:
    """LoRA (peft) on pretrained weights, full training on random ones, or frozen."""
    mode = _resolve(part_cfg.finetune, loaded)
    if mode == "frozen":
        model.requires_grad_(False)
        return model
    if mode == "full":
        return model
    from peft import LoraConfig, get_peft_model

    lora = LoraConfig(r=config.lora_rank, lora_alpha=config.lora_alpha, lora_dropout=0.0, target_modules="all-linear")
    return get_peft_model(model, lora)

