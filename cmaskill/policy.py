"""The multi-modal CMA diffusion policy: encoders -> Cross-Modality Attention -> conditional 1-D U-Net.

``DiffusionPolicy`` is the object that training produces and evaluation runs:
``reset()``, ``select_action(obs)`` (obs history + action queue, executes ``n_action_steps`` of each
``horizon``-step chunk from index ``obs_steps - 1``), ``predict_action_chunk(obs_window)``,
``compute_loss(batch) -> (loss, info)``, ``attention(obs_window) -> AttentionOutput``,
``save(dir)`` / ``DiffusionPolicy.load(dir, device)`` (safetensors + JSON; loading never unpickles).

Observation windows are dicts {modality: tensor (B, To, ...)}: images uint8 (B, To, H, W, 3), or for a
frozen R3M encoder optionally precomputed float features (B, To, 512); proprio/tactile float (B, To, D)
in env units (the policy normalises them). Actions are (B, horizon, 10) in env units.
"""

from __future__ import annotations

import copy
import json
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from cmaskill.errors import UserError
from cmaskill.models import tracing
from cmaskill.models.cma import CrossModalityAttention
from cmaskill.models.encoders import ConvImageEncoder, LowDimEncoder, R3MImageEncoder
from cmaskill.models.unet import ConditionalUnet1D
from cmaskill.normalizer import MinMaxNormalizer
from cmaskill_sim import names

CHECKPOINT_FORMAT = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
IMAGE_ENCODERS: tuple[str, ...] = ("conv", "r3m")


# PolicyConfig fields that only change how a trained policy samples (settable at rollout time).
SAMPLER_FIELDS: tuple[str, ...] = ("num_inference_steps", "n_action_steps", "plan_samples")


@dataclass
class PolicyConfig:
    """Architecture and diffusion settings of a DiffusionPolicy (JSON-able; saved in config.json)."""

    modalities: tuple[str, ...] = names.MODALITIES  # subset of names.MODALITIES; kept in canonical order
    obs_steps: int = 2  # To: observation steps conditioning each chunk
    horizon: int = 16  # actions per predicted chunk
    n_action_steps: int = 8  # actions executed per chunk (from index obs_steps - 1)
    action_dim: int = names.ACTION_DIM
    token_dim: int = 128  # D: every modality token (and encoder output) is D-dim
    cma_layers: int = 2
    cma_heads: int = 8
    cma_dropout: float = 0.0
    down_dims: tuple[int, ...] = (256, 512, 1024)  # U-Net channels per level (paper size)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    film_scale: bool = True
    image_encoder: str = "conv"  # "conv" (small trainable CNN) or "r3m" (frozen ResNet-18 + Linear)
    conv_width: int = 16  # channels of the conv encoder's first layer (then 2x, 4x)
    crop_ratio: float = (
        1.0  # conv encoder: random crop of this side fraction in training, centre crop at eval
    )
    r3m_input_size: int | None = None  # resize images to this square before R3M; None = native size
    num_train_timesteps: int = 100  # DDPM schedule length
    num_inference_steps: int = 10  # DDIM sampling steps
    # chunks sampled per plan (one encoder pass, a batch of initial noises); the plan is their medoid
    # over the actions it executes, a consensus that stays on one mode (a mean could blend two)
    plan_samples: int = 1
    # opt-in, changes the numerics: the training forward (compute_loss) under torch.autocast to
    # bfloat16 (matmuls and convolutions in bf16; weights, optimiser and loss in fp32). Off by default
    # until closed-loop success on paired seeds says otherwise; sampling is unaffected
    train_bf16: bool = False
    # a learned "absent" token per modality (PolicyNetwork.absent_tokens) that stands in for a masked
    # modality's encoder output: what training with modality dropout learns (TrainConfig.modality_dropout)
    # and what lets a trained policy run with modalities masked (DiffusionPolicy.set_mask)
    mask_tokens: bool = False

    def __post_init__(self) -> None:
        self.modalities = tuple(self.modalities)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.validate()

    def validate(self) -> None:
        unknown = [m for m in self.modalities if m not in names.MODALITIES]
        if unknown or not self.modalities:
            raise UserError(
                f"PolicyConfig.modalities={list(self.modalities)} invalid; choose a non-empty subset of {list(names.MODALITIES)}"
            )
        if len(set(self.modalities)) != len(self.modalities):
            raise UserError(f"PolicyConfig.modalities={list(self.modalities)} has duplicates")
        self.modalities = tuple(m for m in names.MODALITIES if m in self.modalities)
        for name in (
            "obs_steps",
            "horizon",
            "n_action_steps",
            "token_dim",
            "cma_layers",
            "cma_heads",
            "num_train_timesteps",
            "num_inference_steps",
            "plan_samples",
        ):
            if getattr(self, name) < 1:
                raise UserError(f"PolicyConfig.{name}={getattr(self, name)} must be >= 1")
        if self.obs_steps - 1 + self.n_action_steps > self.horizon:
            raise UserError(
                f"PolicyConfig: obs_steps-1+n_action_steps={self.obs_steps - 1 + self.n_action_steps} exceeds horizon={self.horizon}"
            )
        if not self.down_dims or any(d < 1 or d % self.n_groups for d in self.down_dims):
            raise UserError(
                f"PolicyConfig.down_dims={list(self.down_dims)} must be positive multiples of n_groups={self.n_groups}"
            )
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise UserError(
                f"PolicyConfig.horizon={self.horizon} must be divisible by 2**(len(down_dims)-1)={2 ** (len(self.down_dims) - 1)}"
            )
        if self.token_dim % self.cma_heads:
            raise UserError(
                f"PolicyConfig.token_dim={self.token_dim} must be divisible by cma_heads={self.cma_heads}"
            )
        if self.image_encoder not in IMAGE_ENCODERS:
            raise UserError(
                f"PolicyConfig.image_encoder={self.image_encoder!r} invalid; choose one of {list(IMAGE_ENCODERS)}"
            )
        if self.conv_width < 4 or self.conv_width % 4:
            raise UserError(f"PolicyConfig.conv_width={self.conv_width} must be a positive multiple of 4")
        for name in ("train_bf16", "mask_tokens"):
            if not isinstance(getattr(self, name), bool):
                raise UserError(f"PolicyConfig.{name}={getattr(self, name)!r} must be true or false")
        if not 0.5 <= self.crop_ratio <= 1.0:
            raise UserError(f"PolicyConfig.crop_ratio={self.crop_ratio} must be in [0.5, 1]")
        if self.num_inference_steps > self.num_train_timesteps:
            raise UserError(
                f"PolicyConfig.num_inference_steps={self.num_inference_steps} exceeds num_train_timesteps={self.num_train_timesteps}"
            )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["modalities"] = list(self.modalities)
        d["down_dims"] = list(self.down_dims)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicyConfig:
        known = {f.name for f in fields(cls)}
        extra = sorted(set(d) - known)
        if extra:
            raise UserError(f"unknown PolicyConfig fields {extra}")
        return cls(**dict(d))


