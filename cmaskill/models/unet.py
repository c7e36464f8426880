"""The 1-D conditional U-Net denoiser of Diffusion Policy (Chi et al., 2023), written from its description.

Structure (REFERENCE.md): residual blocks of two (Conv1d, GroupNorm, Mish) units with FiLM conditioning
(per-channel scale and bias predicted from [diffusion-step embedding | global condition]) applied after
the first unit; two blocks per resolution level, stride-2 down-sampling after every level but the last,
two middle blocks, transposed-conv up-sampling with skip concatenation, then a conv block and a 1x1 conv.
The parameter count equals the reference class exactly at the configurations in REFERENCE.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cmaskill.models import tracing

# One step's FiLM terms for every block, (scale or None, bias) each (B, C, 1): ConditionalUnet1D.film_plan
FilmStep = list[tuple[torch.Tensor | None, torch.Tensor]]


class SinusoidalStepEmbedding(nn.Module):
    """Sinusoidal embedding of the (integer) diffusion step: (B,) -> (B, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        # geometric frequencies from 1 down to 1/10000, as in the Transformer positional encoding
        freqs = torch.exp(torch.arange(half, device=steps.device) * (-math.log(10000.0) / (half - 1)))
        angles = steps.float()[:, None] * freqs[None, :]
        return torch.cat((angles.sin(), angles.cos()), dim=-1)


def _gemm_applies(x: torch.Tensor, min_channels: int) -> bool:
    """Whether a conv over ``x`` (B, C, T) takes the unfold + GEMM path (rules measured on 2 CPU cores,
    torch 2.13, oneDNN; benchmarks/bench_train.py prints the resulting speeds)."""
    b, c, t = x.shape
    if x.device.type != "cpu":
        return False
    if torch.is_grad_enabled():
        return t <= SameConv1d.GEMM_MAX_TRAIN_STEPS and c >= min_channels
    return b * t <= SameConv1d.GEMM_MAX_COLUMNS


class SameConv1d(nn.Conv1d):
    """Conv1d with same padding; where torch's CPU conv is slow, one unfold + GEMM instead.

    Measured on a 2-core AMD EPYC (torch 2.13, oneDNN, 1 thread): without grad, at batch 1 and 8 (the
    sampler's batches) over 4-16 time steps the GEMM was as fast as the conv or up to 2.6x faster, at
    every U-Net shape. In training (forward + backward, batch 32) it was 2.2x faster at 256 -> 256
    channels over 4 steps on 2 threads (on 1 thread: as fast) and no faster at 8-16 steps, so training
    uses it only over <= 4 steps. The GEMM is F.linear (at 4-8 rows twice as fast as addmm with a
    transposed weight). Parameters and results are those of nn.Conv1d (up to float rounding);
    autograd differentiates either path.
    """

    GEMM_MAX_COLUMNS = 128  # no grad: batch * time at or below which the GEMM path is used
    GEMM_MAX_TRAIN_STEPS = 4  # with grad: time steps at or below which it is used
    GEMM_MIN_CHANNELS = 128  # with grad: input channels from which it is used

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int = 1) -> None:
        padding = kernel // 2 if stride == 1 else (kernel - 1) // 2
        super().__init__(c_in, c_out, kernel, stride=stride, padding=padding)

    def uses_gemm(self, x: torch.Tensor) -> bool:
        return _gemm_applies(x, self.GEMM_MIN_CHANNELS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.uses_gemm(x):
            return super().forward(x)
        b, c, _ = x.shape
        k, s, p = self.kernel_size[0], self.stride[0], self.padding[0]
        cols = F.pad(x, (p, p)).unfold(2, k, s)  # (B, C, T_out, k)
        t_out = cols.shape[2]
        cols = cols.permute(0, 2, 1, 3).reshape(b * t_out, c * k)
        out = F.linear(cols, self.weight.reshape(self.out_channels, -1), self.bias)
        return out.view(b, t_out, self.out_channels).transpose(1, 2)


class PointwiseConv1d(nn.Conv1d):
    """1x1 Conv1d (the residual projections); without grad and from 128 input channels, one F.linear
    over the time steps (at batch 8, 512 -> 128 channels over 4 steps, 1 thread: 4x faster than the conv)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or x.shape[1] < SameConv1d.GEMM_MIN_CHANNELS or not _gemm_applies(x, 0):
            return super().forward(x)
        return F.linear(x.transpose(1, 2), self.weight[:, :, 0], self.bias).transpose(1, 2)


class ConvUnit(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish: (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(
            SameConv1d(c_in, c_out, kernel),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        norm = self[1]
        # the functional ops directly: the same computation without two module calls per unit
        return F.mish(F.group_norm(self[0](x), norm.num_groups, norm.weight, norm.bias, norm.eps))


class FiLMResidualBlock(nn.Module):
    """Two conv units with FiLM from the condition after the first, plus a (1x1 if needed) residual path.

    forward(x (B, C_in, T), cond_act (B, cond_dim)) -> (B, C_out, T), where cond_act = Mish(condition),
    which the U-Net computes once for all its blocks; each block applies only its Linear.
    """

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, film_scale: bool
    ) -> None:
        super().__init__()
        self.units = nn.ModuleList(
            [ConvUnit(c_in, c_out, kernel, groups), ConvUnit(c_out, c_out, kernel, groups)]
        )
        self.c_out = c_out
        self.film_scale = film_scale
        # Mish then Linear (the condition is a raw concatenation of embeddings). The U-Net applies the
        # Mish once for all blocks; the Sequential stays so parameter names (cond_proj.1.*) are kept.
        self.cond_proj = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out if film_scale else c_out))
        self.skip = PointwiseConv1d(c_in, c_out) if c_in != c_out else nn.Identity()

    def global_film(self, global_act: torch.Tensor) -> torch.Tensor:
        """The global-condition part of the FiLM projection (B, C or 2C), bias included, from
        ``global_act`` = Mish(global condition).

        Mish is element-wise, so Linear(Mish([s | g])) = W_s Mish(s) + (W_g Mish(g) + b): sampling
        computes this once per plan and only the step part at each denoising step.
        """
        lin = self.cond_proj[1]
        return F.linear(global_act, lin.weight[:, lin.in_features - global_act.shape[-1] :], lin.bias)

    def split_film(self, film: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """A FiLM projection (B, C or 2C) -> (scale or None, bias), each (B, C, 1) to broadcast over time."""
        film = film.unsqueeze(-1)
        if self.film_scale:
            return film[:, : self.c_out], film[:, self.c_out :]
        return None, film

    def forward(
        self,
        x: torch.Tensor,
        cond_act: torch.Tensor | None,
        global_film: torch.Tensor | None = None,
        film: tuple[torch.Tensor | None, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``global_film`` given: ``cond_act`` is Mish of the step embedding only (B, step_dim).
        ``film`` given (scale or None, bias) from ``ConditionalUnet1D.film_plan``: ``cond_act`` is unused."""
        h = self.units[0](x)
        if film is not None:
            scale, bias = film
            # one fused multiply-add (rounds once where scale * h + bias rounds twice)
            h = h + bias if scale is None else torch.addcmul(bias, scale, h)
        else:
            lin = self.cond_proj[1]
            if global_film is None:
                projected = lin(cond_act)
            else:
                projected = F.linear(cond_act, lin.weight[:, : cond_act.shape[-1]]) + global_film
            scale, bias = self.split_film(projected)
            h = h + bias if scale is None else scale * h + bias
        h = self.units[1](h)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser over an action chunk, conditioned on the diffusion step and a global feature vector.

    forward(sample (B, T, input_dim), steps (B,) or scalar, global_cond (B, global_cond_dim))
      -> predicted noise (B, T, input_dim).  T must be divisible by 2 ** (len(down_dims) - 1).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        film_scale: bool = True,
    ) -> None:
        super().__init__()
        dims = [input_dim, *down_dims]
        levels = list(zip(dims[:-1], dims[1:], strict=True))
        cond_dim = step_embed_dim + global_cond_dim

        def block(c_in: int, c_out: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(c_in, c_out, cond_dim, kernel_size, n_groups, film_scale)

        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            resample = nn.Identity() if last else SameConv1d(c_out, c_out, 3, stride=2)
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), resample]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        # Up path mirrors every level except the input one; each takes [x | skip] (twice the channels).
        for c_in, c_out in reversed(levels[1:]):
            upsample = nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([block(2 * c_out, c_in), block(c_in, c_in), upsample]))
        self.final = nn.Sequential(
            ConvUnit(down_dims[0], down_dims[0], kernel_size, n_groups),
            PointwiseConv1d(down_dims[0], input_dim),
        )
        self.time_divisor = 2 ** (len(down_dims) - 1)

    def sampling_forward(self, sample: torch.Tensor) -> Callable[[torch.Tensor, FilmStep], torch.Tensor]:
        """``f(x, films) = forward(x, None, None, films=films)`` for one plan's denoising steps at
        ``sample``'s shape, without grad: on CPU, after a few plans at that shape, a TorchScript replay
        of that forward (bit-identical outputs, 1.5x faster at batch 1 on 1 thread; see
        cmaskill.models.tracing)."""
        eager = lambda x, films: self(x, None, None, films=films)  # noqa: E731 - the plain path
        if not tracing.traceable(sample):
            return eager
        replay = tracing.replay(
            self, ("planned", tuple(sample.shape), sample.dtype), lambda: _PlannedForward(self)
        )
        if replay is None:
            return eager
        return lambda x, films: replay(x, [t for pair in films for t in pair if t is not None])

    def blocks(self) -> list[FiLMResidualBlock]:
        """Every FiLM block in call order."""
        return [
            *(b for level in self.down for b in level[:2]),
            *self.mid,
            *(b for level in self.up for b in level[:2]),
        ]

    def precompute_global(self, global_cond: torch.Tensor) -> list[torch.Tensor]:
        """Per-block global FiLM terms for ``forward(..., global_films=...)`` (reused across steps)."""
        global_act = F.mish(global_cond)  # shared by every block, as in forward
        return [block.global_film(global_act) for block in self.blocks()]

    def film_plan(self, global_cond: torch.Tensor, steps: torch.Tensor) -> list[FilmStep]:
        """Every block's FiLM (scale, bias) at each of ``steps`` (S,), for ``forward(..., films=plan[i])``.

        A sampler's condition and its denoising steps are fixed for a whole plan, so the step encoder and
        all FiLM projections run here once, as S-row GEMMs, instead of at every step: the same function
        as forward with ``global_cond`` up to float rounding. Returns plan[i][block] with (B, C, 1) terms.
        """
        blocks = self.blocks()
        global_act = F.mish(global_cond)  # (B, G)
        step_act = F.mish(self.step_encoder(steps.reshape(-1).to(global_cond.device)))  # (S, E)
        e = step_act.shape[-1]
        # the step parts of all blocks as one GEMM (their weights are small: E columns each); the
        # global parts block by block (their weights are most of the U-Net's: no copy of them)
        step_weight = torch.cat([block.cond_proj[1].weight[:, :e] for block in blocks])
        global_part = torch.cat([block.global_film(global_act) for block in blocks], dim=-1)
        films = (F.linear(step_act, step_weight)[:, None, :] + global_part[None]).unsqueeze(-1)
        per_block, start = [], 0  # films: (S, B, sum of the blocks' C or 2C, 1)
        for block in blocks:
            c, width = block.c_out, block.cond_proj[1].out_features
            film = films[:, :, start : start + width]
            scales = film[:, :, :c].unbind(0) if block.film_scale else (None,) * len(film)
            per_block.append(zip(scales, film[:, :, -c:].unbind(0), strict=True))  # S pairs (B, C, 1)
            start += width
        return [list(step) for step in zip(*per_block, strict=True)]

    def forward(
        self,
        sample: torch.Tensor,
        steps: torch.Tensor | int | None,
        global_cond: torch.Tensor | None,
        global_films: list[torch.Tensor] | None = None,
        films: FilmStep | None = None,
    ) -> torch.Tensor:
        """``global_films`` (from precompute_global) replaces ``global_cond``; ``films`` (one step of
        ``film_plan``) replaces both and ``steps``: the same result up to float rounding, cheaper."""
        if sample.shape[1] % self.time_divisor:
            raise ValueError(f"horizon {sample.shape[1]} must be divisible by {self.time_divisor}")
        cond: torch.Tensor | None = None
        if films is not None:
            block_films: Iterator[tuple[torch.Tensor | None, torch.Tensor] | None] = iter(films)
            step_films: Iterator[torch.Tensor | None] = itertools.repeat(None)
        else:
            if not torch.is_tensor(steps):
                steps = torch.tensor([steps], device=sample.device)
            steps = steps.reshape(-1).to(sample.device).expand(sample.shape[0])
            step_emb = self.step_encoder(steps)
            if global_films is None:
                cond = torch.cat((step_emb, global_cond), dim=-1)
                step_films = itertools.repeat(None)
            else:
                cond, step_films = step_emb, iter(global_films)
            cond = F.mish(cond)  # the first op of every block's FiLM projection, computed once
            block_films = itertools.repeat(None)

        def run(block: FiLMResidualBlock, x: torch.Tensor) -> torch.Tensor:
            return block(x, cond, next(step_films), next(block_films))

        x = sample.transpose(1, 2)  # (B, C, T): convolve over time
        skips: list[torch.Tensor] = []
        for block_a, block_b, downsample in self.down:
            x = run(block_b, run(block_a, x))
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = run(block, x)
        for block_a, block_b, upsample in self.up:
            x = torch.cat((x, skips.pop()), dim=1)
            x = upsample(run(block_b, run(block_a, x)))
        return self.final(x).transpose(1, 2)


class _PlannedForward(nn.Module):
    """forward(sample, flat FiLM terms) -> forward(sample, None, None, films=pairs): the form a trace takes."""

    def __init__(self, unet: ConditionalUnet1D) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, sample: torch.Tensor, flat: list[torch.Tensor]) -> torch.Tensor:
        if self.unet.blocks()[0].film_scale:
            films: FilmStep = [(flat[i], flat[i + 1]) for i in range(0, len(flat), 2)]
        else:
            films = [(None, bias) for bias in flat]
        return self.unet(sample, None, None, films=films)
