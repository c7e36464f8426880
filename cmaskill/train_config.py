"""What determines a training run: the presets and ``TrainConfig`` (light: no torch import, so the CLI
builds ``cmaskill train``'s options from these fields at start-up; cmaskill.train runs it)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill_sim import names

if TYPE_CHECKING:
    from cmaskill.policy import PolicyConfig

DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")
# Presets: "paper" = the paper's sizes; "cpu" = a budget a 2-core CPU trains in one to two hours.
# Measured wall times and success rates of each value: docs/results/README.md.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "policy": {"down_dims": (256, 512, 1024), "image_encoder": "r3m"},
        "lr": 1e-4,
        "steps": 1_200_000,
        "batch_size": 32,
        "eval_every": 10_000,
        "checkpoint_every": 10_000,
        "primitive_balance": 0.0,  # windows shuffled uniformly, as Diffusion Policy
    },
    "cpu": {
        # plan_samples 8: each executed plan is the medoid of 8 sampled chunks (fewer erratic plans)
        "policy": {"down_dims": (64, 128, 256), "conv_width": 16, "crop_ratio": 0.9, "plan_samples": 8},
        "lr": 5e-4,  # above the paper's 1e-4: the short budget needs the faster start
        "steps": 22_000,  # about 85 passes over 50 demos' windows
        "batch_size": 32,
        "eval_every": 1_000,
        "checkpoint_every": 1_000,
        # the policy's misses are in the carry and the insertion, not in the screwing that fills most
        # frames: square-root balancing (0.5) draws the rarer primitives more often
        "primitive_balance": 0.5,
    },
}


END_WINDOWS: tuple[str, ...] = ("pad", "drop")
DELIBERATE: tuple[str, ...] = ("keep", "skip")


def preset_steps(preset: str) -> int:
    """Default optimiser steps of a preset (UserError for an unknown preset)."""
    if preset not in PRESETS:
        raise UserError(f"preset {preset!r} invalid; choose one of {list(PRESETS)}")
    return int(PRESETS[preset]["steps"])


@dataclass
class TrainConfig:
    """Everything that determines a training run (JSON-able; saved to ``<out>/config.json``). The fields
    made with ``helped`` are ``cmaskill train``'s options, their help text the option's."""

    data: str = helped(help="Demo file (HDF5) from `cmaskill collect`.")
    modalities: str | tuple[str, ...] = helped(
        "all", help="all, or a comma list of front_rgb,wrist_rgb,proprio,tactile."
    )
    preset: str = helped(
        "cpu",
        help="cpu (small: 22 000 steps, one to two hours on a 2-core CPU) or paper (U-Net 256/512/1024, 1.2 M steps).",
    )
    steps: int | None = helped(None, help="Optimiser steps (default: the preset's).")
    batch_size: int | None = helped(None, help="Batch size per process (default: the preset's, 32).")
    lr: float | None = helped(None, help="Peak learning rate (default: the preset's; cpu 5e-4).")
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500  # scaled down to steps // 10 for short runs
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    image_encoder: str | None = helped(
        None,
        help="conv (trainable CNN) or r3m (frozen R3M ResNet-18); default r3m when --r3m-weights is given, else conv.",
    )
    r3m_weights: str | None = helped(None, help="The official R3M ResNet-18 checkpoint file (model.pt).")
    r3m_input_size: int | None = None  # resize before R3M (224 as published); None = native
    feature_cache_dir: str | None = None  # where R3M features are cached; None = beside the data
    device: str = helped("auto", help="auto (CUDA when present), cpu or cuda.")
    seed: int = helped(0, help="Seed of initialisation, shuffling and noise.")
    out: str = helped(
        "runs/train", help="Run directory (config.json, checkpoint/, metrics.csv, loss.png, policy/)."
    )
    resume: bool = helped(
        False,
        help="Continue the run in --out from its last checkpoint: the same run as uninterrupted, bit for bit on one machine (with more --steps, train it on further).",
    )
    # its steps count in no budget here; the caller adds them (train-skills does)
    init_from: str | None = helped(
        None,
        help="Start from this finished run's policy (same preset; its modalities or a subset) instead of random weights.",
    )
    eval_every: int | None = helped(
        None, help="Steps between validation evaluations (default: the preset's; 0 = only at the end)."
    )
    checkpoint_every: int | None = None
    log_every: int = 10
    num_workers: int = helped(0, help="DataLoader worker processes.")
    # label l gets the share f_l^(1-b) of the windows drawn (normalised; f_l = its share of windows)
    primitive_balance: float | None = helped(
        None,
        help="Window sampling by primitive label: 0 uniform, 1 every primitive equally often (default: the preset's; cpu 0.5, paper 0).",
    )
    threads: int | None = helped(
        None, help="Torch intra-op threads (1 is far faster on a busy shared machine)."
    )
    val_items: int = 256  # validation windows (evenly spaced over mask/valid) per eval
    mse_items: int = 32  # of those, windows whose chunk is sampled for the action MSE
    train_mask: str | None = "train"  # mask of the training demos (None = all demos)
    valid_mask: str | None = "valid"
    labels: str | None = None  # segment-label file (cmaskill.segment.io) passed to WindowDataset
    label_subset: tuple[int, ...] | None = None  # train only on steps whose label is in this set
    primitives: tuple[int, ...] | None = None  # passthrough to WindowDataset
    policy: dict[str, Any] = field(default_factory=dict)  # PolicyConfig overrides (e.g. horizon)
    name: str | None = None  # free label saved in the config (e.g. the skill trained)
    # "drop" is Diffusion Policy's pad_after = n_action_steps - 1; validation windows are the same
    # either way
    end_windows: str = helped(
        "drop",
        help="Last steps of each demo: pad (train on every step; actions past the end repeat the last) "
        "or drop (no window whose executed actions run past the end, as Diffusion Policy).",
    )
    deliberate: str = helped(
        "skip",
        help="Steps of a deliberate mistake (collect --recovery): keep (imitate them like any step) or "
        "skip (no training window whose executed actions include one: learn the recovery, not the miss).",
    )
    # a window that would drop every modality is drawn again
    modality_dropout: float = helped(
        0.0,
        help="Drop each modality of each training window with this probability (never all), its tokens "
        "replaced by a learned absent token, so the policy can run with modalities masked (rollout "
        "--mask, importance). 0 = off.",
    )

    def __post_init__(self) -> None:
        if isinstance(self.modalities, (list, tuple)):
            self.modalities = tuple(self.modalities)
        for name in ("label_subset", "primitives"):
            if getattr(self, name) is not None:
                setattr(self, name, tuple(int(v) for v in getattr(self, name)))
        self.betas = tuple(self.betas)  # type: ignore[assignment]
        self.validate()

    def validate(self) -> None:
        if self.preset not in PRESETS:
            raise UserError(f"TrainConfig.preset={self.preset!r} invalid; choose one of {list(PRESETS)}")
        if self.steps is not None and self.steps < 1:
            raise UserError(f"TrainConfig.steps={self.steps} must be >= 1 (optimiser steps to run)")
        if self.batch_size is not None and self.batch_size < 1:
            raise UserError(f"TrainConfig.batch_size={self.batch_size} must be >= 1")
        if self.device not in DEVICES:
            raise UserError(f"TrainConfig.device={self.device!r} invalid; choose one of {list(DEVICES)}")
        if self.image_encoder not in (None, "conv", "r3m"):
            raise UserError(f"TrainConfig.image_encoder={self.image_encoder!r} invalid; choose conv or r3m")
        if self.image_encoder == "r3m" and not self.r3m_weights:
            raise UserError(
                "TrainConfig.image_encoder='r3m' needs r3m_weights (path of the official R3M model.pt)"
            )
        if self.lr is not None and not (self.lr > 0 and math.isfinite(self.lr)):
            raise UserError(f"TrainConfig.lr={self.lr} must be a positive number")
        for name in ("log_every", "val_items", "mse_items"):
            if getattr(self, name) < 1:
                raise UserError(f"TrainConfig.{name}={getattr(self, name)} must be >= 1")
        if self.init_from:
            # torch: the CLI builds its options from this module without loading it
            from cmaskill.policy import read_policy_config

            read_policy_config(self.init_from)  # a clear error now for a path that is not a policy
        if self.primitive_balance is not None and not 0.0 <= self.primitive_balance <= 1.0:
            raise UserError(
                f"TrainConfig.primitive_balance={self.primitive_balance} must be in [0, 1] (0 = uniform, 1 = equal shares)"
            )
        if self.threads is not None and self.threads < 1:
            raise UserError(f"TrainConfig.threads={self.threads} must be >= 1")
        if self.end_windows not in END_WINDOWS:
            raise UserError(
                f"TrainConfig.end_windows={self.end_windows!r} invalid; choose one of {list(END_WINDOWS)}"
            )
        if self.deliberate not in DELIBERATE:
            raise UserError(
                f"TrainConfig.deliberate={self.deliberate!r} invalid; choose one of {list(DELIBERATE)}"
            )
        for name in ("eval_every", "checkpoint_every", "num_workers"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise UserError(f"TrainConfig.{name}={value} must be >= 0")
        from cmaskill.policy import PolicyConfig  # torch: see above

        unknown = sorted(set(self.policy) - {f.name for f in fields(PolicyConfig)})
        if unknown:
            raise UserError(f"TrainConfig.policy has unknown PolicyConfig fields {unknown}")
        mods = self.resolved_modalities()
        p = self.modality_dropout
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p < 1.0:
            raise UserError(f"--modality-dropout {p!r} must be a probability in [0, 1) (e.g. 0.25; 0 = off)")
        if p > 0 and len(mods) < 2:
            raise UserError(
                f"--modality-dropout {p} needs at least 2 modalities (one is never dropped); "
                f"this run has {list(mods)}"
            )
        if p > 0 and self.policy.get("mask_tokens") is False:
            raise UserError(
                "--modality-dropout needs the absent tokens: drop policy option mask_tokens=false"
            )

    def resolved_modalities(self) -> tuple[str, ...]:
        """The modality tuple in canonical order ("all" = names.MODALITIES)."""
        mods = self.modalities
        if isinstance(mods, str):
            mods = (
                names.MODALITIES if mods == "all" else tuple(m.strip() for m in mods.split(",") if m.strip())
            )
        bad = [m for m in mods if m not in names.MODALITIES]
        if bad or not mods:
            raise UserError(
                f"--modalities {','.join(mods) or '(empty)'}: unknown {bad}; use 'all' or a comma list of {','.join(names.MODALITIES)}"
            )
        return tuple(m for m in names.MODALITIES if m in mods)

    def resolved(self, key: str) -> Any:
        """A field, or the preset's value when the field is None (steps, batch_size, eval_every, ...)."""
        value = getattr(self, key)
        return PRESETS[self.preset][key] if value is None else value

    def resolved_image_encoder(self) -> str:
        if self.image_encoder is not None:
            return self.image_encoder
        if self.r3m_weights:
            return "r3m"
        return "conv"  # the paper preset also falls back to conv when no weights can be given

    def policy_config(self) -> PolicyConfig:
        """PolicyConfig = preset sizes, then the user's overrides, modalities and image encoder."""
        from cmaskill.policy import PolicyConfig  # torch: see validate

        values = {k: v for k, v in PRESETS[self.preset]["policy"].items() if k != "image_encoder"}
        values.update(self.policy)
        values["modalities"] = self.resolved_modalities()
        values["image_encoder"] = self.resolved_image_encoder()
        if self.modality_dropout > 0:
            values["mask_tokens"] = True
        if values["image_encoder"] == "r3m" and self.r3m_input_size is not None:
            values["r3m_input_size"] = self.r3m_input_size
        return PolicyConfig(**values)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})
