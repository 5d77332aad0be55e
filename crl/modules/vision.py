"""The vision tower: camera frames -> a grid of patch tokens ``X`` (N = H x W tokens per image).

OpenVLA-OFT fuses two pretrained ViTs, DINOv2 and SigLIP, by concatenating their patch features
(256 tokens per 224 px image). :class:`VisionTower` does the same for any list of backbones:

- :class:`ConvPatchStem`: a light convolutional patch stem with random weights, the CPU default.
  A from-scratch ViT needs far more data and steps than a CPU budget gives before it sees object
  positions; a few strided convolutions learn them quickly (same output contract: a patch grid).
- :class:`HFPatchEncoder`: a transformers ``Dinov2Model`` or ``SiglipVisionModel``, from config
  (tiny, random) or ``from_pretrained`` (hub name or local path). Class and register tokens are
  dropped so every backbone yields exactly the patch grid.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["ConvPatchStem", "HFPatchEncoder", "VisionTower"]

# per-backbone pixel normalisation of the pretrained models (DINOv2: ImageNet; SigLIP: [-1, 1])
_NORMALISATION = {
    "conv": ((0.5, 0.5, 0.5), (0.25, 0.25, 0.25)),
    "dinov2": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    "siglip": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}


class _Normalise(nn.Module):
    def __init__(self, kind: str):
        super().__init__()
        mean, std = _NORMALISATION[kind]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return (images - self.mean) / self.std


class ConvPatchStem(nn.Module):
    """Strided 3x3 convolutions down to one token per ``patch_size`` x ``patch_size`` patch.

    Shapes: images (B, 3, S, S) float in [0, 1] -> (B, (S/p)^2, dim), row-major grid.
    """

    def __init__(self, image_size: int, patch_size: int, dim: int):
        super().__init__()
        steps = int(math.log2(patch_size))
        if 2**steps != patch_size:
            raise ValueError(f"the conv stem needs a power-of-two vision.patch_size, got {patch_size}")
        self.grid = (image_size // patch_size,) * 2
        self.dim = dim
        self.normalise = _Normalise("conv")
        layers, channels = [], 3
        for i in range(steps):
            out = dim if i == steps - 1 else max(16, dim // 2 ** (steps - 1 - i))
            layers += [nn.Conv2d(channels, out, 3, stride=2, padding=1), nn.GroupNorm(1, out), nn.GELU()]
            channels = out
        layers.append(nn.Conv2d(channels, dim, 1))
        self.convs = nn.Sequential(*layers)
        self.position = nn.Parameter(torch.zeros(1, self.grid[0] * self.grid[1], dim))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.convs(self.normalise(images))  # (B, dim, S/p, S/p)
        return x.flatten(2).transpose(1, 2) + self.position  # (B, N, dim)


class HFPatchEncoder(nn.Module):
    """A transformers vision backbone's last-layer patch tokens.

    Args:
        kind: ``"dinov2"`` or ``"siglip"``.
        model: the transformers model (``Dinov2Model`` / ``SiglipVisionModel``).

    Shapes: images (B, 3, S, S) float in [0, 1] -> (B, (S/p)^2, hidden_size).
    """

    def __init__(self, kind: str, model: nn.Module):
        super().__init__()
        config = model.config
        self.kind, self.model = kind, model
        self.grid = (config.image_size // config.patch_size,) * 2
        self.dim = config.hidden_size
        self.normalise = _Normalise(kind)
        if kind == "dinov2":  # only used for masked-image pre-training
            model.embeddings.mask_token.requires_grad_(False)

    @classmethod
    def build(cls, kind: str, *, pretrained: str | None = None, hf_config: dict | None = None, **sizes) -> HFPatchEncoder:
        """From ``pretrained`` weights, else from a saved ``hf_config``, else tiny from ``sizes``."""
        from transformers import Dinov2Config, Dinov2Model, SiglipVisionConfig, SiglipVisionModel

        model_cls, config_cls = {"dinov2": (Dinov2Model, Dinov2Config), "siglip": (SiglipVisionModel, SiglipVisionConfig)}[kind]
        # SigLIP's attention-pooling head is unused (OFT takes the patch tokens): leave it out
        extra = {"vision_use_head": False} if kind == "siglip" else {}
        if pretrained is not None:
            return cls(kind, model_cls.from_pretrained(pretrained, **extra))
        if hf_config:
            config = config_cls(**{k: v for k, v in hf_config.items() if k not in ("model_type", "transformers_version")})
        else:
            config = config_cls(
                image_size=sizes["image_size"],
                patch_size=sizes["patch_size"],
                hidden_size=sizes["hidden_size"],
                num_hidden_layers=sizes["num_layers"],
                num_attention_heads=sizes["num_heads"],
                intermediate_size=4 * sizes["hidden_size"],
                **extra,
            )
        return cls(kind, model_cls(config))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        tokens = self.model(pixel_values=self.normalise(images)).last_hidden_state  # (B, prefix + N, D)
        n = self.grid[0] * self.grid[1]
        return tokens[:, tokens.shape[1] - n :]  # drop DINOv2's CLS (and register) tokens


class VisionTower(nn.Module):
    """Backbones run side by side on the same frames; patch features concatenated (OFT fusion).

    Shapes: images (B, 3, S, S) uint8 or float in [0, 1] -> X (B, N, sum of backbone dims).
    """

    def __init__(self, backbones: list[nn.Module], image_size: int):
        super().__init__()
        grids = {tuple(b.grid) for b in backbones}
        if len(grids) != 1:
            raise ValueError(f"fused vision backbones must share one patch grid, got {sorted(grids)}")
        self.backbones = nn.ModuleList(backbones)
        self.grid: tuple[int, int] = grids.pop()
        self.dim = sum(b.dim for b in backbones)
        self.image_size = image_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-3:] != (3, self.image_size, self.image_size):
            raise ValueError(
                f"image of shape {tuple(images.shape[-3:])}; the vision tower expects (3, {self.image_size}, "
                f"{self.image_size}): render the env at vision.image_size={self.image_size}"
            )
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        return torch.cat([b(images) for b in self.backbones], dim=-1)
