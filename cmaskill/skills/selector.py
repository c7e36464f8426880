"""SkillSelector: a small classifier from the current observation window to the active skill.

Input features (per step t, over the obs window t-To+1..t clamped at 0, as the policies see it):
proprioception and tactile (low-dimensional, always cheap), optionally tiny down-sampled camera images,
optionally a progress prior ``t / mean demo length``. The prior is off by default: on expert demos
the state features alone gave the same held-out accuracy (99.5 % per frame, 5-fold over 10 demos), and
in closed loop a learned policy that is slower than the expert would be pushed ahead by the clock. Features are standardised with the training split's mean/std and fed
to an MLP. Trained with cross-entropy on the same labels as the skill policies; validation accuracy is
reported per frame, and after the switching rule.

Saved as ``selector.safetensors`` (weights + feature statistics) and ``selector.json`` (config, skill
names, metrics); loading never unpickles.
"""

from __future__ import annotations

import json
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from cmaskill.errors import UserError
from cmaskill.skills.config import SelectorConfig
from cmaskill.skills.switching import apply_switching
from cmaskill_sim import names

WEIGHTS_FILE = "selector.safetensors"
CONFIG_FILE = "selector.json"
# Down-sampled camera images are this many pixels on a side (grey-level means of area blocks).
THUMB_SIZE = 8


# ---- features -----------------------------------------------------------------------------------
def _thumb(images: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, THUMB_SIZE**2) float32 grey-level block means in [0, 1]."""
    n, h, w, _ = images.shape
    grey = images.astype(np.float32).mean(axis=-1) / 255.0
    bh, bw = h // THUMB_SIZE, w // THUMB_SIZE
    if bh == 0 or bw == 0:
        raise UserError(
            f"images of {h}x{w} are smaller than the selector thumbnail {THUMB_SIZE}x{THUMB_SIZE}"
        )
    grey = grey[:, : bh * THUMB_SIZE, : bw * THUMB_SIZE]
    return grey.reshape(n, THUMB_SIZE, bh, THUMB_SIZE, bw).mean(axis=(2, 4)).reshape(n, -1)


def frame_features(arrays: Mapping[str, np.ndarray], features: Sequence[str]) -> np.ndarray:
    """Per-frame features of one trajectory: {modality: (T, ...)} -> (T, F) float32."""
    parts = []
    for key in features:
        a = np.asarray(arrays[key])
        if key in names.IMAGE_MODALITIES:
            parts.append(_thumb(a))
        else:
            parts.append(a.reshape(a.shape[0], -1).astype(np.float32))
    return np.concatenate(parts, axis=1)


def window_features(frames: np.ndarray, obs_steps: int, t_scale: float | None) -> np.ndarray:
    """(T, F) per-frame features -> (T, obs_steps*F [+1]): window t-To+1..t clamped at 0 (repeat
    padding, as the dataset does), plus t / t_scale when t_scale is given."""
    T = frames.shape[0]
    idx = np.arange(T)[:, None] - (obs_steps - 1) + np.arange(obs_steps)[None, :]
    idx = np.clip(idx, 0, T - 1)
    out = frames[idx].reshape(T, -1)
    if t_scale is not None:
        out = np.concatenate([out, (np.arange(T, dtype=np.float32) / t_scale)[:, None]], axis=1)
    return out.astype(np.float32)


class _MLP(nn.Module):
    def __init__(self, d_in: int, hidden: Sequence[int], n_out: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = d_in
        for h in hidden:
            layers += [nn.Linear(d, h), nn.LayerNorm(h), nn.Mish()]
            d = h
        layers.append(nn.Linear(d, n_out))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, F) standardised features -> (B, K) logits."""
        return self.net(x)