def check_mask(config: PolicyConfig, modalities: Sequence[str], allow_all: bool = False) -> tuple[str, ...]:
    """The modalities a policy of ``config`` may run with masked, in canonical order (UserError for a
    modality it does not use, for all of them unless ``allow_all``, and for a policy without absent
    tokens, i.e. trained without modality dropout). Reads the config only, no weights."""
    mods = list(config.modalities)
    wanted = list(dict.fromkeys(modalities))
    unknown = [m for m in wanted if m not in mods]
    if unknown:
        raise UserError(f"cannot mask {unknown}: the policy uses {mods}; mask a subset of those")
    if not wanted:
        return ()
    if not config.mask_tokens:
        raise UserError(
            "the policy was trained without modality dropout, so it has no learned absent tokens to mask "
            f"{wanted} with (its outputs would be out of distribution); train it with --modality-dropout P "
            "(e.g. 0.25)"
        )
    if len(wanted) == len(mods) and not allow_all:
        raise UserError(f"cannot mask every modality of the policy ({mods}); leave at least one unmasked")
    return tuple(m for m in mods if m in wanted)


def dropout_mask(
    batch: int,
    modalities: int,
    p: float,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """(batch, modalities) bool, True = dropped: each modality of each sample dropped independently with
    probability ``p``, never all of a sample's (a row that would drop all is drawn again, so the
    masks are i.i.d. Bernoulli(p) conditioned on keeping at least one). Draws from ``generator`` (None:
    torch's global generator of ``device``, which training checkpoints save)."""
    if not 0.0 <= p < 1.0:
        raise UserError(f"modality dropout p={p} must be in [0, 1)")
    if modalities < 2:
        raise UserError("modality dropout needs a policy with at least 2 modalities (one is never dropped)")
    drop = torch.rand((batch, modalities), generator=generator, device=device) < p
    redo = drop.all(dim=1)
    while bool(redo.any()):  # expected draws per row 1 / (1 - p^N): about 1.004 at p = 0.25, N = 4
        drop[redo] = torch.rand((int(redo.sum()), modalities), generator=generator, device=device) < p
        redo = drop.all(dim=1)
    return drop


def with_sampler(config: PolicyConfig, **settings: int) -> PolicyConfig:
    """A checked copy of ``config`` with other ``SAMPLER_FIELDS`` (DDIM steps per plan, actions
    executed per plan, chunks sampled per plan): UserError for unknown names, non-integers and values the config forbids."""
    unknown = sorted(set(settings) - set(SAMPLER_FIELDS))
    if unknown:
        raise UserError(f"sampler settings {unknown} unknown; choose from {list(SAMPLER_FIELDS)}")
    for key, value in settings.items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"sampler setting {key}={value!r} must be an integer")
    new = PolicyConfig.from_dict({**config.to_dict(), **settings})
    new.validate()
    return new


