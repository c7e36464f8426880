"""A plain Diffusion-Policy-style ConditionalUnet1D: the yardstick that training-speed figures divide by.

Written from REFERENCE.md's description of Diffusion Policy's (Chi et al., 2023) denoiser, with no
speed tricks: every block runs nn.Conv1d -> GroupNorm -> Mish units and owns its own Mish + Linear FiLM
encoder over [step embedding | global condition]; the optimiser is torch's default AdamW. Its parameter
counts equal the reference class's (8,089,802 at down dims [64,128,256], 77,675,402 at
[256,512,1024], input 10, global cond 1024), so a step of it costs what a step of that class costs.
cmaskill's own U-Net (cmaskill.models.unet) computes the same function with fewer, fused operations.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step: (B,) -> (B, dim), then Linear(4 dim) -> Mish -> Linear."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=steps.device) / (half - 1))
        angles = steps.float()[:, None] * freqs[None, :]
        return self.mlp(torch.cat((angles.sin(), angles.cos()), dim=-1))


class ConvGroupNormMish(nn.Module):
    """nn.Conv1d (same padding) -> GroupNorm -> Mish: (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(groups, c_out)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


class ReferenceResidualBlock(nn.Module):
    """Two conv units, FiLM (scale, bias) from Mish + Linear of the condition after the first, residual."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.first = ConvGroupNormMish(c_in, c_out, kernel, groups)
        self.second = ConvGroupNormMish(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.first(x)
        film = self.film(cond)  # (B, 2 C_out)
        scale = film[:, : self.c_out, None]
        bias = film[:, self.c_out :, None]
        h = self.second(scale * h + bias)
        return h + self.residual(x)


class ReferenceUnet1D(nn.Module):
    """forward(sample (B, T, input_dim), steps (B,), global_cond (B, G)) -> (B, T, input_dim)."""

    def __init__(
        self,
        input_dim: int = 10,
        global_cond_dim: int = 1024,
        step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        dims = [input_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        cond_dim = step_embed_dim + global_cond_dim

        def block(c_in: int, c_out: int) -> ReferenceResidualBlock:
            return ReferenceResidualBlock(c_in, c_out, cond_dim, kernel_size, n_groups)

        self.step_embedding = StepEmbedding(step_embed_dim)
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(pairs):
            down = nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if i < len(pairs) - 1 else nn.Identity()
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), down]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):
            up = nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([block(2 * c_out, c_in), block(c_in, c_in), up]))
        self.final = nn.Sequential(
            ConvGroupNormMish(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )

    def forward(self, sample: torch.Tensor, steps: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        cond = torch.cat((self.step_embedding(steps), global_cond), dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for first, second, down in self.down:
            x = second(first(x, cond), cond)
            skips.append(x)
            x = down(x)
        for mid in self.mid:
            x = mid(x, cond)
        for first, second, up in self.up:
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(second(first(x, cond), cond))
        return self.final(x).transpose(1, 2)


def reference_train_step(
    down_dims: Sequence[int] = (64, 128, 256), batch: int = 32, horizon: int = 16, seed: int = 0
) -> tuple[ReferenceUnet1D, Callable[[], float]]:
    """The reference's training step (MSE to the noise, default AdamW lr 1e-4) on fixed random tensors,
    as a callable returning the loss; batch 32, horizon 16, global cond 1024 by default."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = ReferenceUnet1D(down_dims=down_dims)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    x = torch.randn(batch, horizon, 10, generator=gen)
    cond = torch.randn(batch, 1024, generator=gen)
    noise = torch.randn(batch, horizon, 10, generator=gen)
    steps = torch.randint(0, 100, (batch,), generator=gen)

    def step() -> float:
        loss = nn.functional.mse_loss(net(x, steps, cond), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return float(loss.detach())

    return net, step
