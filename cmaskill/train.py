"""Training of the CMA diffusion policy: one linear loop, single process or DDP under ``torchrun``.

``train(TrainConfig(...)) -> TrainResult``. The run dir (``cfg.out``) receives:
``config.json`` (training + policy config, preset, data facts; written first), ``checkpoint/``
(replaced atomically every ``checkpoint_every`` steps; ``--resume`` reads it: ``policy/``,
``optimizer.safetensors`` + ``optimizer.json``, ``train_state.json`` (step, data order position, log,
numpy's and python's generator states per rank) and ``rng_state.safetensors`` (torch's generator
states per rank), so that a resumed run continues the same run bit for bit on the same machine),
``metrics.csv`` (step, train loss, lr, the training steps/s since the previous row; on eval rows also
validation loss on ``mask/valid`` at fixed noise seeds and the action MSE of sampled chunks),
``loss.png``, and at the very end ``policy/`` (the final policy, ``DiffusionPolicy.load(out)``) and
the ``done.json`` marker. A run dir without ``done.json`` is incomplete.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from cmaskill.data import schema
from cmaskill.data.dataset import WindowDataset, open_demo_file
from cmaskill.errors import UserError
from cmaskill.models.encoders import R3MFeatureExtractor, load_r3m_state_dict, state_dict_hash
from cmaskill.models.r3m_cache import build_feature_cache, cache_path, load_feature_cache
from cmaskill.policy import (
    SAMPLER_FIELDS,
    DiffusionPolicy,
    PolicyConfig,
    read_policy_config,
    state_dict_for_modalities,
)
from cmaskill.resume import BatchStream, EpochSampler, ItemSeeded, capture_rng, restore_rng, seed_rng
from cmaskill.train_config import TrainConfig
from cmaskill_sim import names

DONE_FILE = "done.json"
TRAIN_STATE_FILE = "train_state.json"  # in checkpoint/: step, data position, log, numpy/python RNG
RNG_FILE = "rng_state.safetensors"  # in checkpoint/: torch's generator states, "rank<r>.<name>"
# validation batches have a fixed size (not the training batch size) so noise draws match across runs
VAL_BATCH = 32
METRIC_FIELDS: tuple[str, ...] = ("step", "train_loss", "lr", "val_loss", "action_mse", "steps_per_s")


@dataclass
class TrainResult:
    """What a finished run reports (also written to ``done.json``)."""

    out: str
    policy_dir: str
    preset: str
    steps: int
    train_loss: float
    val_loss: float | None
    action_mse: float | None
    steps_per_s: float
    wall_s: float
    world_size: int = 1
    policy: DiffusionPolicy | None = field(default=None, repr=False, compare=False)  # the trained policy

    def to_dict(self) -> dict[str, Any]:
        # not asdict(): it would deep-copy the policy
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "policy"}


# ---- data helpers ---------------------------------------------------------------------------------
def file_modalities(path: str | Path) -> tuple[list[str], dict[str, Any]]:
    """(policy modalities stored in a demo file, env_args); UserError for a missing/non-demo file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--data {path}: file not found (make one with `cmaskill collect`)")
    with open_demo_file(path) as f:  # UserError for a non-HDF5 or non-demo file
        data = f[schema.DATA]
        demos = schema.sorted_demo_names(data.keys())
        if not demos:
            raise UserError(f"--data {path}: holds no demos")
        obs = data[demos[0]][schema.OBS]
        have = [m for m in names.MODALITIES if m in obs]
        raw = data.attrs.get(schema.ENV_ARGS, "{}")
        env_args = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    return have, env_args


class CachedFeatureWindows(Dataset):
    """Wraps a WindowDataset and adds frozen image features per obs step from the R3M cache.

    Each item gets obs[camera] = float32 (To, 512), the features of steps t-To+1..t (clamped at 0,
    the same repeat-padding as the base dataset's images).
    """

    def __init__(
        self,
        base: Dataset,
        features: Mapping[str, Mapping[str, np.ndarray]],
        cameras: Sequence[str],
        obs_steps: int,
        drop: Sequence[str] = (),
    ) -> None:
        self.base = base
        self.features = features
        self.cameras = tuple(cameras)
        self.obs_steps = obs_steps
        self.drop = tuple(drop)
        self.demo_keys = list(base.demo_keys)

    def __len__(self) -> int:
        return len(self.base)

    def window_labels(self) -> np.ndarray:
        return self.base.window_labels()

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = self.base[i]
        demo = self.demo_keys[int(item["demo_index"])]
        t = int(item["t"])
        idx = np.clip(np.arange(t - self.obs_steps + 1, t + 1), 0, None)
        obs = {k: v for k, v in item["obs"].items() if k not in self.drop}
        for cam in self.cameras:
            obs[cam] = torch.from_numpy(self.features[demo][cam][idx])
        return {**item, "obs": obs}


def balanced_window_weights(labels: np.ndarray, balance: float) -> np.ndarray | None:
    """Per-window sampling weights giving label l the share f_l^(1-balance) / sum_k f_k^(1-balance),
    f_l = its share of the windows. None (plain shuffling) for balance 0, a single label, or windows
    of unknown label (< 0)."""
    labels = np.asarray(labels)
    if balance == 0.0 or labels.size == 0 or (labels < 0).any():
        return None
    values, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
    if len(values) < 2:
        return None
    share = (counts / counts.sum()) ** (1.0 - balance)
    share /= share.sum()
    return (share / counts)[inverse]