@dataclass
class AttentionOutput:
    """CMA attention of a batch of observation windows (L = To * N tokens, step-major).

    weights: (B, L, L) last-layer head-averaged softmax(QK^T/sqrt(d)); rows are queries and sum to 1.
    embedding: (B, L, D) CMA output tokens.  layer_weights: per layer (B, H, L, L), unaveraged.
    """

    weights: torch.Tensor
    embedding: torch.Tensor
    token_modalities: list[str]
    token_steps: list[int]
    layer_weights: list[torch.Tensor] = field(default_factory=list)

    def modality_weights(self) -> torch.Tensor:
        """(B, N) attention received per modality (mean over queries, summed over steps); rows sum to 1."""
        received = self.weights.mean(dim=1)  # (B, L): average over query tokens
        mods = list(dict.fromkeys(self.token_modalities))
        idx = torch.tensor([mods.index(m) for m in self.token_modalities], device=received.device)
        out = torch.zeros(received.shape[0], len(mods), device=received.device, dtype=received.dtype)
        return out.index_add_(1, idx, received)


class PolicyNetwork(nn.Module):
    """The trainable part: per-modality encoders, CMA, U-Net. EMA keeps a copy of this module.

    forward(obs (normalised window), noisy_actions (B, H, A), steps (B,)) -> predicted noise (B, H, A).
    """

    def __init__(self, config: PolicyConfig, shape_meta: Mapping[str, Sequence[int]]) -> None:
        super().__init__()
        self.config = config
        d = config.token_dim
        self.encoders = nn.ModuleDict()
        for m in config.modalities:
            if m in names.IMAGE_MODALITIES:
                if config.image_encoder == "r3m":
                    self.encoders[m] = R3MImageEncoder(d, config.r3m_input_size)
                else:
                    self.encoders[m] = ConvImageEncoder(d, config.conv_width, config.crop_ratio)
            else:
                self.encoders[m] = LowDimEncoder(int(np.prod(shape_meta[m])), d)
        self.cma = CrossModalityAttention(
            config.modalities, config.obs_steps, d, config.cma_layers, config.cma_heads, config.cma_dropout
        )
        self.unet = ConditionalUnet1D(
            config.action_dim,
            global_cond_dim=config.obs_steps * len(config.modalities) * d,
            step_embed_dim=config.step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            film_scale=config.film_scale,
        )
        if config.mask_tokens:
            # made last, so the other modules start from the same weights with or without them
            self.absent_tokens = nn.ParameterDict(
                {m: nn.Parameter(0.02 * torch.randn(d)) for m in config.modalities}
            )

    def encode(
        self, obs: Mapping[str, torch.Tensor], masked: Sequence[str] = ()
    ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """obs window -> (global condition (B, L*D), CMA tokens (B, L, D), per-layer weights).

        ``masked``: modalities whose tokens are their learned absent tokens (their encoders are not
        run; ``obs`` need not hold them unless every modality is masked, when one tensor gives B, To).
        In eval mode without grad on CPU, after a few calls at one input signature (masked
        modalities included), a TorchScript replay of this function (bit-identical outputs; see
        cmaskill.models.tracing)."""
        masked = tuple(m for m in self.config.modalities if m in masked)
        present = [m for m in self.config.modalities if m not in masked]
        inputs = [obs[m] for m in present]
        if inputs and self.deterministic() and tracing.traceable(*inputs):
            key = ("encode", masked, *((tuple(x.shape), x.dtype) for x in inputs))
            replay = tracing.replay(self, key, lambda: _EncodeInputs(self, masked))
            if replay is not None:
                cond, tokens, weights = replay(*inputs)
                return cond, tokens, list(weights)
        return self.encode_eager(obs, masked)

    def encode_eager(
        self,
        obs: Mapping[str, torch.Tensor],
        masked: Sequence[str] = (),
        drop: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """``encode`` computed op by op (what a replay of it replays). ``drop`` (B, N) bool (training
        with modality dropout): per sample, the modalities whose tokens become absent tokens."""
        mods = self.config.modalities
        if (masked or drop is not None) and not self.config.mask_tokens:
            raise UserError(
                "this policy has no absent tokens (it was trained without --modality-dropout); it cannot mask"
            )
        lead = tuple(next(iter(obs.values())).shape[:2])  # (B, To)
        tokens = torch.stack(
            [
                self.absent_tokens[m].expand(*lead, -1) if m in masked else self.encoders[m](obs[m])
                for m in mods
            ],
            dim=2,
        )  # (B, To, N, D)
        if drop is not None:
            absent = torch.stack([self.absent_tokens[m] for m in mods]).to(tokens.dtype)  # (N, D)
            tokens = torch.where(drop[:, None, :, None], absent, tokens)
        out, weights = self.cma(tokens)
        return out.flatten(1), out, weights

    def deterministic(self) -> bool:
        """Whether ``encode`` is a fixed function of its inputs: encoders and CMA in eval mode (no
        random crops, no dropout), so a trace of it may stand for it."""
        return not (self.training or self.cma.training or any(e.training for e in self.encoders.values()))

    def forward(
        self,
        obs: Mapping[str, torch.Tensor],
        noisy_actions: torch.Tensor,
        steps: torch.Tensor,
        masked: Sequence[str] = (),
        drop: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if drop is not None:  # training: per-sample masks, never a replay
            cond, _, _ = self.encode_eager(obs, masked, drop)
        else:
            cond, _, _ = self.encode(obs, masked)
        return self.unet(noisy_actions, steps, cond)


class _EncodeInputs(nn.Module):
    """encode as a function of the unmasked modality tensors in config order: the form a trace takes."""

    def __init__(self, net: PolicyNetwork, masked: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.net = net
        self.masked = masked
        self.present = [m for m in net.config.modalities if m not in masked]

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        return self.net.encode_eager(dict(zip(self.present, inputs, strict=True)), self.masked)


def ema_decay(step: int, power: float = 0.75, max_decay: float = 0.9999) -> float:
    """Diffusion Policy's EMA warm-up: 1 - (1 + step)^-power for the 0-based optimiser step, clipped
    to [0, max_decay]; 0 at the first step, so the EMA starts as a copy of the trained weights."""
    if step <= 0:
        return 0.0
    return float(min(max_decay, max(0.0, 1.0 - (1.0 + step) ** -power)))


@dataclass(frozen=True)
class DDIMStep:
    """One deterministic DDIM update (eta 0, epsilon prediction, clipped x0) with its coefficients
    precomputed: the operations of diffusers' ``DDIMScheduler.step`` in the same order on the same
    0-d tensors, so the result is bit-identical to it, without its per-call Python."""

    timestep: torch.Tensor  # 0-d int
    sqrt_beta: torch.Tensor  # (1 - alpha_bar_t) ** 0.5
    sqrt_alpha: torch.Tensor  # alpha_bar_t ** 0.5
    sqrt_alpha_prev: torch.Tensor  # alpha_bar_prev ** 0.5
    direction: torch.Tensor  # (1 - alpha_bar_prev) ** 0.5
    clip: float | None  # |x0| clip range, None = no clip

    def apply(self, eps: torch.Tensor, sample: torch.Tensor) -> torch.Tensor:
        """x_t, predicted noise -> x_prev."""
        x0 = (sample - self.sqrt_beta * eps) / self.sqrt_alpha
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        return self.sqrt_alpha_prev * x0 + self.direction * eps


def ddim_steps(scheduler: Any, num_inference_steps: int) -> list[DDIMStep]:
    """The DDIM updates of ``scheduler`` (a diffusers DDIMScheduler) for ``num_inference_steps``."""
    config = scheduler.config
    if config.prediction_type != "epsilon" or config.thresholding:
        raise ValueError("ddim_steps supports epsilon prediction without thresholding only")
    scheduler.set_timesteps(num_inference_steps)
    stride = config.num_train_timesteps // scheduler.num_inference_steps
    steps = []
    for t in scheduler.timesteps:
        prev = t - stride
        alpha = scheduler.alphas_cumprod[t]
        alpha_prev = scheduler.alphas_cumprod[prev] if prev >= 0 else scheduler.final_alpha_cumprod
        beta = 1 - alpha
        steps.append(
            DDIMStep(
                timestep=t,
                sqrt_beta=beta ** (0.5),
                sqrt_alpha=alpha ** (0.5),
                sqrt_alpha_prev=alpha_prev ** (0.5),
                # diffusers: (1 - alpha_bar_prev - std**2) ** 0.5 with std = eta * ... = 0 (exactly)
                direction=(1 - alpha_prev) ** (0.5),
                clip=float(config.clip_sample_range) if config.clip_sample else None,
            )
        )
    return steps


class DiffusionPolicy(nn.Module):
    """CMA diffusion policy with EMA weights and a min-max normaliser (see the module docstring).

    ``shape_meta``: {modality: per-step shape} for the policy's modalities (from WindowDataset).
    ``metadata``: free JSON-able facts saved in config.json (env_args, preset, steps trained, ...).
    """

    def __init__(
        self,
        config: PolicyConfig,
        shape_meta: Mapping[str, Sequence[int]],
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        from diffusers import DDIMScheduler, DDPMScheduler  # slow import: only where a policy is built

        missing = [m for m in config.modalities if m not in shape_meta]
        if missing:
            raise UserError(f"shape_meta lacks {missing}; it has {sorted(shape_meta)}")
        self.config = config
        self.shape_meta = {m: [int(s) for s in shape_meta[m]] for m in config.modalities}
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.net = PolicyNetwork(config, self.shape_meta)
        self.ema_net = copy.deepcopy(self.net).requires_grad_(False).eval()
        self.normalizer = MinMaxNormalizer()
        for m in config.modalities:
            if m in names.LOW_DIM_MODALITIES:
                self.normalizer.declare(m, int(np.prod(self.shape_meta[m])))
        self.normalizer.declare("action", config.action_dim)
        schedule = dict(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            prediction_type="epsilon",
        )
        self.train_scheduler = DDPMScheduler(**schedule)
        self.sample_scheduler = DDIMScheduler(**schedule, set_alpha_to_one=True, steps_offset=0)
        self._ddim: dict[int, list[DDIMStep]] = {}  # DDIM updates per number of inference steps
        self.primitive: str | None = None
        self.last_attention: dict[str, float] | None = None
        self.mask: tuple[str, ...] = ()  # modalities run masked (set_mask); not saved with the weights
        self.reset()

    # ---- setup ----------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def fit_normalizer(self, stats: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """Fit the normaliser from {key: (min, max)} for every low-dim modality and "action"."""
        for key in self.normalizer.keys:
            if key not in stats:
                raise UserError(f"normaliser statistics lack {key!r}")
            self.normalizer.fit(key, *stats[key])

    def load_r3m_weights(self, trunk_state: Mapping[str, torch.Tensor]) -> None:
        """Copy frozen R3M trunk weights into every image encoder (trained and EMA nets)."""
        for net in (self.net, self.ema_net):
            for enc in net.encoders.values():
                if isinstance(enc, R3MImageEncoder):
                    enc.features.convnet.load_state_dict(trunk_state)

    def update_ema(self, step: int, power: float = 0.75, max_decay: float = 0.9999) -> float:
        """ema = d * ema + (1 - d) * param for trainable params; buffers copied. Returns d.

        Frozen parameters (the R3M trunk) are skipped: they are equal in both nets and never change,
        and copying 2 x 11 M of them every step cost more than the rest of a cached-feature step.
        """
        decay = ema_decay(step, power, max_decay)
        with torch.no_grad():
            pairs = [
                (e, p)
                for e, p in zip(self.ema_net.parameters(), self.net.parameters(), strict=True)
                if p.requires_grad
            ]
            if pairs:
                ema_params, params = zip(*pairs, strict=True)
                torch._foreach_lerp_(list(ema_params), [p.detach() for p in params], 1.0 - decay)
            for b_ema, b in zip(self.ema_net.buffers(), self.net.buffers(), strict=True):
                if b.dtype.is_floating_point:
                    b_ema.copy_(b)
        return decay

    # ---- tensors in -----------------------------------------------------------------------------
    def _prepare_obs(self, obs: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Window dict -> tensors on the policy's device; low-dim modalities normalised. A masked
        modality may be missing; when given, it is passed on as it is (only its shape is read)."""
        out: dict[str, torch.Tensor] = {}
        for m in self.config.modalities:
            if m not in obs:
                if m in self.mask:
                    continue
                raise UserError(
                    f"observation lacks modality {m!r} that the policy uses; it has {sorted(obs)}"
                )
            x = torch.as_tensor(obs[m], device=self.device)
            if m in self.mask:
                out[m] = x
                continue
            if m in names.LOW_DIM_MODALITIES:
                x = self.normalizer.normalize(m, x.float())
            elif x.dtype != torch.uint8:
                x = x.float()  # precomputed frozen features
            out[m] = x
        return out

    # ---- training -------------------------------------------------------------------------------
    def compute_loss(
        self,
        batch: Mapping[str, Any],
        net: nn.Module | None = None,
        generator: torch.Generator | None = None,
        reduction: str = "mean",
        modality_dropout: float = 0.0,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Epsilon-prediction MSE on one batch {"obs": window, "action": (B, H, A)}.

        ``net`` overrides the module called (e.g. its DDP wrapper); ``generator`` fixes the noise and
        diffusion steps (validation at fixed seeds). Returns (loss, {"loss": float}): the scalar mean,
        or with ``reduction="none"`` one loss per window (B,), for paired per-window comparisons.
        ``modality_dropout`` p > 0 (training): each window's modalities are replaced by their absent
        tokens independently with probability p, never all (``dropout_mask``, drawn from ``generator``
        after the noise and steps). The modalities of ``set_mask`` are masked in every window.
        """
        net = self.net if net is None else net
        obs = self._prepare_obs(batch["obs"])
        actions = self.normalizer.normalize(
            "action", torch.as_tensor(batch["action"], device=self.device).float()
        )
        b = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, device=self.device)
        steps = torch.randint(
            0, self.config.num_train_timesteps, (b,), generator=generator, device=self.device
        )
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        extra: dict[str, Any] = {"masked": self.mask} if self.mask else {}
        if modality_dropout > 0:
            n = len(self.config.modalities)
            extra["drop"] = dropout_mask(b, n, modality_dropout, generator, self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.train_bf16):
            pred = net(obs, noisy, steps, **extra)
        pred = pred.float()
        if reduction == "none":
            per_window = (pred - noise).square().flatten(1).mean(1)
            return per_window, {"loss": float(per_window.detach().mean())}
        if reduction != "mean":
            raise ValueError(f"reduction={reduction!r}: use 'mean' or 'none'")
        loss = torch.nn.functional.mse_loss(pred, noise)
        return loss, {"loss": float(loss.detach())}

    def forward(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """LeRobot-style alias of compute_loss."""
        return self.compute_loss(batch)

    # ---- inference ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(
        self,
        obs_window: Mapping[str, Any],
        generator: torch.Generator | None = None,
        use_ema: bool = True,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """Sample action chunks with DDIM: window (B, To, ...) -> actions (B, horizon, A) in env units;
        with ``plan_samples`` > 1 each chunk is the medoid of that many draws."""
        return self._sample(obs_window, generator, use_ema, num_inference_steps)[0]

    def _sample(
        self,
        obs_window: Mapping[str, Any],
        generator: torch.Generator | None,
        use_ema: bool,
        num_inference_steps: int | None,
    ) -> tuple[torch.Tensor, AttentionOutput]:
        net = self.ema_net if use_ema else self.net
        cond, tokens, weights = net.encode(self._prepare_obs(obs_window), self.mask)
        n_steps = num_inference_steps or self.config.num_inference_steps
        if n_steps not in self._ddim:
            self._ddim[n_steps] = ddim_steps(self.sample_scheduler, n_steps)
        steps = self._ddim[n_steps]
        shape = (cond.shape[0], self.config.horizon, self.config.action_dim)
        k = self.config.plan_samples
        if k > 1:  # k noise draws per window, denoised as one batch: (B*k, ...) window-major
            cond = cond.repeat_interleave(k, dim=0)
            shape = (shape[0] * k, *shape[1:])
        traj = torch.randn(shape, generator=generator, device=self.device)
        # the condition and the denoising steps are fixed for the plan: every FiLM term computed once
        plan = net.unet.film_plan(cond, torch.stack([step.timestep for step in steps]))
        denoise = net.unet.sampling_forward(traj)
        for step, films in zip(steps, plan, strict=True):
            traj = step.apply(denoise(traj, films), traj)
        if k > 1:
            traj = self._medoid(traj.view(-1, k, *traj.shape[1:]))
        att = AttentionOutput(
            weights[-1].mean(dim=1), tokens, net.cma.token_modalities, net.cma.token_steps, weights
        )
        return self.normalizer.unnormalize("action", traj), att

    def _medoid(self, samples: torch.Tensor) -> torch.Tensor:
        """(B, k, H, A) normalised chunks -> (B, H, A): per window, the sample with the least summed
        distance to the others over the executed actions [To-1, To-1+n_action_steps)."""
        start = self.config.obs_steps - 1
        executed = samples[:, :, start : start + self.config.n_action_steps].flatten(2)
        pick = torch.cdist(executed, executed).sum(dim=2).argmin(dim=1)
        return samples[torch.arange(samples.shape[0], device=samples.device), pick]

    @torch.no_grad()
    def attention(self, obs_window: Mapping[str, Any], use_ema: bool = True) -> AttentionOutput:
        """CMA attention and embeddings for a batch of windows (see AttentionOutput)."""
        net = self.ema_net if use_ema else self.net
        _, tokens, weights = net.encode(self._prepare_obs(obs_window), self.mask)
        return AttentionOutput(
            weights=weights[-1].mean(dim=1),
            embedding=tokens,
            token_modalities=net.cma.token_modalities,
            token_steps=net.cma.token_steps,
            layer_weights=weights,
        )

    def set_mask(self, modalities: Sequence[str] = (), allow_all: bool = False) -> DiffusionPolicy:
        """Run with ``modalities`` masked from now on (sampling, attention and loss): their tokens are
        the learned absent tokens and their encoders are not run; ``()`` unmasks. Only a policy trained
        with modality dropout has absent tokens (UserError otherwise, see ``check_mask``).
        ``allow_all``: masking every modality is allowed (the empty coalition of an importance
        analysis; training never drops all, so that input is out of distribution). Returns ``self``."""
        self.mask = check_mask(self.config, modalities, allow_all)
        self.reset()
        return self

    def set_sampler(self, **settings: int) -> DiffusionPolicy:
        """Change inference-only settings of a trained policy in place (see ``with_sampler``); the
        weights do not depend on them. Returns ``self``."""
        self.config = with_sampler(self.config, **settings)
        self.reset()
        return self

    def reset(self) -> None:
        """Forget the observation history and queued actions (call at every episode start)."""
        self._obs_history: deque[dict[str, np.ndarray]] = deque(maxlen=self.config.obs_steps)
        self._action_queue: deque[np.ndarray] = deque()
        self.last_attention = None

    def prime(self, observations: Sequence[Mapping[str, Any]]) -> None:
        """Reset, then take ``observations`` (oldest first) as the steps seen before the next
        ``select_action``: a hierarchical policy hands a newly active skill the steps its predecessor
        ran, as the skill's training windows hold them, instead of a history that restarts at the switch.
        """
        self.reset()
        keep = self.config.obs_steps - 1  # the next select_action adds the current step
        for obs in list(observations)[-keep:] if keep else []:
            self._remember(obs)

    def _remember(self, obs: Mapping[str, Any]) -> None:
        """Append one observation to the history (the first one fills it, as the dataset pads)."""
        frame = {}
        for m in self.config.modalities:
            if m in self.mask:  # not read: a masked camera need not even be rendered
                continue
            if m not in obs:
                raise UserError(
                    f"observation lacks modality {m!r} that the policy uses; it has {sorted(obs)}"
                )
            frame[m] = np.asarray(obs[m])
        if not self._obs_history:
            self._obs_history.extend([frame] * self.config.obs_steps)
        else:
            self._obs_history.append(frame)

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any], generator: torch.Generator | None = None) -> np.ndarray:
        """One env observation (images uint8 HxWx3, low-dim 1-D) -> one action (A,) float32.

        Re-plans when the queue is empty: samples a chunk from the last To observations (the first
        observation repeated at episode start, as the dataset pads) and queues actions
        [To-1, To-1+n_action_steps). Sets ``last_attention`` {modality: weight} for that plan.
        """
        self._remember(obs)
        if not self._action_queue:
            window = {
                m: np.stack([f[m] for f in self._obs_history])[None]
                for m in self.config.modalities
                if m not in self.mask
            }
            chunk, attention = self._sample(window, generator, True, None)
            chunk_np = chunk[0].cpu().numpy().astype(np.float32)
            start = self.config.obs_steps - 1
            self._action_queue.extend(chunk_np[start : start + self.config.n_action_steps])
            att = attention.modality_weights()[0].cpu().numpy()
            self.last_attention = {m: float(w) for m, w in zip(self.config.modalities, att, strict=True)}
        return self._action_queue.popleft()

    # ---- checkpoints ----------------------------------------------------------------------------
    def save(self, directory: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
        """Write config.json + model.safetensors (net, EMA net, normaliser) into ``directory``.

        Files are written under temporary names and renamed, so a crash never leaves a torn pair.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        if metadata:
            self.metadata.update(metadata)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        doc = {
            "format": CHECKPOINT_FORMAT,
            "kind": "cmaskill.DiffusionPolicy",
            "policy": self.config.to_dict(),
            "shape_meta": self.shape_meta,
            "metadata": self.metadata,
        }
        tmp_w, tmp_c = directory / (WEIGHTS_FILE + ".tmp"), directory / (CONFIG_FILE + ".tmp")
        save_file(state, str(tmp_w), metadata={"format": str(CHECKPOINT_FORMAT)})
        tmp_c.write_text(json.dumps(doc, indent=2, sort_keys=True))
        tmp_w.replace(directory / WEIGHTS_FILE)
        tmp_c.replace(directory / CONFIG_FILE)
        return directory

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu") -> DiffusionPolicy:
        """Rebuild a saved policy (a policy dir, or a run dir holding ``policy/``). Never unpickles."""
        directory = resolve_policy_dir(directory)
        doc = read_policy_config(directory)
        policy = cls(PolicyConfig.from_dict(doc["policy"]), doc["shape_meta"], doc.get("metadata", {}))
        try:
            state = load_file(str(directory / WEIGHTS_FILE))
        except Exception as exc:  # noqa: BLE001 - corrupt file: one user error
            raise UserError(f"cannot read {directory / WEIGHTS_FILE}: {exc}") from None
        expected = policy.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        bad_shape = [
            k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape)
        ]
        if missing or unexpected or bad_shape:
            raise UserError(
                f"{directory / WEIGHTS_FILE} does not match its config.json: missing {missing[:3]}, "
                f"unexpected {unexpected[:3]}, wrong shape {sorted(bad_shape)[:3]}"
            )
        policy.load_state_dict(state)
        return policy.to(device).eval()


def state_dict_for_modalities(policy: DiffusionPolicy, keep: Sequence[str]) -> dict[str, torch.Tensor]:
    """``policy``'s weights (both nets and the normaliser) for the same network on the modalities
    ``keep``, a subset of its own: without the other modalities' encoders and normaliser entries, the
    rows of their CMA modality embeddings, and the columns of their tokens in every U-Net FiLM layer.

    The result loads (strictly) into a DiffusionPolicy with the same config on ``keep``; its U-Net
    computes what ``policy``'s does with the dropped tokens' condition set to zero, and its CMA attends
    over the kept tokens only. The start of a skill policy that sees a subset of the modalities of
    the whole-trajectory run it is specialised from (``train-skills --init-from --modalities attention``).
    """
    mods = list(policy.config.modalities)
    unknown = [m for m in keep if m not in mods]
    if unknown or not keep:
        raise UserError(f"modalities {list(keep)} are not a non-empty subset of the policy's {mods}")
    cfg = policy.config
    kept = [mods.index(m) for m in keep]
    d, n, s = cfg.token_dim, len(mods), cfg.step_embed_dim
    # the condition is (step embedding, CMA tokens step-major), each token d wide
    cols = list(range(s)) + [
        s + (t * n + j) * d + c for t in range(cfg.obs_steps) for j in kept for c in range(d)
    ]
    dropped = set(mods) - set(keep)
    out: dict[str, torch.Tensor] = {}
    for key, value in policy.state_dict().items():
        parts = key.split(".")
        if parts[1] == "encoders" and parts[2] in dropped:
            continue
        if parts[0] == "normalizer" and parts[1].rsplit("_", 1)[0] in dropped:
            continue
        if parts[1] == "absent_tokens" and parts[2] in dropped:
            continue
        if key.endswith("cma.modality_embed"):
            value = value[kept]
        elif ".unet." in key and key.endswith("cond_proj.1.weight"):
            value = value[:, cols]
        out[key] = value.clone()
    return out


def resolve_policy_dir(directory: str | Path) -> Path:
    """A policy dir (config.json + model.safetensors) or a run dir whose ``policy/`` is one."""
    directory = Path(directory)
    if (directory / "policy" / CONFIG_FILE).is_file():
        directory = directory / "policy"
    if not (directory / CONFIG_FILE).is_file() or not (directory / WEIGHTS_FILE).is_file():
        raise UserError(
            f"{directory} is not a policy checkpoint: expected {CONFIG_FILE} and {WEIGHTS_FILE} (a `cmaskill train --out` dir or its policy/)"
        )
    return directory


def read_policy_config(directory: str | Path) -> dict[str, Any]:
    """Parse and check a checkpoint's config.json (no weights read)."""
    path = resolve_policy_dir(directory) / CONFIG_FILE
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"cannot parse {path}: {exc}") from None
    if (
        not isinstance(doc, dict)
        or doc.get("kind") != "cmaskill.DiffusionPolicy"
        or "policy" not in doc
        or "shape_meta" not in doc
    ):
        raise UserError(f"{path} is not a cmaskill policy config (missing kind/policy/shape_meta)")
    if doc.get("format") != CHECKPOINT_FORMAT:
        raise UserError(
            f"{path}: checkpoint format {doc.get('format')!r} unsupported (this version reads {CHECKPOINT_FORMAT})"
        )
    return doc


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = [
    "AttentionOutput",
    "DiffusionPolicy",
    "PolicyConfig",
    "PolicyNetwork",
    "check_mask",
    "count_parameters",
    "dropout_mask",
    "ema_decay",
    "read_policy_config",
    "resolve_policy_dir",
]
