"""Compressor-VLA's instruction-guided token compressor (paper, Method section).

Three small modules, each usable alone:

- :class:`SemanticTaskCompressor` (STC): k learnable queries, FiLM-modulated by the instruction,
  cross-attend to all visual tokens -> a holistic summary ``Z_G`` (k x D).
- :class:`SpatialRefinementCompressor` (SRC): one query per non-overlapping w x w window, from
  downsampling the window plus an instruction embedding, attends to that window only ->
  ``Z_L`` ((H/w)(W/w) x D).
- :class:`TokenCompressor` composes them: ``Z = concat(Z_G, Z_L)``.

and :class:`MLPProjector`, the uncompressed OpenVLA-OFT baseline (every patch, one MLP).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

__all__ = [
    "FiLM",
    "SemanticTaskCompressor",
    "SpatialRefinementCompressor",
    "TokenCompressor",
    "MLPProjector",
    "CompressorOutput",
]


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


def _language_mlp(lang_dim: int, dim: int) -> nn.Sequential:
    """MLP_STC / MLP_SRC. A LayerNorm comes first: LLM input embeddings have a small,
    model-dependent scale (LLaMA's are ~0.02), which would otherwise make the guidance vanish."""
    return nn.Sequential(nn.LayerNorm(lang_dim), *_mlp(lang_dim, dim, dim))


class FiLM(nn.Module):
    """Feature-wise linear modulation of ``n`` vectors by a conditioning vector.

    ``gamma, beta = MLP_FiLM(e)``, each ``(n, dim)``; ``x -> x * (1 + gamma) + beta``. The
    ``1 +`` (as OpenVLA-OFT writes FiLM) and the zero-initialised last layer make it the identity
    at initialisation, so guidance is learnt as a deviation from the unguided module.

    Shapes: ``x`` (B, n, dim), ``cond`` (B, cond_dim) -> (B, n, dim).
    """

    def __init__(self, cond_dim: int, dim: int, num_vectors: int, hidden: int | None = None):
        super().__init__()
        self.dim, self.num_vectors = dim, num_vectors
        self.mlp = _mlp(cond_dim, hidden or cond_dim, 2 * num_vectors * dim)
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.mlp(cond).view(-1, 2, self.num_vectors, self.dim).unbind(1)  # (B, n, dim) each
        return x * (1 + gamma) + beta


class SemanticTaskCompressor(nn.Module):
    """STC: instruction-conditioned learnable queries cross-attend to all visual tokens.

    Paper, eqs. (1)-(4)::

        E_L = MLP_STC(L_pooled)
        gamma, beta = MLP_FiLM(E_L)
        Q_con = gamma * Q + beta              (here Q * (1 + gamma) + beta, see FiLM)
        Z_G = Attention(Q=Q_con, K=X, V=X)

    Args:
        dim: visual token width D.
        lang_dim: width of the pooled instruction embedding.
        num_queries: k.
        num_heads: attention heads (must divide ``dim``).
        guided: FiLM the queries with the instruction; ``False`` is the paper's "No Guidance".
        query_norm: LayerNorm the (modulated) queries as the keys are (Perceiver's and Q-Former's
            latents are); without it their small initial scale leaves the attention uniform at
            initialisation (entropy at its maximum), so it starts blind to which token holds what.

    Shapes: ``x`` (B, N, D), ``lang`` (B, lang_dim) -> ``Z_G`` (B, k, D), attention (B, k, N).
    """

    def __init__(self, dim: int, lang_dim: int, num_queries: int = 16, num_heads: int = 8, guided: bool = True,
                 query_norm: bool = False):
        super().__init__()
        if num_queries < 1:
            raise ValueError(f"num_queries k={num_queries} must be >= 1")
        _check_heads(dim, num_heads)
        self.num_queries, self.guided = num_queries, guided
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * dim**-0.5)  # Q
        if guided:
            self.lang_mlp = _language_mlp(lang_dim, dim)  # MLP_STC
            self.film = FiLM(dim, dim, num_queries)  # MLP_FiLM
        self.norm_q = nn.LayerNorm(dim) if query_norm else nn.Identity()
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)

    def forward(self, x: torch.Tensor, lang: torch.Tensor | None, need_weights: bool = False):
        queries = self.queries.expand(x.shape[0], -1, -1)  # (B, k, D)
        if self.guided:
            if lang is None:
                raise ValueError("a guided SemanticTaskCompressor needs the pooled instruction embedding")
            queries = self.film(queries, self.lang_mlp(lang))  # Q_con
        kv = self.norm_kv(x)
        z, weights = self.attn(self.norm_q(queries), kv, kv, need_weights=need_weights)  # (B, k, D), (B, k, N)
        return z, weights


