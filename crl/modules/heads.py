"""OpenVLA-OFT's small heads: the proprio projector and the L1-regression action head."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ProprioProjector", "L1RegressionActionHead"]


class ProprioProjector(nn.Module):
    """Robot state -> one LLM token (OFT: Linear, GELU, Linear).

    Shapes: (B, proprio_dim) -> (B, 1, llm_dim).
    """

    def __init__(self, llm_dim: int, proprio_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(proprio_dim, llm_dim), nn.GELU(), nn.Linear(llm_dim, llm_dim))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state).unsqueeze(1)


class _ResidualBlock(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class L1RegressionActionHead(nn.Module):
    """Hidden states of the action placeholder tokens -> a continuous action chunk.

    As OpenVLA-OFT: one placeholder token per action dimension per chunk step; the ``action_dim``
    hidden states of a step are concatenated and mapped by an MLP with residual blocks to that
    step's action. Trained with L1 regression.

    Shapes: (B, chunk * action_dim, llm_dim) -> (B, chunk, action_dim).
    """

    def __init__(self, llm_dim: int, action_dim: int, hidden: int | None = None, num_blocks: int = 2):
        super().__init__()
        hidden = hidden or llm_dim
        self.action_dim = action_dim
        self.net = nn.Sequential(
            nn.LayerNorm(llm_dim * action_dim),
            nn.Linear(llm_dim * action_dim, hidden),
            nn.ReLU(),
            *[_ResidualBlock(hidden) for _ in range(num_blocks)],
            nn.LayerNorm(hidden),
            nn.Linear(hidden, action_dim),
        )

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        batch, tokens, dim = hidden_states.shape
        steps = hidden_states.reshape(batch, tokens // self.action_dim, self.action_dim * dim)  # (B, chunk, A*D)
        return self.net(steps)
