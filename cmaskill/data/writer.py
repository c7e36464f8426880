"""Crash-safe, append-only writer of robomimic-layout demo files.

Why this is safe against SIGKILL at any moment:
* the file uses HDF5's "none" file-space strategy, so space freed by an update is never reused and
  nothing the last committed state points to is overwritten;
* a demo is written into an *anonymous* group (unreachable from the root), so while its arrays stream
  to disk no object of the committed state is touched - a kill there leaves unreferenced bytes only;
* the demo is then linked as ``data/demo_<i>``, the masks and totals are updated and the file is
  flushed and fsynced (the commit: a few kB of metadata, milliseconds);
* superblock version 2 (no "file open for write" flag), so a killed file opens with a plain
  ``h5py.File(path, "r")`` and needs no h5clear.
The one window left is a kill *during* that final flush (HDF5 has no journal); a commit torn after the
link but before the totals/masks are written is repaired by :meth:`DemoWriter.append_to` (resume).
tests/test_collect_crash.py kills collect at random moments and checks every finished demo survives.
A new file is built at ``<path>.tmp`` and moved onto ``path`` (atomic rename) only once it holds a
committed demo, so an existing good file is never damaged by a run that fails early.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cmaskill.data import schema
from cmaskill.data.episode import Episode
from cmaskill.errors import UserError
from cmaskill_sim import names

IMAGE_COMPRESSION = "gzip"
# level 3: much faster writes than gzip's default 6 for slightly larger files, at the same reading speed
# (benchmarks/bench_data.py measures write speed and bytes per demo)
IMAGE_COMPRESSION_LEVEL = 3


def split_masks(
    demo_names: Sequence[str], seed: int, valid_fraction: float = schema.VALID_FRACTION
) -> dict[str, list[str]]:
    """Train/valid split by demo: ``max(1, round(fraction * k))`` valid demos (none if k < 2), seeded.

    A pure function of (names, seed), so a resumed file ends with the same masks as an uninterrupted one.
    """
    k = len(demo_names)
    n_valid = 0 if k < 2 else max(1, round(valid_fraction * k))
    rng = np.random.default_rng([int(seed), 0x5EED])
    valid_idx = set(rng.permutation(k)[:n_valid].tolist())
    valid = [d for i, d in enumerate(demo_names) if i in valid_idx]
    train = [d for i, d in enumerate(demo_names) if i not in valid_idx]
    return {schema.TRAIN: train, schema.VALID: valid}


def tmp_path_for(path: Path) -> Path:
    """Where a new file is built before it is moved onto ``path``."""
    return path.with_name(path.name + ".tmp")


def _open_for_write(path: Path, mode: str) -> h5py.File:
    try:
        if mode == "w":
            return h5py.File(
                path, "w", fs_strategy="none", libver=("earliest", "v110"), locking="best-effort"
            )
        return h5py.File(path, mode, locking="best-effort")
    except BlockingIOError as exc:  # HDF5 file lock held by another writer
        raise UserError(
            f"{path} is open for writing in another process; wait for it or use another --out"
        ) from exc
    except OSError as exc:
        if "lock" in str(exc).lower():
            raise UserError(f"{path} is open in another process; wait for it or use another --out") from exc
        raise UserError(f"cannot open {path} for writing ({exc}); choose a writable --out") from exc


class DemoWriter:
    """Appends episodes as ``data/demo_<i>``; every :meth:`append` is a durable commit.

    Use :meth:`create` for a new file or :meth:`append_to` to continue one; always :meth:`close`.
    """

    def __init__(self, f: h5py.File, path: Path, publish_to: Path | None) -> None:
        self._f = f
        self._path = path  # where the open file currently lives
        self._publish_to = publish_to  # final path while still building at <path>.tmp
        data = f[schema.DATA]
        self._demos = schema.sorted_demo_names(data.keys())
        self._samples = int(data.attrs.get(schema.TOTAL, 0))
        self._success = [bool(data[d].attrs.get(schema.DEMO_SUCCESS, True)) for d in self._demos]
        settings = json.loads(data.attrs.get(schema.COLLECT_SETTINGS, "{}"))
        self._split_seed = int(settings.get("seed", 0))
        self._attempts = int(data.attrs.get(schema.ATTEMPTS, len(self._demos)))
        self._failures = int(data.attrs.get(schema.FAILURES, 0))

    # ---- opening ------------------------------------------------------------------------------
    @classmethod
    def create(
        cls, path: str | Path, env_args: dict[str, Any], collect_settings: dict[str, Any]
    ) -> DemoWriter:
        """Start a new file for ``path`` (built at ``<path>.tmp``; an existing ``path`` is replaced only
        once a demo is committed or :meth:`close` publishes)."""
        final = Path(path)
        tmp = tmp_path_for(final)
        if tmp.exists():
            tmp.unlink()  # leftover of a run killed before its first commit
        f = _open_for_write(tmp, "w")
        data = f.create_group(schema.DATA)
        f.create_group(schema.MASK)
        data.attrs[schema.TOTAL] = 0
        data.attrs[schema.ENV_ARGS] = json.dumps(env_args, sort_keys=True)
        data.attrs[schema.FORMAT_VERSION_ATTR] = schema.FORMAT_VERSION
        data.attrs[schema.ATTEMPTS] = 0
        data.attrs[schema.FAILURES] = 0
        data.attrs[schema.PRIMITIVE_NAMES] = json.dumps(list(names.PRIMITIVES))
        data.attrs[schema.COLLECT_SETTINGS] = json.dumps(collect_settings, sort_keys=True)
        data.attrs[schema.ACTION_UNITS] = schema.ACTION_UNITS_NOTE
        writer = cls(f, tmp, final)
        writer._write_masks()
        writer._sync()
        return writer

    @classmethod
    def append_to(cls, path: str | Path) -> DemoWriter:
        """Continue an existing file written by this writer (its settings are checked by the caller)."""
        p = Path(path)
        f = _open_for_write(p, "a")
        if schema.DATA not in f:
            f.close()
            raise UserError(f"{p} has no '{schema.DATA}' group; it is not a demo file - use --overwrite")
        writer = cls(f, p, None)
        writer._repair()
        return writer

    def _repair(self) -> None:
        """Make totals, counters and masks agree with the linked demos (they can lag behind if a run
        died inside a commit, after the link and before the flush); writes only if something differs."""
        data = self._f[schema.DATA]
        samples = sum(int(data[d].attrs[schema.NUM_SAMPLES]) for d in self._demos)
        attempts = max(
            [self._attempts] + [int(data[d].attrs.get(schema.DEMO_ATTEMPT, -1)) + 1 for d in self._demos]
        )
        failures = max(self._failures, self._success.count(False))
        masks = self._f.get(schema.MASK)
        stored = {k: [m.decode() for m in ds[()]] for k, ds in masks.items()} if masks is not None else None
        if (samples, attempts, failures) == (
            self._samples,
            self._attempts,
            self._failures,
        ) and stored == self._masks():
            return
        self._samples, self._attempts, self._failures = samples, attempts, failures
        data.attrs[schema.TOTAL] = samples
        data.attrs[schema.ATTEMPTS] = attempts
        data.attrs[schema.FAILURES] = failures
        self._write_masks()
        self._sync()

    # ---- state --------------------------------------------------------------------------------
    @property
    def num_demos(self) -> int:
        """Demos committed so far (successful and, if kept, failed)."""
        return len(self._demos)

    @property
    def num_success(self) -> int:
        return sum(self._success)

    @property
    def attempts(self) -> int:
        return self._attempts

    @property
    def failures(self) -> int:
        return self._failures

    @property
    def total_samples(self) -> int:
        return self._samples

    @property
    def path(self) -> Path:
        return self._publish_to or self._path

    def settings(self) -> dict[str, Any]:
        return json.loads(self._f[schema.DATA].attrs.get(schema.COLLECT_SETTINGS, "{}"))

    # ---- writing ------------------------------------------------------------------------------
    def append(self, episode: Episode, attempt: int) -> str:
        """Write ``episode`` as the next demo and commit it (returns its name)."""
        episode.validate()
        grp = h5py.Group(h5py.h5g.create(self._f.id, None))  # anonymous until committed
        obs = grp.create_group(schema.OBS)
        ordered = [k for k in schema.OBS_KEYS if k in episode.obs] + sorted(
            set(episode.obs) - set(schema.OBS_KEYS)
        )
        for key in ordered:
            arr = np.ascontiguousarray(episode.obs[key])
            if arr.dtype == np.uint8 and arr.ndim == 4:  # images: one chunk per frame, random access
                obs.create_dataset(
                    key,
                    data=arr,
                    chunks=(1, *arr.shape[1:]),
                    compression=IMAGE_COMPRESSION,
                    compression_opts=IMAGE_COMPRESSION_LEVEL,
                )
            else:
                obs.create_dataset(key, data=arr.astype(np.float32, copy=False))
        grp.create_dataset(schema.ACTIONS, data=episode.actions.astype(np.float32, copy=False))
        grp.create_dataset(schema.REWARDS, data=episode.rewards.astype(np.float32, copy=False))
        grp.create_dataset(schema.DONES, data=episode.dones.astype(np.uint8, copy=False))
        grp.create_dataset(
            schema.STATES,
            data=episode.states.astype(np.float64, copy=False),
            compression="gzip",
            compression_opts=1,
        )
        prim = grp.create_dataset(schema.PRIMITIVE, data=episode.primitive.astype(np.int64, copy=False))
        prim.attrs["names"] = json.dumps(list(names.PRIMITIVES))
        if episode.deliberate is not None:
            grp.create_dataset(schema.DELIBERATE, data=episode.deliberate.astype(np.uint8, copy=False))
        grp.attrs[schema.NUM_SAMPLES] = episode.num_samples
        grp.attrs[schema.DEMO_SEED] = int(episode.seed)
        grp.attrs[schema.DEMO_ATTEMPT] = int(attempt)
        grp.attrs[schema.DEMO_SUCCESS] = bool(episode.success)
        if episode.source is not None:
            grp.attrs[schema.DEMO_SOURCE] = str(episode.source)
        if episode.info:
            grp.attrs["info"] = json.dumps(episode.info, sort_keys=True, default=str)

        # ---- commit: link, totals, masks, flush + fsync ----
        name = schema.demo_name(self.num_demos)
        data = self._f[schema.DATA]
        data[name] = grp
        self._demos.append(name)
        self._success.append(bool(episode.success))
        self._samples += episode.num_samples
        data.attrs[schema.TOTAL] = self._samples
        self._count_attempt(attempt, episode.success)
        self._write_masks()
        self._sync()
        self._publish()
        return name

    def record_failure(self, attempt: int) -> None:
        """Count a failed attempt that is not kept (so resume continues after it)."""
        self._count_attempt(attempt, False)
        self._sync()

    def _count_attempt(self, attempt: int, success: bool) -> None:
        self._attempts = max(self._attempts, attempt + 1)
        self._failures += 0 if success else 1
        data = self._f[schema.DATA]
        data.attrs[schema.ATTEMPTS] = self._attempts
        data.attrs[schema.FAILURES] = self._failures

    def _masks(self) -> dict[str, list[str]]:
        good = [d for d, ok in zip(self._demos, self._success, strict=True) if ok]
        masks = split_masks(good, self._split_seed)
        failed = [d for d, ok in zip(self._demos, self._success, strict=True) if not ok]
        if failed:
            masks[schema.FAILED] = failed
        return masks

    def _write_masks(self) -> None:
        masks = self._masks()
        if schema.MASK not in self._f:
            self._f.create_group(schema.MASK)
        mask = self._f[schema.MASK]
        for key in list(mask.keys()):
            del mask[key]
        for key, demo_names in masks.items():
            mask.create_dataset(key, data=np.array(demo_names, dtype="S"))

    def _sync(self) -> None:
        self._f.flush()
        try:
            os.fsync(self._f.id.get_vfd_handle())  # durable on power loss too, not only on SIGKILL
        except (OSError, ValueError, TypeError):
            pass

    def _publish(self) -> None:
        if self._publish_to is not None:
            os.replace(self._path, self._publish_to)  # the open handle follows the inode
            self._path, self._publish_to = self._publish_to, None

    def close(self, publish: bool = True) -> Path | None:
        """Close the file. ``publish``: move a still-unpublished new file onto its final path (else it is
        deleted). Returns the path of the file kept, or None."""
        if not self._f.id.valid:
            return self.path
        self._sync()
        self._f.close()
        if self._publish_to is None:
            return self._path
        if publish:
            self._publish()
            return self._path
        self._path.unlink(missing_ok=True)
        return None

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        self.close(publish=exc_type is None)
