"""Cross-Modality Attention (CMA): a small transformer over one token per modality per observation step.

The self-attention is written out so that it *returns* its weights softmax(Q K^T / sqrt(d_k)) with its
output; the last layer's head-averaged weights are what the attention analysis reads (no hooks).
Token order is step-major: for each observation step, the policy's modalities in names.MODALITIES order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class SelfAttention(nn.Module):
    """Multi-head self-attention that returns its weights.

    forward(x (B, L, D)) -> (out (B, L, D), weights (B, H, L, L)); weights rows (queries) sum to 1
    and are taken before dropout.
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"token dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.d_k = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, d = x.shape
        q, k, v = (
            self.qkv(x).view(b, n, 3, self.heads, self.d_k).permute(2, 0, 3, 1, 4)
        )  # each (B, H, L, d_k)
        weights = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(self.d_k), dim=-1)
        mixed = self.drop(weights) @ v  # (B, H, L, d_k)
        return self.out(mixed.transpose(1, 2).reshape(b, n, d)), weights


class CMALayer(nn.Module):
    """Pre-norm transformer layer: x + Attn(LN x), then x + MLP(LN x). Returns (x, weights (B, H, L, L))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_ratio * dim, dim)
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        attended, weights = self.attn(self.norm1(x))
        x = x + self.drop(attended)
        x = x + self.drop(self.mlp(self.norm2(x)))
        return x, weights


class CrossModalityAttention(nn.Module):
    """Tokens from per-modality encodings -> transformer -> output tokens and attention weights.

    forward(tokens (B, To, N, D)) with N = len(modalities) in canonical order ->
      (out (B, To*N, D), weights: list per layer of (B, H, To*N, To*N)).
    Learned modality and observation-step embeddings are added before the first layer.
    """

    def __init__(
        self,
        modalities: Sequence[str],
        obs_steps: int,
        dim: int = 128,
        layers: int = 2,
        heads: int = 8,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.modalities = tuple(modalities)
        self.obs_steps = obs_steps
        self.modality_embed = nn.Parameter(torch.zeros(len(self.modalities), dim))
        self.step_embed = nn.Parameter(torch.zeros(obs_steps, dim))
        nn.init.normal_(self.modality_embed, std=0.02)
        nn.init.normal_(self.step_embed, std=0.02)
        self.layers = nn.ModuleList([CMALayer(dim, heads, dropout=dropout) for _ in range(layers)])
        self.norm = nn.LayerNorm(dim)

    @property
    def token_modalities(self) -> list[str]:
        """Modality of each token, step-major (length To*N)."""
        return [m for _ in range(self.obs_steps) for m in self.modalities]

    @property
    def token_steps(self) -> list[int]:
        """Observation step index (0 = oldest) of each token (length To*N)."""
        return [s for s in range(self.obs_steps) for _ in self.modalities]

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        b, t, n, d = tokens.shape
        x = tokens + self.modality_embed[None, None] + self.step_embed[None, :, None]
        x = x.reshape(b, t * n, d)  # step-major order
        all_weights = []
        for layer in self.layers:
            x, weights = layer(x)
            all_weights.append(weights)
        return self.norm(x), all_weights