class WeightedWindowSampler(torch.utils.data.Sampler):
    """``num_samples`` window indices per epoch drawn with replacement, P(i) proportional to
    ``weights[i]``; the draw depends only on (seed, epoch, rank), so runs repeat and ranks differ."""

    def __init__(self, weights: np.ndarray, num_samples: int, seed: int, rank: int = 0) -> None:
        self.weights = torch.as_tensor(weights, dtype=torch.float64)
        self.num_samples, self.seed, self.rank, self.epoch = int(num_samples), int(seed), int(rank), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self):  # noqa: ANN204 - iterator of ints
        gen = torch.Generator().manual_seed(self.seed + 1_000_003 * self.epoch + 7_919 * self.rank)
        draw = torch.multinomial(self.weights, self.num_samples, replacement=True, generator=gen)
        return iter(draw.tolist())

    def __len__(self) -> int:
        return self.num_samples


def end_window_margin(end_windows: str, n_action_steps: int) -> int:
    """Steps at the end of each demo that are no training windows: ``drop`` leaves out the
    ``n_action_steps - 1`` whose executed actions would reach past the demo's end, ``pad`` none."""
    return n_action_steps - 1 if end_windows == "drop" else 0


def _default_dataset_factory(**kwargs: Any) -> Dataset:
    return WindowDataset(**kwargs)


def _evenly_spaced(n_total: int, n: int) -> list[int]:
    if n_total <= 0:
        return []
    return sorted(set(np.linspace(0, n_total - 1, min(n, n_total)).round().astype(int).tolist()))


