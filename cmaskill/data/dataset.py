"""Training windows over a demo file: a torch Dataset, lazily opened so DataLoader workers work.

One item per (demo, step t): observations at steps t-To+1..t and actions t-To+1..t-To+H, with indices
clamped into [0, N-1] (edges padded by repeating the first / last frame - Diffusion Policy convention;
the policy executes the chunk from index To-1, the action taken at step t).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from cmaskill.data import schema
from cmaskill.data.files import json_attr, mask_demos, open_demo_file
from cmaskill.errors import UserError
from cmaskill_sim import names

ACTION_KEY = "action"


# decoded images up to this size are held in memory by default (WindowDataset.images_in_memory)
IMAGE_MEMORY_BUDGET = 2 * 1024**3


class WindowDataset(Dataset):
    """Windows of ``obs_steps`` observations and ``horizon`` actions, one per (demo, step).

    Item: ``obs`` {modality: (To, H, W, 3) uint8 | (To, D) float32}, ``action`` (horizon, 10) float32,
    ``primitive`` / ``label`` int64 at step t, ``demo_index`` (into :attr:`demo_keys`) and ``t`` int64.
    ``primitives`` keeps only steps whose expert label is in the set; ``labels`` (demo name -> (N,)
    int array) replaces ``label``; ``label_subset`` keeps only steps whose label is in the subset.
    ``end_margin`` drops the last ``end_margin`` steps of every demo as windows (their frames still serve
    as observations and actions of earlier windows): with ``n_action_steps - 1`` the actions a policy
    executes from a window are always recorded ones, never the repeated last action that pads the end.
    ``skip_deliberate`` = k > 0 drops every window whose first k actions (the executed ones, with
    ``n_action_steps``) include a step marked ``deliberate`` (a mistake made on purpose by
    ``collect --recovery``), so the recovery is imitated and the mistake is not.
    Low-dim arrays are read once into memory. Images too when ``images_in_memory`` is True, or None and
    their decoded size is at most ``IMAGE_MEMORY_BUDGET`` (50 demos at 96x96: ~0.6 GB); otherwise they
    are read (and un-gzipped) per item from the lazily opened file, which costs about a fifth of a
    ``cpu``-preset training step.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        modalities: Sequence[str],
        mask: str | None = schema.TRAIN,
        obs_steps: int = 2,
        horizon: int = 16,
        primitives: Sequence[int] | None = None,
        labels: Mapping[str, np.ndarray] | None = None,
        label_subset: Sequence[int] | None = None,
        images_in_memory: bool | None = None,
        end_margin: int = 0,
        skip_deliberate: int = 0,
    ) -> None:
        if isinstance(modalities, str):
            modalities = [modalities]
        if not modalities:
            raise UserError("modalities is empty; pass at least one of " + ", ".join(names.MODALITIES))
        if obs_steps < 1:
            raise UserError(f"obs_steps must be >= 1, got {obs_steps}")
        if horizon < obs_steps:
            raise UserError(f"horizon must be >= obs_steps ({obs_steps}), got {horizon}")
        if int(end_margin) < 0:
            raise UserError(f"end_margin must be >= 0, got {end_margin}")
        if int(skip_deliberate) < 0:
            raise UserError(f"skip_deliberate must be >= 0, got {skip_deliberate}")
        self.path = os.fspath(path)
        self.modalities = list(dict.fromkeys(modalities))
        self.obs_steps, self.horizon = int(obs_steps), int(horizon)
        self._file: h5py.File | None = None
        self._pid: int | None = None

        with open_demo_file(self.path) as f:
            data = f[schema.DATA]
            self.demo_keys: list[str] = mask_demos(f, mask)
            if not self.demo_keys:
                raise UserError(f"mask {mask!r} of {self.path} holds no demos")
            self.env_args: dict[str, Any] = json_attr(data.attrs.get(schema.ENV_ARGS, "{}"))
            names_attr = data.attrs.get(schema.PRIMITIVE_NAMES)
            self.primitive_names: list[str] = (
                json_attr(names_attr) if names_attr is not None else list(names.PRIMITIVES)
            )
            first = data[self.demo_keys[0]]
            for m in self.modalities:
                if f"{schema.OBS}/{m}" not in first:
                    have = ", ".join(first[schema.OBS].keys()) if schema.OBS in first else "none"
                    raise UserError(f"modality {m!r} not in {self.path} (obs keys: {have})")
            self.shape_meta: dict[str, tuple[int, ...]] = {
                m: tuple(first[schema.OBS][m].shape[1:]) for m in self.modalities
            }
            self.image_modalities = [m for m in self.modalities if len(self.shape_meta[m]) == 3]
            lowdim = [m for m in self.modalities if m not in self.image_modalities]
            self.lengths = np.array(
                [int(data[d][schema.ACTIONS].shape[0]) for d in self.demo_keys], dtype=np.int64
            )
            # small per-step arrays live in memory (pickled to DataLoader workers; a few MB for 50 demos)
            self._actions = [data[d][schema.ACTIONS][()].astype(np.float32) for d in self.demo_keys]
            self._lowdim = {
                m: [data[d][schema.OBS][m][()].astype(np.float32) for d in self.demo_keys] for m in lowdim
            }
            # steps of a deliberate mistake (collect --recovery), read only when windows skip them;
            # None for a demo without any (it has no such dataset)
            deliberate = [
                data[d][schema.DELIBERATE][()].astype(np.int64)
                if skip_deliberate and schema.DELIBERATE in data[d]
                else None
                for d in self.demo_keys
            ]
            self._primitive = []
            for d, n in zip(self.demo_keys, self.lengths, strict=True):
                if schema.PRIMITIVE in data[d]:
                    self._primitive.append(data[d][schema.PRIMITIVE][()].astype(np.int64))
                else:  # a robomimic file without labels: -1 = unknown
                    self._primitive.append(np.full(int(n), -1, dtype=np.int64))
            image_bytes = sum(
                int(self.lengths.sum()) * int(np.prod(self.shape_meta[m])) for m in self.image_modalities
            )
            if images_in_memory is None:
                images_in_memory = image_bytes <= IMAGE_MEMORY_BUDGET
            # {modality: one uint8 array per demo}; empty = read per item from the file
            self._images: dict[str, list[np.ndarray]] = {}
            if images_in_memory:
                self._images = {
                    m: [data[d][schema.OBS][m][()] for d in self.demo_keys] for m in self.image_modalities
                }

        if labels is not None:
            self._label = []
            for d, n in zip(self.demo_keys, self.lengths, strict=True):
                if d not in labels:
                    raise UserError(
                        f"labels have no entry for {d}; the label file must cover every demo of the mask"
                    )
                lab = np.asarray(labels[d]).astype(np.int64).reshape(-1)
                if lab.shape[0] != n:
                    raise UserError(f"labels[{d!r}] has {lab.shape[0]} steps but the demo has {n}")
                self._label.append(lab)
        else:
            self._label = self._primitive

        keep_demo, keep_t = [], []
        for i, n in enumerate(self.lengths):
            ok = np.ones(int(n), dtype=bool)
            if end_margin:
                ok[max(0, int(n) - int(end_margin)) :] = False
            if deliberate[i] is not None:
                # no window whose first skip_deliberate actions include a step of the deliberate mistake
                k = int(skip_deliberate)
                ok &= np.convolve(deliberate[i], np.ones(k, dtype=np.int64))[k - 1 : k - 1 + int(n)] == 0
            if primitives is not None:
                ok &= np.isin(self._primitive[i], np.asarray(list(primitives), dtype=np.int64))
            if label_subset is not None:
                ok &= np.isin(self._label[i], np.asarray(list(label_subset), dtype=np.int64))
            ts = np.flatnonzero(ok)
            keep_demo.append(np.full(ts.shape[0], i, dtype=np.int64))
            keep_t.append(ts.astype(np.int64))
        self._index_demo = np.concatenate(keep_demo)
        self._index_t = np.concatenate(keep_t)

    # ---- torch Dataset -----------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._index_demo.shape[0])

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if idx < 0:
            idx += len(self)
        if not 0 <= idx < len(self):
            raise IndexError(f"window {idx} out of range for {len(self)} windows")
        i, t = int(self._index_demo[idx]), int(self._index_t[idx])
        n = int(self.lengths[i])
        obs_idx = np.clip(np.arange(t - self.obs_steps + 1, t + 1), 0, n - 1)
        act_idx = np.clip(np.arange(t - self.obs_steps + 1, t - self.obs_steps + 1 + self.horizon), 0, n - 1)
        obs: dict[str, torch.Tensor] = {}
        for m in self.modalities:
            if m in self.image_modalities:
                obs[m] = torch.from_numpy(self._read_frames(i, m, obs_idx))
            else:
                obs[m] = torch.from_numpy(self._lowdim[m][i][obs_idx])
        return {
            "obs": obs,
            ACTION_KEY: torch.from_numpy(self._actions[i][act_idx]),
            "primitive": torch.tensor(self._primitive[i][t], dtype=torch.int64),
            "label": torch.tensor(self._label[i][t], dtype=torch.int64),
            "demo_index": torch.tensor(i, dtype=torch.int64),
            "t": torch.tensor(t, dtype=torch.int64),
        }

    def _read_frames(self, i: int, key: str, idx: np.ndarray) -> np.ndarray:
        # read the contiguous in-range block once, then repeat rows for the padding
        if key in self._images:
            return self._images[key][i][idx]
        lo, hi = int(idx.min()), int(idx.max()) + 1
        block = self._dataset(i, key)[lo:hi]
        return np.ascontiguousarray(block[idx - lo])

    def _dataset(self, i: int, key: str) -> h5py.Dataset:
        # one file handle per process (a handle inherited through fork must not be shared); dataset
        # handles are cached because h5py path look-ups cost more than reading a small chunk
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r", locking="best-effort")
            self._pid = os.getpid()
            self._handles: dict[tuple[int, str], h5py.Dataset] = {}
        handle = self._handles.get((i, key))
        if handle is None:
            handle = self._file[schema.DATA][self.demo_keys[i]][schema.OBS][key]
            self._handles[(i, key)] = handle
        return handle

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_file"] = None
        state["_pid"] = None
        state.pop("_handles", None)
        return state

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
            self._handles = {}

    # ---- metadata ----------------------------------------------------------------------------
    @property
    def steps(self) -> np.ndarray:
        """(len, 2) int64 (demo_index, t) of every window, in item order."""
        return np.stack([self._index_demo, self._index_t], axis=1)

    def stats(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension (min, max) over all frames of the selected demos (not only the kept steps).

        ``key``: an obs modality (any stored obs key) or ``"action"``; shapes are the per-step shape.
        """
        if key == ACTION_KEY:
            arrays = self._actions
        elif key in self._lowdim:
            arrays = self._lowdim[key]
        else:
            with open_demo_file(self.path) as f:
                data = f[schema.DATA]
                if f"{schema.OBS}/{key}" not in data[self.demo_keys[0]]:
                    raise UserError(f"stats: {key!r} is not an obs key of {self.path} nor 'action'")
                lo = hi = None
                for d in self.demo_keys:
                    arr = data[d][schema.OBS][key][()]
                    amin, amax = arr.min(axis=0), arr.max(axis=0)
                    lo = amin if lo is None else np.minimum(lo, amin)
                    hi = amax if hi is None else np.maximum(hi, amax)
                return lo, hi  # type: ignore[return-value]
        cat = np.concatenate(arrays, axis=0)
        return cat.min(axis=0), cat.max(axis=0)

    def window_labels(self) -> np.ndarray:
        """(len,) int64 label (external or primitive; -1 unknown) at step t of every window, in item order."""
        if not len(self):
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(self._label)[
            np.cumsum(np.r_[0, self.lengths[:-1]])[self._index_demo] + self._index_t
        ]

    def demo_labels(self, demo_index: int) -> np.ndarray:
        """(N,) int64 labels (external or primitive) of one selected demo."""
        return self._label[demo_index]