class SpatialRefinementCompressor(nn.Module):
    """SRC: one instruction-hinted query per w x w window attends to that window's tokens.

    Paper, eqs. (5)-(7)::

        q_raw = Downsample(X_w)              (mean over the window's w*w tokens)
        q_w = q_raw + MLP_SRC(L_pooled)      (guidance="add", the paper's choice)
        z_w = Attention(Q=q_w, K=X_w, V=X_w)

    ``guidance="film"`` modulates ``q_raw`` with FiLM instead (the paper's "STC+SRC-FiLM"),
    ``guidance=None`` leaves it alone ("No Guidance").

    Args:
        dim: visual token width D.
        lang_dim: width of the pooled instruction embedding.
        window: w; must divide the patch grid.
        num_heads: attention heads (must divide ``dim``).
        guidance: ``"add"``, ``"film"`` or ``None``.
        hint_init: ``"random"`` (the layers' default initialisation) or ``"zero"``: MLP_SRC's last layer
            zero-initialised, so the hint starts at 0 and the windows' queries at the unguided
            ``q_raw`` (as FiLM starts as the identity); ``"add"`` guidance only.
        query_norm: LayerNorm each window's guided query as its keys are (see
            :class:`SemanticTaskCompressor`).

    Shapes: ``x`` (B, H*W, D) on an H x W grid -> ``Z_L`` (B, (H/w)*(W/w), D) in row-major window
    order, attention (B, (H/w)*(W/w), w*w).
    """

    GUIDANCE = ("add", "film", None)
    HINT_INIT = ("random", "zero")

    def __init__(self, dim: int, lang_dim: int, window: int = 2, num_heads: int = 8, guidance: str | None = "add",
                 hint_init: str = "random", query_norm: bool = False):
        super().__init__()
        if guidance not in self.GUIDANCE:
            raise ValueError(f"SRC guidance={guidance!r}; expected one of {self.GUIDANCE}")
        if hint_init not in self.HINT_INIT:
            raise ValueError(f"SRC hint_init={hint_init!r}; expected one of {self.HINT_INIT}")
        if hint_init == "zero" and guidance != "add":
            raise ValueError(f"SRC hint_init='zero' starts the additive hint at 0; with guidance={guidance!r} there is none "
                             "(FiLM already starts as the identity)")
        if window < 1:
            raise ValueError(f"window size w={window} must be >= 1")
        _check_heads(dim, num_heads)
        self.window, self.guidance = window, guidance
        if guidance is not None:
            self.lang_mlp = _language_mlp(lang_dim, dim)  # MLP_SRC
            if hint_init == "zero":
                nn.init.zeros_(self.lang_mlp[-1].weight)
                nn.init.zeros_(self.lang_mlp[-1].bias)
        if guidance == "film":
            self.film = FiLM(dim, dim, 1)
        self.norm_q = nn.LayerNorm(dim) if query_norm else nn.Identity()
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)

    def forward(self, x: torch.Tensor, grid: tuple[int, int], lang: torch.Tensor | None, need_weights: bool = False):
        height, width = grid
        w = self.window
        if height % w or width % w:
            raise ValueError(f"window size w={w} must divide the patch grid {height}x{width}")
        batch, _, dim = x.shape
        gh, gw = height // w, width // w
        # (B, H*W, D) -> (B, gh, w, gw, w, D) -> (B*gh*gw, w*w, D): one row of tokens per window
        windows = x.view(batch, gh, w, gw, w, dim).permute(0, 1, 3, 2, 4, 5).reshape(batch * gh * gw, w * w, dim)
        q = windows.mean(dim=1, keepdim=True)  # q_raw: (B*gh*gw, 1, D)
        if self.guidance is not None:
            if lang is None:
                raise ValueError("a guided SpatialRefinementCompressor needs the pooled instruction embedding")
            hint = self.lang_mlp(lang).repeat_interleave(gh * gw, dim=0)  # E'_L per window: (B*gh*gw, D)
            q = q + hint[:, None] if self.guidance == "add" else self.film(q, hint)
        kv = self.norm_kv(windows)
        z, weights = self.attn(self.norm_q(q), kv, kv, need_weights=need_weights)  # (B*gh*gw, 1, D), (B*gh*gw, 1, w*w)
        z = z.view(batch, gh * gw, dim)
        if weights is not None:
            weights = weights.view(batch, gh * gw, w * w)
        return z, weights