def _collate(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    return torch.utils.data.default_collate(list(items))


@torch.no_grad()
def validation_metrics(
    policy: DiffusionPolicy,
    dataset: Dataset,
    indices: Sequence[int],
    batch_size: int = 32,
    seed: int = 1234,
    mse_items: int = 32,
    use_ema: bool = True,
) -> tuple[float, float]:
    """(validation loss, action MSE) on fixed windows at fixed noise seeds (comparable across runs).

    Loss: epsilon MSE with noise and diffusion steps drawn from ``seed + batch index``.
    Action MSE: DDIM-sampled chunks (initial noise from ``seed``) vs the demo's actions, in the
    normalised [-1, 1] action space, over the first ``mse_items`` windows.
    """
    net = policy.ema_net if use_ema else policy.net
    was_training = net.training
    net.eval()
    device = policy.device
    losses, weights = [], []
    mse_sum, mse_n = 0.0, 0
    for b, start in enumerate(range(0, len(indices), batch_size)):
        batch = _collate([dataset[i] for i in indices[start : start + batch_size]])
        gen = torch.Generator(device=device).manual_seed(seed + b)
        loss, _ = policy.compute_loss(batch, net=net, generator=gen)
        losses.append(float(loss))
        weights.append(len(batch["action"]))
        if mse_n < mse_items:
            take = min(mse_items - mse_n, len(batch["action"]))
            sub = {"obs": {k: v[:take] for k, v in batch["obs"].items()}, "action": batch["action"][:take]}
            gen = torch.Generator(device=device).manual_seed(seed + 10_000 + b)
            pred = policy.predict_action_chunk(sub["obs"], generator=gen, use_ema=use_ema)
            norm = policy.normalizer
            err = norm.normalize("action", pred) - norm.normalize("action", sub["action"].to(device).float())
            mse_sum += float(err.pow(2).mean()) * take
            mse_n += take
    net.train(was_training)
    val = float(np.average(losses, weights=weights)) if losses else float("nan")
    return val, (mse_sum / mse_n if mse_n else float("nan"))


# ---- run-dir helpers ------------------------------------------------------------------------------
def lr_at(step: int, base_lr: float, warmup: int, total: int) -> float:
    """Linear warm-up then cosine decay to 0 (the schedule of diffusers' get_cosine_schedule_with_warmup)."""
    if step < warmup:
        return base_lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def _save_optimizer(opt: torch.optim.Optimizer, directory: Path) -> None:
    """Optimiser state as safetensors (tensors) + JSON (hyper-parameters): no pickle."""
    sd = opt.state_dict()
    tensors = {}
    for idx, state in sd["state"].items():
        for name, value in state.items():
            tensors[f"{idx}.{name}"] = torch.as_tensor(value).detach().cpu().contiguous()
    save_file(tensors, str(directory / "optimizer.safetensors"))
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    (directory / "optimizer.json").write_text(json.dumps(groups))


def _load_optimizer(opt: torch.optim.Optimizer, directory: Path) -> None:
    tensors = load_file(str(directory / "optimizer.safetensors"))
    groups = json.loads((directory / "optimizer.json").read_text())
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": groups})


def _write_checkpoint(
    out: Path,
    policy: DiffusionPolicy,
    opt: torch.optim.Optimizer,
    meta: Mapping[str, Any],
    state: Mapping[str, Any],
    rng: Mapping[str, torch.Tensor],
) -> None:
    """Write ``checkpoint/`` atomically: build ``checkpoint.tmp/`` then swap it in. ``state`` (JSON) and
    ``rng`` (tensors) are what ``_TrainState`` reads back."""
    tmp, final, old = out / "checkpoint.tmp", out / "checkpoint", out / "checkpoint.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    policy.save(tmp / "policy", metadata={**meta, "steps_trained": state["step"]})
    _save_optimizer(opt, tmp)
    save_file(dict(rng), str(tmp / RNG_FILE))
    (tmp / TRAIN_STATE_FILE).write_text(json.dumps(state))
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def _find_checkpoint(out: Path) -> Path | None:
    for name in ("checkpoint", "checkpoint.old"):  # .old survives a crash between the two renames
        if (out / name / TRAIN_STATE_FILE).is_file():
            return out / name
    return None


def _read_metrics(path: Path, upto: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [row for row in csv.DictReader(f) if int(row["step"]) <= upto]


def _write_metrics(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in METRIC_FIELDS})
    tmp.replace(path)


def plot_losses(metrics_csv: str | Path, png: str | Path, title: str = "") -> None:
    """Train loss (and validation loss where evaluated) against step, log scale."""
    import matplotlib  # heavy, and only needed for this figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): no display here

    with Path(metrics_csv).open() as f:
        rows = list(csv.DictReader(f))
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    train = [(int(r["step"]), float(r["train_loss"])) for r in rows if r["train_loss"]]
    val = [(int(r["step"]), float(r["val_loss"])) for r in rows if r["val_loss"]]
    if train:
        ax.plot(*zip(*train, strict=True), lw=1, label="train loss")
    if val:
        ax.plot(*zip(*val, strict=True), "o-", ms=3, label="validation loss (fixed seeds)")
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("epsilon MSE")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def _pick_device(device: str, local_rank: int) -> torch.device:
    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available here; use --device cpu or auto")
    if device == "cpu" or (device == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    return torch.device("cuda", local_rank)


# ---- weights from another run ---------------------------------------------------------------------


def _network_mismatch(
    doc: Mapping[str, Any], policy: DiffusionPolicy, loose: Sequence[str] = ()
) -> str | None:
    """How a saved policy's config.json (``doc``) differs from ``policy``: None (the weights fit),
    "config" (another network), "subset" (``policy`` is the same network on a strict subset of the
    saved modalities, with their input shapes: the weights fit after ``state_dict_for_modalities``) or
    "modalities" (other modalities or input shapes). Sampler settings do not count: they change no
    weight, and configs saved before a sampler setting existed lack it; nor do the fields ``loose``."""
    ignored = {*SAMPLER_FIELDS, "modalities", *loose}

    def network(config: Mapping[str, Any]) -> dict[str, Any]:
        full = PolicyConfig.from_dict(config).to_dict()  # fills fields an older config lacks
        return {k: v for k, v in full.items() if k not in ignored}

    saved, ours = doc["policy"].get("modalities") or [], list(policy.config.modalities)
    same_rest = network(doc["policy"]) == network(policy.config.to_dict())
    if saved == ours and doc["shape_meta"] == policy.shape_meta:
        return None if same_rest else "config"
    if (
        same_rest
        and set(ours) < set(saved)
        and all(doc["shape_meta"].get(m) == policy.shape_meta[m] for m in ours)
    ):
        return "subset"
    return "modalities"


def _check_weights_fit(
    doc: Mapping[str, Any],
    policy: DiffusionPolicy,
    source: str,
    fixes: tuple[str, str],
    subset_ok: bool,
    loose: Sequence[str] = (),
) -> str | None:
    """``_network_mismatch``, with a UserError naming ``source`` (``--resume: the checkpoint in X`` or
    ``--init-from X``) and the fix (``fixes`` = for other modalities, for another network) when the
    saved weights do not fit ``policy``."""
    mismatch = _network_mismatch(doc, policy, loose)
    if mismatch == "modalities" or (mismatch == "subset" and not subset_ok):
        raise UserError(
            f"{source} was trained on modalities {doc['policy'].get('modalities')} with shapes "
            f"{doc['shape_meta']}, but this run has {list(policy.config.modalities)} with {policy.shape_meta}; "
            f"{fixes[0]}"
        )
    if mismatch == "config":
        raise UserError(f"{source} has another policy config (network sizes, horizon, encoder); {fixes[1]}")
    return mismatch


def init_weights(policy: DiffusionPolicy, init_from: str | Path, device: torch.device | str = "cpu") -> int:
    """Copy a finished run's weights into ``policy`` (``--init-from``): network, normaliser, and its EMA
    weights as the starting point of both the trained and the EMA copy (the EMA net is the policy that
    was evaluated). The two must have the same policy config and input shapes; ``policy`` may use a
    subset of the source's modalities (the others' weights are dropped: ``state_dict_for_modalities``).
    Absent tokens (modality dropout) need not match: a source without them leaves ``policy``'s own
    initial ones, a source's are dropped when ``policy`` has none.
    Returns the steps the source was trained for (0 when it does not say)."""
    doc = read_policy_config(init_from)
    fixes = (
        "initialise from a run with the same modalities (or a superset, same network) or drop --init-from",
        "use the same --preset/options as that run or drop --init-from",
    )
    mismatch = _check_weights_fit(
        doc, policy, f"--init-from {init_from}", fixes, subset_ok=True, loose=("mask_tokens",)
    )
    source = DiffusionPolicy.load(init_from, device)
    weights = (
        state_dict_for_modalities(source, policy.config.modalities)
        if mismatch == "subset"
        else source.state_dict()
    )
    own = policy.state_dict()
    weights = {k: v for k, v in weights.items() if k in own or ".absent_tokens." not in k}
    weights.update({k: v for k, v in own.items() if k not in weights and ".absent_tokens." in k})
    policy.load_state_dict(weights)
    policy.net.load_state_dict(policy.ema_net.state_dict())
    return int(doc.get("metadata", {}).get("steps_trained") or 0)


def finished_run(out: str | Path, steps: int) -> dict[str, Any] | None:
    """The ``done.json`` record of the run in ``out`` when it has trained ``steps`` steps or more (a
    ``--resume`` of it has nothing left to do), else None."""
    done_file = Path(out) / DONE_FILE
    if not done_file.is_file():
        return None
    done = json.loads(done_file.read_text())
    return done if int(done.get("steps", -1)) >= steps else None


# ---- the steps of a training run ------------------------------------------------------------------


@dataclass(frozen=True)
class _Processes:
    """This process's place in the run: one process, or one rank of a ``torchrun`` job."""

    world_size: int
    rank: int
    device: torch.device

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _start_processes(device: str) -> _Processes:
    """Rank and device from torchrun's environment variables (one process without them); joins the
    process group."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    dev = _pick_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    if world_size > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return _Processes(world_size, rank, dev)


@dataclass(frozen=True)
class _Schedule:
    """The run's numbers, the preset's where the config leaves them out."""

    steps: int
    batch_size: int
    eval_every: int
    checkpoint_every: int
    lr: float
    warmup: int
    balance: float

    @classmethod
    def of(cls, cfg: TrainConfig) -> _Schedule:
        steps = int(cfg.resolved("steps"))
        return cls(
            steps=steps,
            batch_size=int(cfg.resolved("batch_size")),
            eval_every=int(cfg.resolved("eval_every")),
            checkpoint_every=int(cfg.resolved("checkpoint_every")),
            lr=float(cfg.resolved("lr")),
            warmup=min(cfg.warmup_steps, max(1, steps // 10)),  # 500 as Diffusion Policy, less for short runs
            balance=float(cfg.resolved("primitive_balance")),
        )

    def evaluates(self, done_step: int) -> bool:
        return done_step == self.steps or (self.eval_every > 0 and done_step % self.eval_every == 0)

    def checkpoints(self, done_step: int) -> bool:
        return done_step == self.steps or (
            self.checkpoint_every > 0 and done_step % self.checkpoint_every == 0
        )


def _check_out_dir(cfg: TrainConfig, out: Path, procs: _Processes) -> None:
    # only rank 0 checks: the other ranks may look after rank 0 has started writing
    if procs.is_main and not cfg.resume and out.exists() and any(out.iterdir()):
        raise UserError(
            f"--out {out} already holds a run; pass --resume to continue it or choose another --out"
        )


@dataclass
class _Data:
    """The training and validation windows and what the policy is built from."""

    train: Dataset
    valid: Dataset | None
    stats: dict[str, Any]  # normaliser statistics of the low-dim modalities and the actions
    shape_meta: dict[str, list[int]]
    meta: dict[str, Any]  # the policy's metadata: preset, data file, env args, training config
    read_mods: list[str]  # modalities the datasets read from the file

    def close(self) -> None:
        """Release the HDF5 handles the datasets opened lazily."""
        for ds in (self.train, self.valid):
            close = getattr(getattr(ds, "base", ds), "close", None)
            if callable(close):
                close()


def _load_data(
    cfg: TrainConfig,
    policy_cfg: PolicyConfig,
    make_dataset: Callable[..., Dataset],
    labels: Mapping[str, np.ndarray] | None,
) -> _Data:
    """Check the file has the modalities, build the training and validation windows, and read the
    normaliser statistics off the training windows."""
    have, env_args = file_modalities(cfg.data)
    lacking = [m for m in policy_cfg.modalities if m not in have]
    if lacking:
        raise UserError(
            f"--modalities: {cfg.data} lacks {','.join(lacking)}; it has {','.join(have) or 'none'} (use --modalities {','.join(have)})"
        )
    if labels is None and cfg.labels is not None:
        from cmaskill.segment.io import load_labels  # a higher layer's file format, needed only here

        labels = load_labels(cfg.labels, cfg.data)
    cameras = [m for m in policy_cfg.modalities if m in names.IMAGE_MODALITIES]
    # with cached features the dataset need not decode images; it still needs one modality to read
    cached = policy_cfg.image_encoder == "r3m"
    read_mods = [m for m in policy_cfg.modalities if not (cached and m in cameras)] or [names.PROPRIO]
    common = dict(
        path=cfg.data,
        modalities=read_mods,
        obs_steps=policy_cfg.obs_steps,
        horizon=policy_cfg.horizon,
        primitives=cfg.primitives,
        labels=labels,
        label_subset=cfg.label_subset,
    )
    # filters of the training windows only (validation sees every window); passed only when used, so a
    # dataset_factory that predates them (the tests' fakes) still works
    margin = end_window_margin(cfg.end_windows, policy_cfg.n_action_steps)
    train_only = {"end_margin": margin} if margin else {}
    if cfg.deliberate == "skip":
        train_only["skip_deliberate"] = policy_cfg.n_action_steps
    train_ds = make_dataset(mask=cfg.train_mask, **common, **train_only)
    if len(train_ds) == 0:
        raise UserError(
            f"no training windows in {cfg.data} (mask {cfg.train_mask!r}, label_subset {cfg.label_subset})"
        )
    try:
        valid_ds = make_dataset(mask=cfg.valid_mask, **common) if cfg.valid_mask else None
    except (KeyError, UserError, ValueError):
        valid_ds = None  # a file without a validation split: no validation metrics
    if valid_ds is not None and len(valid_ds) == 0:
        valid_ds = None
    stats = {m: train_ds.stats(m) for m in policy_cfg.modalities if m in names.LOW_DIM_MODALITIES}
    stats["action"] = train_ds.stats("action")
    meta = {
        "preset": cfg.preset,
        "data": str(Path(cfg.data).resolve()),
        "env_args": dict(getattr(train_ds, "env_args", env_args) or env_args),
        "train_config": cfg.to_dict(),
    }
    shape_meta = {m: list(train_ds.shape_meta[m]) for m in read_mods if m in train_ds.shape_meta}
    return _Data(train_ds, valid_ds, stats, shape_meta, meta, read_mods)


def _use_feature_cache(
    cfg: TrainConfig, policy_cfg: PolicyConfig, data: _Data, procs: _Processes, progress: bool
) -> dict[str, torch.Tensor]:
    """R3M: rank 0 computes the frozen features of every camera frame once (or finds them cached), the
    other ranks wait and read them; the datasets then serve features instead of images. Returns the
    R3M trunk weights."""
    if not cfg.r3m_weights:
        raise UserError("--image-encoder r3m needs --r3m-weights PATH (the official R3M model.pt)")
    cameras = [m for m in policy_cfg.modalities if m in names.IMAGE_MODALITIES]
    r3m_state = load_r3m_state_dict(cfg.r3m_weights)
    with h5py.File(cfg.data, "r", locking=False) as f:
        first = schema.sorted_demo_names(f[schema.DATA].keys())[0]
        for cam in cameras:
            data.shape_meta[cam] = list(f[schema.DATA][first][schema.OBS][cam].shape[1:])
    weights_hash = state_dict_hash(r3m_state)
    data.meta["r3m_weights_sha256"] = weights_hash
    cache_file = None
    if procs.is_main:
        extractor = R3MFeatureExtractor(policy_cfg.r3m_input_size)
        extractor.convnet.load_state_dict(r3m_state)
        extractor.to(procs.device)
        t0 = time.time()
        cache_file, reused = build_feature_cache(
            cfg.data, cameras, extractor, weights_hash, cfg.feature_cache_dir, progress=progress
        )
        data.meta["feature_cache"] = {
            "path": str(cache_file),
            "reused": reused,
            "seconds": round(time.time() - t0, 3),
        }
        del extractor
    if procs.distributed:
        torch.distributed.barrier()
    if cache_file is None:
        cache_file = cache_path(cfg.data, weights_hash, policy_cfg.r3m_input_size, cfg.feature_cache_dir)
    features = load_feature_cache(cache_file, cameras)
    drop = [m for m in data.read_mods if m not in policy_cfg.modalities]
    data.train = CachedFeatureWindows(data.train, features, cameras, policy_cfg.obs_steps, drop)
    if data.valid is not None:
        data.valid = CachedFeatureWindows(data.valid, features, cameras, policy_cfg.obs_steps, drop)
    return r3m_state


def _build_policy(
    cfg: TrainConfig,
    policy_cfg: PolicyConfig,
    data: _Data,
    r3m_state: Mapping[str, torch.Tensor] | None,
    device: torch.device,
) -> DiffusionPolicy:
    torch.manual_seed(cfg.seed)  # the same initial weights (and EMA copy) on every rank
    policy = DiffusionPolicy(policy_cfg, data.shape_meta, data.meta)
    policy.fit_normalizer(data.stats)
    if r3m_state is not None:
        policy.load_r3m_weights(r3m_state)
    return policy.to(device)


def _make_optimizer(cfg: TrainConfig, policy: DiffusionPolicy, lr: float) -> torch.optim.Optimizer:
    trainable = [p for p in policy.net.parameters() if p.requires_grad]
    # fused: one kernel over all tensors instead of a loop over them
    return torch.optim.AdamW(trainable, lr=lr, betas=cfg.betas, weight_decay=cfg.weight_decay, fused=True)


@dataclass
class _TrainState:
    """What ``checkpoint/`` holds beside the weights and the optimiser (``train_state.json`` and
    ``rng_state.safetensors``): the step, the training log since the last metrics row, and the data
    order's position and every generator's state per rank. Checkpoints written before the last two
    existed resume too, but not bit for bit (``exact`` False)."""

    step: int
    doc: dict[str, Any]
    rng: dict[str, torch.Tensor]

    @property
    def exact(self) -> bool:
        return "rng" in self.doc and bool(self.rng)

    def rank_tensors(self, rank: int) -> dict[str, torch.Tensor]:
        prefix = f"rank{rank}."
        return {k[len(prefix) :]: v for k, v in self.rng.items() if k.startswith(prefix)}


def _resume_from(
    ckpt: Path,
    out: Path,
    policy: DiffusionPolicy,
    opt: torch.optim.Optimizer,
    meta: dict[str, Any],
    procs: _Processes,
) -> _TrainState:
    """Load a checkpoint's weights and optimiser into ``policy`` and ``opt`` (and the steps of the run
    it was initialised from into ``meta``); returns its train state."""
    fixes = ("use another --out", "resume with the same --preset/options or use another --out")
    _check_weights_fit(
        read_policy_config(ckpt / "policy"),
        policy,
        f"--resume: the checkpoint in {out}",
        fixes,
        subset_ok=False,
    )
    loaded = DiffusionPolicy.load(ckpt / "policy", procs.device)
    policy.load_state_dict(loaded.state_dict())
    if "init_steps_trained" in loaded.metadata:
        meta["init_steps_trained"] = loaded.metadata["init_steps_trained"]
    _load_optimizer(opt, ckpt)
    doc = json.loads((ckpt / TRAIN_STATE_FILE).read_text())
    rng = load_file(str(ckpt / RNG_FILE)) if (ckpt / RNG_FILE).is_file() else {}
    state = _TrainState(int(doc["step"]), doc, rng)
    why = None
    if not state.exact:
        why = "holds no RNG state (written by an older version)"
    elif (doc["world_size"], doc["device"]) != (procs.world_size, procs.device.type):
        why = f"was written by {doc['world_size']} process(es) on {doc['device']}, this run has {procs.world_size} on {procs.device.type}"
        state.rng = {}  # continue as from an older checkpoint
    if why and procs.is_main:
        print(
            f"warning: {ckpt} {why}; the run continues from step {state.step}, but not bit for bit as it would have without the interruption",
            file=sys.stderr,
        )
    return state


def _make_sampler(
    cfg: TrainConfig, train_ds: Dataset, sched: _Schedule, procs: _Processes, seed: int
) -> Sampler:
    """Shuffled windows: label-balanced draws (primitive_balance > 0), one shard per rank under DDP,
    else a plain shuffle."""
    weights = balanced_window_weights(train_ds.window_labels(), sched.balance) if sched.balance else None
    if weights is not None:
        return WeightedWindowSampler(weights, len(train_ds) // procs.world_size, seed=seed, rank=procs.rank)
    if procs.distributed:
        return torch.utils.data.distributed.DistributedSampler(
            train_ds,
            num_replicas=procs.world_size,
            rank=procs.rank,
            shuffle=True,
            seed=cfg.seed,
            drop_last=True,
        )
    return torch.utils.data.RandomSampler(train_ds, generator=torch.Generator().manual_seed(seed))


def _batch_stream(
    cfg: TrainConfig, train_ds: Dataset, sched: _Schedule, procs: _Processes, seed: int, start_step: int
) -> BatchStream:
    """The training batches, from the epoch ``start_step`` falls in (a checkpoint that holds the data
    order's position moves the stream there with ``BatchStream.resume``)."""
    tag = cfg.num_workers > 0  # workers seed each item from its place in the run (ItemSeeded)
    sampler = EpochSampler(_make_sampler(cfg, train_ds, sched, procs, seed), tag=tag)
    loader = DataLoader(
        ItemSeeded(train_ds, cfg.seed + procs.rank) if tag else train_ds,
        batch_size=sched.batch_size,
        sampler=sampler,
        num_workers=cfg.num_workers,
        drop_last=len(train_ds) >= sched.batch_size * procs.world_size,
        persistent_workers=cfg.num_workers > 0,
        collate_fn=_collate,
    )
    return BatchStream(loader, sampler, sched.batch_size, epoch=start_step // max(1, len(loader)))


class _MetricsLog:
    """The rows of ``metrics.csv`` (written by rank 0): per row the mean training loss since the
    previous row, the lr, the training rate since the previous row (evaluation and checkpoint time left
    out) and, on evaluation rows, the validation metrics. The other ranks keep only the last loss."""

    def __init__(self, path: Path, rows: list[dict[str, Any]], saved: Mapping[str, Any], main: bool) -> None:
        self.path, self.rows, self.main = path, rows, main
        self.recent: list[float] = list(saved.get("recent_losses", []))  # losses since the last row
        self.train_loss = float(saved.get("train_loss", float("nan")))
        self.val_loss: float | None = saved.get("val_loss")
        self.action_mse: float | None = saved.get("action_mse")
        self.t_row, self.steps_at_row = time.time(), 0

    def add_loss(self, loss: float) -> None:
        self.train_loss = loss
        if self.main:
            self.recent.append(loss)

    def add_row(self, step: int, lr: float, steps_done: int) -> dict[str, Any]:
        row: dict[str, Any] = {
            "step": step,
            "train_loss": f"{np.mean(self.recent):.6g}",
            "lr": f"{lr:.6g}",
            "steps_per_s": f"{(steps_done - self.steps_at_row) / max(1e-9, time.time() - self.t_row):.4g}",
        }
        self.recent = []
        self.rows.append(row)
        return row

    def add_validation(self, row: dict[str, Any], val_loss: float, action_mse: float) -> None:
        self.val_loss, self.action_mse = val_loss, action_mse
        row.update(val_loss=f"{val_loss:.6g}", action_mse=f"{action_mse:.6g}")

    def restart_clock(self, steps_done: int) -> None:
        self.t_row, self.steps_at_row = time.time(), steps_done

    def write(self) -> None:
        _write_metrics(self.path, self.rows)

    def state(self) -> dict[str, Any]:
        return {
            "recent_losses": list(self.recent),
            "train_loss": self.train_loss,
            "val_loss": self.val_loss,
            "action_mse": self.action_mse,
        }


def _checkpoint_state(
    step: int, batches: BatchStream, sampler_seed: int, log: _MetricsLog, procs: _Processes
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(train_state.json, rng_state.safetensors) of a checkpoint at ``step``: every rank's generator
    states (gathered to all ranks; rank 0 writes them) and rank 0's data position and log."""
    tensors, doc = capture_rng(procs.device)
    position, position_tensors = batches.position()
    mine = ({k: v.cpu() for k, v in {**tensors, **position_tensors}.items()}, doc)
    ranks: list[Any] = [mine]
    if procs.distributed:
        ranks = [None] * procs.world_size
        torch.distributed.all_gather_object(ranks, mine)  # a transfer between ranks; nothing saved pickles
    state = {
        "step": step,
        "world_size": procs.world_size,
        "device": procs.device.type,
        "sampler_seed": sampler_seed,
        "batches": position,
        "log": log.state(),
        "rng": [d for _, d in ranks],
    }
    rng = {f"rank{r}.{k}": v for r, (t, _) in enumerate(ranks) for k, v in t.items()}
    return state, rng


def _write_run_doc(
    out: Path,
    cfg: TrainConfig,
    sched: _Schedule,
    policy: DiffusionPolicy,
    data: _Data,
    procs: _Processes,
) -> None:
    """``config.json``: what the run is (written first, before any step)."""
    trainable = [p for p in policy.net.parameters() if p.requires_grad]
    run_doc = {
        "train": cfg.to_dict(),
        "policy": policy.config.to_dict(),
        "preset": cfg.preset,
        # what the preset filled in (None fields of "train")
        "resolved": {
            "steps": sched.steps,
            "batch_size": sched.batch_size,
            "lr": sched.lr,
            "eval_every": sched.eval_every,
            "checkpoint_every": sched.checkpoint_every,
            "warmup_steps": sched.warmup,
            "primitive_balance": sched.balance,
            "image_encoder": policy.config.image_encoder,
        },
        "world_size": procs.world_size,
        "parameters": {
            "trainable": sum(p.numel() for p in trainable),
            "unet": sum(p.numel() for p in policy.net.unet.parameters()),
            "total": sum(p.numel() for p in policy.net.parameters()),
        },
        "shape_meta": policy.shape_meta,
        "env_args": data.meta["env_args"],
        "train_windows": len(data.train),
        "valid_windows": len(data.valid) if data.valid is not None else 0,
    }
    (out / "config.json").write_text(json.dumps(run_doc, indent=2, sort_keys=True))


def _finish_run(
    out: Path,
    cfg: TrainConfig,
    policy: DiffusionPolicy,
    meta: Mapping[str, Any],
    log: _MetricsLog,
    result: TrainResult,
) -> None:
    """Final policy, loss plot, and ``done.json`` last (a run dir without it is incomplete)."""
    policy.save(out / "policy.tmp", metadata={**meta, "steps_trained": result.steps})
    shutil.rmtree(out / "policy", ignore_errors=True)
    (out / "policy.tmp").rename(out / "policy")
    plot_losses(
        log.path, out / "loss.png", title=f"{cfg.preset} preset, {','.join(policy.config.modalities)}"
    )
    (out / DONE_FILE).write_text(json.dumps(result.to_dict(), indent=2))


def train(
    cfg: TrainConfig,
    progress: bool = True,
    dataset_factory: Callable[..., Dataset] | None = None,
    labels: Mapping[str, np.ndarray] | None = None,
) -> TrainResult:
    """Train a DiffusionPolicy as ``cfg`` says (see the module docstring for what is written).

    ``dataset_factory(**WindowDataset kwargs)`` replaces WindowDataset (tests); ``labels`` passes
    in-memory segment labels instead of ``cfg.labels``. Under ``torchrun`` every rank calls this;
    only rank 0 writes. A resumed run continues the interrupted one bit for bit on the same machine
    (the checkpoint holds every generator's state and the data order's position).
    """
    t_start = time.time()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)  # fewer threads than cores when others share the machine

    # -- 1. setup: processes, schedule, run dir, seeds ----------------------------------------------
    procs = _start_processes(cfg.device)
    sched = _Schedule.of(cfg)
    out = Path(cfg.out)
    ckpt = _find_checkpoint(out) if cfg.resume else None
    _check_out_dir(cfg, out, procs)
    if cfg.resume and (done := finished_run(out, sched.steps)) is not None:
        return TrainResult(**{k: done[k] for k in TrainResult.__dataclass_fields__ if k in done})
    seed_rng(cfg.seed + procs.rank)

    # -- 2. data: modalities, windows, normaliser statistics, frozen image features -----------------
    policy_cfg = cfg.policy_config()
    data = _load_data(cfg, policy_cfg, dataset_factory or _default_dataset_factory, labels)
    r3m_state = None
    if policy_cfg.image_encoder == "r3m":
        r3m_state = _use_feature_cache(cfg, policy_cfg, data, procs, progress)

    # -- 3. model: policy, optimiser, then the checkpoint's or --init-from's weights ----------------
    policy = _build_policy(cfg, policy_cfg, data, r3m_state, procs.device)
    opt = _make_optimizer(cfg, policy, sched.lr)
    resumed = _resume_from(ckpt, out, policy, opt, data.meta, procs) if ckpt is not None else None
    if cfg.init_from and ckpt is None:  # a resume continues its own weights instead
        data.meta["init_steps_trained"] = init_weights(policy, cfg.init_from, procs.device)
    start_step = resumed.step if resumed is not None else 0
    # diffusion noise: different per rank (a checkpoint with RNG state replaces this below)
    torch.manual_seed(cfg.seed + procs.rank + start_step)
    net: torch.nn.Module = policy.net
    if procs.distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            policy.net, device_ids=[procs.device.index] if procs.device.type == "cuda" else None
        )

    # -- 4. run dir: config first, metrics continued on resume (rows after the checkpoint dropped) ---
    metrics_path = out / "metrics.csv"
    rows: list[dict[str, Any]] = []
    if procs.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / DONE_FILE).unlink(missing_ok=True)
        _write_run_doc(out, cfg, sched, policy, data, procs)
        rows = _read_metrics(metrics_path, start_step)
    saved_log = resumed.doc.get("log", {}) if resumed is not None else {}
    log = _MetricsLog(metrics_path, rows, saved_log, main=procs.is_main)
    val_indices = _evenly_spaced(len(data.valid), cfg.val_items) if data.valid is not None else []

    # -- 5. batches: from the checkpoint's place in the data order, generators as they were there ----
    exact = resumed is not None and resumed.exact
    sampler_seed = int(resumed.doc["sampler_seed"]) if exact else cfg.seed + start_step
    batches = _batch_stream(cfg, data.train, sched, procs, sampler_seed, start_step)
    if exact:  # after the stream has started its epoch (BatchStream.resume says why)
        batches.resume(resumed.doc["batches"], resumed.rank_tensors(procs.rank))
        restore_rng(resumed.rank_tensors(procs.rank), resumed.doc["rng"][procs.rank], procs.device)

    # -- 6. the loop ---------------------------------------------------------------------------------
    bar = None
    if procs.is_main and progress:
        bar = tqdm(
            total=sched.steps,
            initial=start_step,
            desc=f"train [{cfg.preset}]",
            unit="step",
            dynamic_ncols=True,
        )
    policy.net.train()
    t_loop, steps_done = time.time(), 0
    log.restart_clock(steps_done)
    for step in range(start_step, sched.steps):
        lr = lr_at(step, sched.lr, sched.warmup, sched.steps)
        for group in opt.param_groups:
            group["lr"] = lr
        loss, _ = policy.compute_loss(next(batches), net=net, modality_dropout=cfg.modality_dropout)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        policy.update_ema(step, cfg.ema_power, cfg.ema_max_decay)  # 0-based, as Diffusion Policy
        log.add_loss(float(loss.detach()))
        if not math.isfinite(log.train_loss):
            raise RuntimeError(f"training diverged: loss {log.train_loss} at step {step + 1}")
        steps_done += 1
        done_step = step + 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{log.train_loss:.4f}", lr=f"{lr:.1e}")
        # -- logging and evaluation (rank 0), checkpoints (every rank gives its generators' states) --
        evaluate_now, checkpoint_now = sched.evaluates(done_step), sched.checkpoints(done_step)
        logged = procs.is_main and (done_step % cfg.log_every == 0 or evaluate_now)
        if logged:
            row = log.add_row(done_step, lr, steps_done)
            if evaluate_now and val_indices:
                val_loss, action_mse = validation_metrics(
                    policy, data.valid, val_indices, VAL_BATCH, mse_items=cfg.mse_items
                )
                log.add_validation(row, val_loss, action_mse)
                policy.net.train()
                if bar is not None:
                    bar.write(f"step {done_step}: val loss {val_loss:.4f}, action MSE {action_mse:.4f}")
        if procs.is_main and (checkpoint_now or evaluate_now):  # rows beyond the checkpoint go on resume
            log.write()
        if checkpoint_now:
            state, rng = _checkpoint_state(done_step, batches, sampler_seed, log, procs)
            if procs.is_main:
                _write_checkpoint(out, policy, opt, data.meta, state, rng)
        if logged:
            log.restart_clock(steps_done)  # evaluation and checkpoint time left out of the rate
    if bar is not None:
        bar.close()
    wall = time.time() - t_start
    sps = steps_done / max(1e-9, time.time() - t_loop)

    # -- 7. finish: final policy, plot, done marker (written last) ----------------------------------
    if procs.distributed:
        torch.distributed.barrier()
    result = TrainResult(
        out=str(out),
        policy_dir=str(out / "policy"),
        preset=cfg.preset,
        steps=sched.steps,
        train_loss=log.train_loss,
        val_loss=log.val_loss,
        action_mse=log.action_mse,
        steps_per_s=sps,
        wall_s=wall,
        world_size=procs.world_size,
        policy=policy,
    )
    data.close()
    if procs.is_main:
        if steps_done == 0:  # resumed a run whose steps were all done: final files only
            log.write()
        _finish_run(out, cfg, policy, data.meta, log, result)
    return result
