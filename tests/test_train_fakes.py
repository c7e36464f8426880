"""Test helpers (no tests here): a tiny demo file in the collect layout, an in-memory stand-in for
WindowDataset that yields items in the agreed format, so policy/train tests need no simulator, a
WindowDataset that draws from every random generator and can kill the training process, and a tiny
trained run (with or without modality dropout)."""

from __future__ import annotations

import json
import os
import random
import signal
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from cmaskill.data import schema
from cmaskill.data.dataset import WindowDataset
from cmaskill.train import TrainConfig, train
from cmaskill_sim import names

IMAGE_SIZE = 24  # small images keep the conv encoder cheap in tests
TINY_POLICY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}


def write_demo_file(
    path: Path,
    n_demos: int = 4,
    steps: int = 30,
    modalities: Sequence[str] = names.MODALITIES,
    seed: int = 0,
    image_size: int = IMAGE_SIZE,
) -> Path:
    """A robomimic-layout demo file whose actions are a smooth, learnable function of proprio."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group(schema.DATA)
        total = 0
        for d in range(n_demos):
            g = data.create_group(schema.demo_name(d))
            t = np.linspace(0.0, 1.0, steps, dtype=np.float32)
            phase = rng.uniform(0, np.pi)
            pos = np.stack([0.4 + 0.1 * np.sin(2 * t + phase), 0.1 * np.cos(3 * t + phase), 0.2 - 0.1 * t], 1)
            proprio = np.zeros((steps, names.PROPRIO_DIM), np.float32)
            proprio[:, 0:3] = pos
            proprio[:, 3:9] = [1, 0, 0, 0, -1, 0]  # constant rot6d: constant dims in the normaliser
            proprio[:, 15] = 0.05 * (t > 0.5)
            actions = np.zeros((steps, names.ACTION_DIM), np.float32)
            actions[:, 0:3] = np.roll(pos, -1, axis=0)
            actions[-1, 0:3] = pos[-1]
            actions[:, 3:9] = proprio[:, 3:9]
            actions[:, 9] = (t > 0.45).astype(np.float32)
            g.create_dataset(schema.ACTIONS, data=actions)
            g.create_dataset(schema.REWARDS, data=np.zeros(steps, np.float32))
            g.create_dataset(schema.DONES, data=np.eye(1, steps, steps - 1, dtype=np.uint8)[0])
            g.create_dataset(schema.STATES, data=np.zeros((steps, 4)))
            g.create_dataset(schema.PRIMITIVE, data=np.minimum((t * 6).astype(np.int64), 5))
            obs = g.create_group(schema.OBS)
            for m in modalities:
                if m in names.CAMERAS:
                    base = (pos[:, :1, None, None] * 255).astype(np.uint8)
                    img = np.broadcast_to(base, (steps, image_size, image_size, 3)).copy()
                    img += rng.integers(0, 20, img.shape, dtype=np.uint8)
                    obs.create_dataset(m, data=img)
                elif m == names.PROPRIO:
                    obs.create_dataset(m, data=proprio)
                elif m == names.TACTILE:
                    tac = np.zeros((steps, names.TACTILE_DIM), np.float32)
                    tac[:, :16] = proprio[:, 15:16] * 40 * rng.uniform(0.8, 1.2, (steps, 16))
                    obs.create_dataset(m, data=tac)
            g.attrs[schema.NUM_SAMPLES] = steps
            total += steps
        data.attrs[schema.TOTAL] = total
        data.attrs[schema.ENV_ARGS] = json.dumps(
            {"env_name": names.ENV_ID, "type": 2, "env_kwargs": {"image_size": image_size}}
        )
        data.attrs[schema.PRIMITIVE_NAMES] = json.dumps(list(names.PRIMITIVES))
        mask = f.create_group(schema.MASK)
        demos = [schema.demo_name(d).encode() for d in range(n_demos)]
        mask.create_dataset(schema.TRAIN, data=np.array(demos[:-1]))
        mask.create_dataset(schema.VALID, data=np.array(demos[-1:]))
    return path


class FakeWindowDataset(torch.utils.data.Dataset):
    """In-memory WindowDataset stand-in with the agreed constructor, items and helpers."""

    def __init__(
        self,
        path: str | Path,
        modalities: Sequence[str],
        mask: str | None = "train",
        obs_steps: int = 2,
        horizon: int = 16,
        primitives: Sequence[int] | None = None,
        labels: Mapping[str, np.ndarray] | None = None,
        label_subset: Sequence[int] | None = None,
    ) -> None:
        self.modalities, self.obs_steps, self.horizon = list(modalities), obs_steps, horizon
        with h5py.File(path, "r") as f:
            keys = schema.sorted_demo_names(f[schema.DATA].keys())
            if mask is not None:
                chosen = {k.decode() for k in f[schema.MASK][mask][()]}
                keys = [k for k in keys if k in chosen]
            self.demo_keys = keys
            self.env_args = json.loads(f[schema.DATA].attrs[schema.ENV_ARGS])
            self.demos = []
            for k in keys:
                g = f[schema.DATA][k]
                self.demos.append(
                    {
                        "obs": {m: g[schema.OBS][m][()] for m in self.modalities},
                        "action": g[schema.ACTIONS][()],
                        "primitive": g[schema.PRIMITIVE][()],
                    }
                )
        self.shape_meta = {m: list(self.demos[0]["obs"][m].shape[1:]) for m in self.modalities}
        self.index = []
        for d, demo in enumerate(self.demos):
            lab = labels[self.demo_keys[d]] if labels is not None else demo["primitive"]
            demo["label"] = np.asarray(lab)
            for t in range(len(demo["action"])):
                if label_subset is None or int(lab[t]) in label_subset:
                    self.index.append((d, t))

    def __len__(self) -> int:
        return len(self.index)

    def window_labels(self) -> np.ndarray:
        return np.array([int(self.demos[d]["label"][t]) for d, t in self.index], dtype=np.int64)

    def __getitem__(self, i: int) -> dict:
        d, t = self.index[i]
        demo = self.demos[d]
        n = len(demo["action"])
        obs_idx = np.clip(np.arange(t - self.obs_steps + 1, t + 1), 0, None)
        act_idx = np.clip(np.arange(t - self.obs_steps + 1, t - self.obs_steps + 1 + self.horizon), 0, n - 1)
        return {
            "obs": {
                m: torch.from_numpy(np.ascontiguousarray(demo["obs"][m][obs_idx])) for m in self.modalities
            },
            "action": torch.from_numpy(demo["action"][act_idx]),
            "primitive": torch.tensor(int(demo["primitive"][t])),
            "label": torch.tensor(int(demo["label"][t])),
            "demo_index": torch.tensor(d),
            "t": torch.tensor(t),
        }

    def stats(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        if key == "action":
            allv = np.concatenate([d["action"] for d in self.demos])
        else:
            allv = np.concatenate([d["obs"][key] for d in self.demos]).reshape(-1, *self.shape_meta[key])
        return allv.min(0), allv.max(0)


class RandomisedWindows(WindowDataset):
    """WindowDataset whose actions get a small draw from torch's, numpy's and python's global
    generators per item, so that a training run depends on every generator of the process that makes
    its items (the trainer, or a DataLoader worker).

    ``KILL`` (set it in the process that trains): {"items": n, "label": k or None}: the training
    process is killed by SIGKILL when the process making training items (mask "train", label_subset
    ``(k,)`` when k is given) starts its n-th one; a DataLoader worker kills its parent.
    """

    KILL: dict[str, Any] | None = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        kill = self.KILL
        subset = kwargs.get("label_subset")
        self.kill_at = None
        if kill and kwargs.get("mask") == "train":
            if kill.get("label") is None or tuple(subset or ()) == (kill["label"],):
                self.kill_at = int(kill["items"])
        self.made = 0

    def __getitem__(self, i: int) -> dict:
        self.made += 1
        if self.made == self.kill_at:
            in_worker = torch.utils.data.get_worker_info() is not None
            os.kill(os.getppid() if in_worker else os.getpid(), signal.SIGKILL)
        item = super().__getitem__(i)
        jitter = 1e-3 * (float(torch.rand(())) + float(np.random.rand()) + random.random())
        return {**item, "action": item["action"] + jitter}


def tiny_run(root: Path, modalities: Sequence[str], dropout: float, steps: int = 4) -> Path:
    """``root/run_<dropout>``: a tiny policy trained a few steps on ``root/demo.h5`` (written with
    ``modalities`` unless it exists), with modality dropout ``dropout``."""
    data = root / "demo.h5"
    if not data.exists():
        write_demo_file(data, modalities=modalities)
    out = root / f"run_{dropout}"
    cfg = TrainConfig(
        data=str(data),
        modalities=tuple(modalities),
        out=str(out),
        steps=steps,
        batch_size=8,
        eval_every=0,
        policy=TINY_POLICY,
        modality_dropout=dropout,
    )
    train(cfg, progress=False)
    return out