class SkillSelector:
    """Classifier over the observation window -> skill id; online use via ``reset``/``predict(obs)``."""

    def __init__(
        self,
        config: SelectorConfig,
        skill_names: Sequence[str],
        feature_dim: int,
        t_scale: float,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
    ) -> None:
        self.config = config
        self.skill_names = list(skill_names)
        self.frame_dim = int(feature_dim)
        self.t_scale = float(t_scale)
        d_in = config.obs_steps * self.frame_dim + int(config.progress)
        self.mean = np.zeros(d_in, np.float32) if mean is None else np.asarray(mean, np.float32)
        self.std = np.ones(d_in, np.float32) if std is None else np.asarray(std, np.float32)
        torch.manual_seed(config.seed)
        self.model = _MLP(d_in, config.hidden, len(self.skill_names))
        self.metrics: dict = {}
        self.reset()

    @property
    def n_skills(self) -> int:
        return len(self.skill_names)

    # ---- offline ---------------------------------------------------------------------------------
    def features_of(self, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
        """Standardised window features of a whole trajectory {modality: (T, ...)} -> (T, D)."""
        f = frame_features(arrays, self.config.features)
        w = window_features(f, self.config.obs_steps, self.t_scale if self.config.progress else None)
        return (w - self.mean) / self.std

    @torch.no_grad()
    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        """(N, D) standardised features -> (N, K) probabilities."""
        self.model.eval()
        return torch.softmax(self.model(torch.from_numpy(np.asarray(x, np.float32))), dim=-1).numpy()

    def predict_trajectory(self, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
        """Per-frame predicted skill ids (T,) for a whole trajectory (no switching rule)."""
        return self.predict_proba(self.features_of(arrays)).argmax(axis=1)

    # ---- online ----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Start of an episode: clear the observation history and the step counter."""
        self._history: deque[np.ndarray] = deque(maxlen=self.config.obs_steps)
        self._t = 0

    def predict(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """One env observation -> (K,) skill probabilities, using the last obs_steps observations."""
        missing = [k for k in self.config.features if k not in obs]
        if missing:
            raise UserError(
                f"the observation lacks {missing} that the skill selector needs; enable them in the env"
            )
        f = frame_features({k: np.asarray(obs[k])[None] for k in self.config.features}, self.config.features)[
            0
        ]
        if not self._history:
            self._history.extend([f] * self.config.obs_steps)  # repeat padding at the episode start
        else:
            self._history.append(f)
        x = np.concatenate(list(self._history))
        if self.config.progress:
            x = np.append(x, np.float32(self._t / self.t_scale))
        self._t += 1
        return self.predict_proba(((x - self.mean) / self.std)[None])[0]

    # ---- persistence -----------------------------------------------------------------------------
    def save(self, directory: str | Path) -> None:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        tensors = {f"model.{k}": v.detach().contiguous() for k, v in self.model.state_dict().items()}
        tensors["feature_mean"] = torch.from_numpy(self.mean)
        tensors["feature_std"] = torch.from_numpy(self.std)
        save_file(tensors, str(d / WEIGHTS_FILE))
        meta = {
            "config": self.config.to_dict(),
            "skill_names": self.skill_names,
            "frame_dim": self.frame_dim,
            "t_scale": self.t_scale,
            "metrics": self.metrics,
        }
        (d / CONFIG_FILE).write_text(json.dumps(meta, indent=2))

    @classmethod
    def load(cls, directory: str | Path) -> SkillSelector:
        d = Path(directory)
        if not (d / CONFIG_FILE).is_file() or not (d / WEIGHTS_FILE).is_file():
            raise UserError(f"{d} is not a skill selector directory (needs {CONFIG_FILE} and {WEIGHTS_FILE})")
        meta = json.loads((d / CONFIG_FILE).read_text())
        cfg = SelectorConfig(**meta["config"])
        tensors = load_file(str(d / WEIGHTS_FILE))
        sel = cls(
            cfg,
            meta["skill_names"],
            meta["frame_dim"],
            meta["t_scale"],
            tensors["feature_mean"].numpy(),
            tensors["feature_std"].numpy(),
        )
        sel.model.load_state_dict(
            {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
        )
        sel.metrics = meta.get("metrics", {})
        return sel


def train_selector(
    train: Sequence[tuple[Mapping[str, np.ndarray], np.ndarray]],
    valid: Sequence[tuple[Mapping[str, np.ndarray], np.ndarray]],
    skill_names: Sequence[str],
    config: SelectorConfig | None = None,
    progress: bool = False,
) -> SkillSelector:
    """Fit a selector on trajectories.

    Args:
        train, valid: lists of (arrays {modality: (T, ...)}, labels (T,) int) per demo.
        skill_names: names of skill ids 0..K-1.
    Metrics stored in ``selector.metrics``: train/valid frame accuracy, valid accuracy after the
    switching rule, switches per valid demo, chance (majority class) accuracy.
    """
    config = config or SelectorConfig()
    if not train:
        raise UserError("the skill selector needs at least one training demo")
    k = len(skill_names)
    lengths = [len(lab) for _, lab in train]
    t_scale = float(np.mean(lengths))
    frames = [frame_features(a, config.features) for a, _ in train]
    sel = SkillSelector(config, skill_names, frames[0].shape[1], t_scale)
    tsc = t_scale if config.progress else None
    x = np.concatenate([window_features(f, config.obs_steps, tsc) for f in frames])
    y = np.concatenate([np.asarray(lab, np.int64) for _, lab in train])
    if y.min() < 0 or y.max() >= k:
        raise UserError(f"selector labels must lie in 0..{k - 1}; got {y.min()}..{y.max()}")
    sel.mean = x.mean(axis=0).astype(np.float32)
    # Constant features (e.g. tactile in a skill that never touches) keep scale 1.
    std = x.std(axis=0)
    sel.std = np.where(std > 1e-6, std, 1.0).astype(np.float32)
    xs = torch.from_numpy((x - sel.mean) / sel.std)
    ys = torch.from_numpy(y)

    # ---- training loop ---------------------------------------------------------------------------
    gen = torch.Generator().manual_seed(config.seed)
    opt = torch.optim.AdamW(sel.model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n_batches = max(1, int(np.ceil(len(ys) / config.batch_size)))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs * n_batches)
    loss_fn = nn.CrossEntropyLoss()
    t0 = time.perf_counter()
    sel.model.train()
    for epoch in range(config.epochs):
        perm = torch.randperm(len(ys), generator=gen)
        total = 0.0
        for b in range(n_batches):
            idx = perm[b * config.batch_size : (b + 1) * config.batch_size]
            loss = loss_fn(sel.model(xs[idx]), ys[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        if progress:
            print(f"selector epoch {epoch + 1}/{config.epochs} loss {total / len(ys):.4f}")

    # ---- metrics ---------------------------------------------------------------------------------
    sel.model.eval()
    train_acc = float((sel.predict_proba(xs.numpy()).argmax(1) == y).mean())
    metrics: dict = {
        "train_frames": int(len(y)),
        "train_accuracy": train_acc,
        "chance_accuracy": float(np.bincount(y, minlength=k).max() / len(y)),
        "train_seconds": time.perf_counter() - t0,
    }
    if valid:
        correct = correct_sw = n = 0
        switches = []
        for arrays, lab in valid:
            lab = np.asarray(lab, np.int64)
            pred = sel.predict_trajectory(arrays)
            active = np.asarray(apply_switching(pred.tolist(), config.switch))
            correct += int((pred == lab).sum())
            correct_sw += int((active == lab).sum())
            n += len(lab)
            switches.append(int((active[1:] != active[:-1]).sum()))
        metrics.update(
            valid_frames=n,
            valid_accuracy=correct / n,
            valid_accuracy_switched=correct_sw / n,
            valid_switches_per_demo=float(np.mean(switches)),
            valid_true_switches_per_demo=float(
                np.mean([int((np.diff(np.asarray(lab)) != 0).sum()) for _, lab in valid])
            ),
        )
    sel.metrics = metrics
    return sel
