"""What a training checkpoint holds beside the weights and the optimiser so that ``--resume`` continues
the same run, bit for bit on the same machine: every random generator's state and the data order's
position.

- ``capture_rng`` / ``restore_rng``: torch's CPU generator (and the CUDA device's), numpy's and
  python's global generators. Tensors go to safetensors, the rest to JSON (``rng_to_files``): no pickle.
- ``BatchStream``: endless training batches, epoch after epoch, that can say where it is (epoch,
  batches taken in it, the sampler generator's state at the epoch's start) and start again there,
  mid-epoch included.
- ``ItemSeeded``: with DataLoader workers, each item is made under generators seeded from its place in
  the run (seed, epoch, position), so what an item draws does not depend on which worker made it or
  on what that worker made before: a resumed run's workers draw what the uninterrupted run's drew.
"""

from __future__ import annotations

import random
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

# ---- global generators ----------------------------------------------------------------------------


def capture_rng(device: torch.device) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The states of torch's (CPU, and ``device``'s when CUDA), numpy's and python's global generators
    as (tensors, JSON-able dict)."""
    tensors = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        tensors["cuda"] = torch.cuda.get_rng_state(device)
    kind, key, pos, has_gauss, cached = np.random.get_state()
    tensors["numpy_key"] = torch.from_numpy(key.astype(np.int64))
    version, words, gauss_next = random.getstate()
    doc = {
        "numpy": {
            "kind": kind,
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": version, "state": list(words), "gauss_next": gauss_next},
    }
    return tensors, doc


def restore_rng(tensors: Mapping[str, torch.Tensor], doc: Mapping[str, Any], device: torch.device) -> None:
    """Set the global generators to a ``capture_rng`` result."""
    torch.set_rng_state(tensors["torch"])
    if device.type == "cuda" and "cuda" in tensors:
        torch.cuda.set_rng_state(tensors["cuda"], device)
    npd = doc["numpy"]
    key = tensors["numpy_key"].numpy().astype(np.uint32)
    np.random.set_state((npd["kind"], key, npd["pos"], npd["has_gauss"], npd["cached_gaussian"]))
    py = doc["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss_next"]))


def seed_rng(seed: int) -> None:
    """Seed torch's, numpy's and python's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


# ---- data order -----------------------------------------------------------------------------------


class EpochSampler(Sampler):
    """The indices of ``base`` for one epoch at a time, the first ``skip`` left out (a resumed epoch).

    ``set_epoch`` passes the epoch on to a base that draws per epoch (DistributedSampler,
    WeightedWindowSampler). With ``tag`` each index comes as ``(epoch, position, index)`` for
    ``ItemSeeded``. Skipped indices are still drawn, so the base's generator advances as in a full epoch.
    """

    def __init__(self, base: Sampler, tag: bool = False) -> None:
        self.base, self.tag = base, tag
        self.epoch, self.skip = 0, 0

    @property
    def generator(self) -> torch.Generator | None:
        """The generator the base draws each epoch from (RandomSampler's), if it keeps one."""
        return getattr(self.base, "generator", None)

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = int(epoch), int(skip)
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(self.epoch)

    def __iter__(self) -> Iterator[Any]:
        for position, index in enumerate(self.base):
            if position >= self.skip:
                yield (self.epoch, position, index) if self.tag else index

    def __len__(self) -> int:
        return len(self.base)


class ItemSeeded(Dataset):
    """``base`` indexed by ``(epoch, position, index)``: in a DataLoader worker, torch, numpy and python
    are seeded from (seed, epoch, position) before the item is made. In the main process nothing is
    seeded (the training's own generators stay untouched)."""

    def __init__(self, base: Dataset, seed: int) -> None:
        self.base, self.seed = base, int(seed)

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int, int]) -> Any:
        epoch, position, index = key
        if torch.utils.data.get_worker_info() is not None:
            words = np.random.SeedSequence([self.seed % 2**32, epoch, position]).generate_state(2)
            seed = int(words[0]) | int(words[1]) << 32
            torch.manual_seed(seed)
            np.random.seed(words)
            random.seed(seed)
        return self.base[index]


class BatchStream:
    """Endless batches of ``loader`` (whose sampler is ``sampler``), epoch after epoch, resumable.

    ``position()`` says where the stream is: the epoch, the batches taken from it, and the sampler
    generator's state at the epoch's start; ``resume(...)`` starts a new stream there.
    """

    def __init__(self, loader: DataLoader, sampler: EpochSampler, batch_size: int, epoch: int = 0) -> None:
        self.loader, self.sampler, self.batch_size = loader, sampler, int(batch_size)
        self.epoch, self.taken = int(epoch), 0
        self.epoch_start: torch.Tensor | None = None
        self._batches: Iterator[Any] | None = None

    def __iter__(self) -> BatchStream:
        return self

    def __next__(self) -> Any:
        while True:
            if self._batches is None:
                self._begin_epoch()
            try:
                batch = next(self._batches)  # type: ignore[arg-type]
            except StopIteration:
                self._batches, self.epoch, self.taken = None, self.epoch + 1, 0
                continue
            self.taken += 1
            return batch

    def _begin_epoch(self) -> None:
        gen = self.sampler.generator
        # the previous epoch's indices are all drawn by now (its iterator ran to StopIteration)
        self.epoch_start = gen.get_state() if gen is not None else None
        self.sampler.set_epoch(self.epoch, skip=self.taken * self.batch_size)
        self._batches = iter(self.loader)

    def position(self) -> tuple[dict[str, int], dict[str, torch.Tensor]]:
        """(JSON-able position, tensors): what ``resume`` needs to continue from here."""
        tensors = {"sampler": self.epoch_start} if self.epoch_start is not None else {}
        return {"epoch": self.epoch, "batches_taken": self.taken}, tensors

    def resume(self, doc: Mapping[str, int], tensors: Mapping[str, torch.Tensor]) -> None:
        """Continue at a ``position()``, starting its epoch now.

        Starting it now matters: iterating a DataLoader draws a base seed from torch's global
        generator (at every epoch's start without workers, at the first with persistent workers), and
        in the saved run the draw for the epoch in progress came before the position was saved. So
        the caller restores the global generators after this call.
        """
        self.epoch, self.taken = int(doc["epoch"]), int(doc["batches_taken"])
        gen = self.sampler.generator
        if gen is not None and "sampler" in tensors:
            gen.set_state(tensors["sampler"])
        self._begin_epoch()