class CompressorOutput(NamedTuple):
    tokens: torch.Tensor  # (B, T, D): T = k + (H/w)(W/w), or fewer for the single-path variants
    stc_attention: torch.Tensor | None  # (B, k, N)
    src_attention: torch.Tensor | None  # (B, (H/w)(W/w), w*w)


class TokenCompressor(nn.Module):
    """Compose STC and SRC: ``Z = concat(Z_G, Z_L)`` (either may be absent for the ablations).

    Shapes: ``x`` (B, N, D) on ``grid``, ``lang`` (B, lang_dim) -> :class:`CompressorOutput`.
    """

    def __init__(self, stc: SemanticTaskCompressor | None, src: SpatialRefinementCompressor | None):
        super().__init__()
        if stc is None and src is None:
            raise ValueError("a TokenCompressor needs at least one of STC and SRC")
        self.stc, self.src = stc, src

    def num_tokens(self, grid: tuple[int, int]) -> int:
        """Tokens per image: ``k + (H/w)(W/w)`` for STC+SRC."""
        n = self.stc.num_queries if self.stc is not None else 0
        if self.src is not None:
            n += (grid[0] // self.src.window) * (grid[1] // self.src.window)
        return n

    def forward(self, x: torch.Tensor, grid: tuple[int, int], lang: torch.Tensor | None, need_weights: bool = False):
        parts, stc_w, src_w = [], None, None
        if self.stc is not None:
            z_g, stc_w = self.stc(x, lang, need_weights)
            parts.append(z_g)
        if self.src is not None:
            z_l, src_w = self.src(x, grid, lang, need_weights)
            parts.append(z_l)
        return CompressorOutput(torch.cat(parts, dim=1), stc_w, src_w)


class MLPProjector(nn.Module):
    """The OpenVLA-OFT baseline: every patch token through a 2-layer MLP, nothing compressed.

    Shapes: ``x`` (B, N, D) -> (B, N, out_dim).
    """

    def __init__(self, dim: int, out_dim: int):
        super().__init__()
        self.mlp = _mlp(dim, out_dim, out_dim)

    def num_tokens(self, grid: tuple[int, int]) -> int:
        return grid[0] * grid[1]

    def forward(self, x: torch.Tensor, grid: tuple[int, int], lang: torch.Tensor | None = None, need_weights: bool = False):
        return CompressorOutput(self.mlp(x), None, None)


def _check_heads(dim: int, num_heads: int) -> None:
    if num_heads < 1 or dim % num_heads:
        raise ValueError(f"num_heads={num_heads} must divide the token width {dim}")
