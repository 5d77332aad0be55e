"""The compressor variants: name -> how to build it and how many tokens it makes per image.

Every ablation of the paper (Table 2) is one entry here and one ``configs/compressor/<name>.yaml``;
a new variant is the same: a ``register_variant`` call at the end of this module (so every process
has it: the spawned evaluation workers and ``from_pretrained`` in a new process import this module,
not your script) and its YAML::

    from crl.modules.variants import register_variant
    from crl.modules.compressor import SemanticTaskCompressor, TokenCompressor

    register_variant(
        "stc_unguided_only",
        build=lambda dim, lang_dim, cfg: TokenCompressor(SemanticTaskCompressor(dim, lang_dim, cfg.k, cfg.num_heads, guided=False), None),
        tokens=lambda grid, cfg: cfg.k,
        attention=("stc",),
        description="STC without the instruction, no SRC",
    )

then ``python scripts/bc.py compressor=stc_unguided_only`` with ``configs/compressor/stc_unguided_only.yaml``
naming it (``variant: stc_unguided_only``, ``k``, ``w``, ``num_heads``). A registration made elsewhere
lives only in the process that made it (the tests register one for the duration of a test). ``build`` returns a
module called as ``module(patches (B, N, D), grid, L_pooled (B, lang_dim), need_weights)`` that returns
a :class:`~crl.modules.compressor.CompressorOutput`, or ``None`` for no compression (OpenVLA-OFT's MLP
projector over every patch).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

from torch import nn

from crl.modules.compressor import SemanticTaskCompressor, SpatialRefinementCompressor, TokenCompressor

__all__ = ["CompressorVariant", "CompressorSettings", "VARIANTS", "register_variant", "get_variant"]


class CompressorSettings(Protocol):
    """What a variant's builder reads of ``compressor.*`` (:class:`crl.modules.config.CompressorConfig` has it all):
    declared here so that the registry does not import the config module that validates against it."""

    k: int
    w: int
    num_heads: int
    query_norm: bool
    hint_init: str


@dataclass(frozen=True)
class CompressorVariant:
    """One compressor configuration.

    Attributes:
        build: ``(patch dim, language width, compressor settings) -> module or None``.
        tokens: ``(patch grid (H, W), compressor settings) -> tokens per image``; it checks the
            config against the grid (e.g. that w divides it).
        attention: the attention maps the module returns (``"stc"``, ``"src"``), which the policy's
            ``return_attention`` exposes and ``rollout_eval.py`` draws.
        description: one line for tables and errors.
    """

    build: Callable[[int, int, CompressorSettings], nn.Module | None]
    tokens: Callable[[tuple[int, int], CompressorSettings], int]
    attention: tuple[str, ...] = ()
    description: str = ""
    name: str = field(default="", compare=False)


#: every registered variant, by the name ``compressor.variant`` takes
VARIANTS: dict[str, CompressorVariant] = {}


def register_variant(name: str, *, build, tokens, attention=(), description: str = "") -> CompressorVariant:
    """Register a compressor variant under ``name`` (an existing name is an error: pick another)."""
    if name in VARIANTS:
        raise ValueError(f"compressor variant {name!r} is already registered ({VARIANTS[name].description})")
    unknown = sorted(set(attention) - {"stc", "src"})
    if unknown:
        raise ValueError(f"attention={list(attention)} names {unknown}; expected some of ['stc', 'src']")
    VARIANTS[name] = CompressorVariant(build, tokens, tuple(attention), description, name)
    return VARIANTS[name]


def get_variant(name: str) -> CompressorVariant:
    if name not in VARIANTS:
        raise ValueError(f"unknown compressor variant {name!r}; expected one of {sorted(VARIANTS)}")
    return VARIANTS[name]


def _windows(grid: tuple[int, int], cfg: CompressorSettings) -> int:
    height, width = grid
    if height % cfg.w or width % cfg.w:
        raise ValueError(f"compressor.w={cfg.w}: the window size must divide the patch grid {height}x{width}")
    return (height // cfg.w) * (width // cfg.w)


def _compressor(stc_guided: bool | None, src_guidance: str | None | bool):
    """A builder of STC (``stc_guided``: FiLM by the instruction or not; ``None``: no STC) and SRC
    (``src_guidance``: ``"add"``, ``"film"``, ``None`` unguided; ``False``: no SRC)."""
    def build(dim: int, lang_dim: int, cfg: CompressorSettings) -> nn.Module:
        stc = SemanticTaskCompressor(dim, lang_dim, cfg.k, cfg.num_heads, stc_guided, cfg.query_norm) if stc_guided is not None else None
        src = SpatialRefinementCompressor(dim, lang_dim, cfg.w, cfg.num_heads, src_guidance,
                                          cfg.hint_init if src_guidance == "add" else "random", cfg.query_norm) if src_guidance is not False else None
        return TokenCompressor(stc, src)
    return build


# The paper's configurations (Table 2). stc_only / src_only keep one pathway (32 / 128 tokens for two
# images at paper scale); none is the OpenVLA-OFT MLP projector over every patch.
register_variant("stc_src", build=_compressor(True, "add"), tokens=lambda g, c: c.k + _windows(g, c), attention=("stc", "src"),
                 description="FiLM-guided STC (k queries) + additively guided SRC (w x w windows): the paper's")
register_variant("stc_src_film", build=_compressor(True, "film"), tokens=lambda g, c: c.k + _windows(g, c),
                 attention=("stc", "src"), description="STC + SRC, SRC guided by FiLM instead of addition")
register_variant("no_guidance", build=_compressor(False, None), tokens=lambda g, c: c.k + _windows(g, c),
                 attention=("stc", "src"), description="STC + SRC without the instruction in either")
register_variant("stc_only", build=_compressor(True, False), tokens=lambda g, c: c.k, attention=("stc",),
                 description="FiLM-guided STC alone")
register_variant("src_only", build=_compressor(None, "add"), tokens=_windows, attention=("src",),
                 description="additively guided SRC alone")
register_variant("none", build=lambda dim, lang_dim, cfg: None, tokens=lambda g, c: g[0] * g[1],
                 description="no compression: OpenVLA-OFT's MLP projector over every patch")
