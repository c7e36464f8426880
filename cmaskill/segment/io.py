"""HDF5 files of the analysis stage: the attention file (``cmaskill attend``) and the segment-label
file (``cmaskill segment``), both keyed to the demo file they were derived from.

Attention file (``attention.h5``)::

    attrs: format="cmaskill-attention", format_version, source (demo file path), source_fingerprint,
           env_args (JSON), policy, modalities (JSON), obs_steps, token_modalities (JSON),
           token_steps (JSON), primitive_names (JSON), importance (text: how importance is derived),
           summary (JSON: attention statistics)
    demos/<demo_name>/
        attention            (T, L, L) float32  last-layer head-averaged softmax(QK^T/sqrt(d)), rows = queries
        token_importance     (T, L)    float32  attention each token receives, mean over queries (sums to 1)
        modality_importance  (T, M)    float32  token importance summed over obs steps per modality
        step_importance      (T, To)   float32  token importance summed over modalities per obs step
        embedding            (T, L*D)  float32  CMA output tokens, flattened token-major
        primitive            (T,)      int64    expert label copied from the demo file (for scoring)
        proprio              (T, 16)   float32  raw proprioception at step t (the baseline feature)

Segment-label file (``segments.h5``)::

    attrs: format="cmaskill-segments", source (demo file path), source_fingerprint, attention, method,
           k, features, label_names (JSON), matched_primitives (JSON, Hungarian match), metrics (JSON)
    labels/<demo_name>  (T,) int64 in 0..k-1

``source_fingerprint`` hashes the demo names, their lengths and the env args of the demo file, so a
file derived from another dataset is refused even when paths coincide.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from cmaskill.errors import UserError

ATTENTION_FORMAT = "cmaskill-attention"
SEGMENTS_FORMAT = "cmaskill-segments"
FORMAT_VERSION = 1

ATTENTION_FIELDS: tuple[str, ...] = (
    "attention",
    "token_importance",
    "modality_importance",
    "step_importance",
    "embedding",
    "primitive",
    "proprio",
)


def _attr(f: h5py.File | h5py.Group, key: str, default: object = None) -> object:
    v = f.attrs.get(key, default)
    return v.decode() if isinstance(v, bytes) else v


def _open(path: str | Path, what: str) -> h5py.File:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} {str(path)!r} does not exist")
    try:
        return h5py.File(p, "r")
    except OSError:
        raise UserError(f"{what} {str(path)!r} is not an HDF5 file") from None


def dataset_fingerprint(data_path: str | Path) -> str:
    """sha1 over the demo names, their ``num_samples`` and the ``env_args`` of a demo file."""
    with _open(data_path, "demo file") as f:
        if "data" not in f:
            raise UserError(f"{data_path} has no 'data' group; not a demo file from `cmaskill collect`")
        data = f["data"]
        demos = sorted(
            (str(k), int(data[k].attrs.get("num_samples", len(data[k]["actions"])))) for k in data.keys()
        )
        env_args = _attr(data, "env_args", "")
    return hashlib.sha1(json.dumps([demos, env_args]).encode()).hexdigest()


def check_same_dataset(attrs_fingerprint: str | None, data_path: str | Path, what: str) -> None:
    """UserError when a derived file (fingerprint from its attrs) was not made from ``data_path``."""
    if attrs_fingerprint is None:
        raise UserError(f"{what} records no source fingerprint; cannot check it against {data_path}")
    if attrs_fingerprint != dataset_fingerprint(data_path):
        raise UserError(
            f"{what} was made from another dataset than {data_path}; re-run `cmaskill attend` on that file"
        )


def _atomic_path(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


# ---- segment-label file -------------------------------------------------------------------------


def save_labels(
    path: str | Path,
    labels: Mapping[str, np.ndarray],
    *,
    source: str,
    source_fingerprint: str | None,
    method: str,
    k: int,
    features: str,
    attention: str = "",
    extra: Mapping[str, object] | None = None,
) -> Path:
    """Write a segment-label file (crash-safe: written aside, then renamed over ``path``).

    labels: demo name -> (T,) int labels in 0..k-1. ``extra`` values are stored as JSON attrs.
    """
    path = Path(path)
    tmp = _atomic_path(path)
    with h5py.File(tmp, "w") as f:
        f.attrs.update(
            {
                "format": SEGMENTS_FORMAT,
                "format_version": FORMAT_VERSION,
                "source": str(source),
                "source_fingerprint": source_fingerprint or "",
                "attention": str(attention),
                "method": method,
                "k": int(k),
                "features": features,
                "label_names": json.dumps([f"skill{i}" for i in range(k)]),
            }
        )
        for key, value in (extra or {}).items():
            f.attrs[key] = json.dumps(value)
        g = f.create_group("labels")
        for demo, lab in labels.items():
            lab = np.asarray(lab, dtype=np.int64)
            if lab.ndim != 1 or (len(lab) and (lab.min() < 0 or lab.max() >= k)):
                raise ValueError(f"labels of {demo} must be 1-D ints in 0..{k - 1}")
            g.create_dataset(demo, data=lab)
    os.replace(tmp, path)
    return path


def load_labels(path: str | Path, data_path: str | Path | None = None) -> dict[str, np.ndarray]:
    """Read a segment-label file: demo name -> (T,) int64 labels.

    With ``data_path``, refuses (UserError) labels derived from another dataset.
    """
    with _open(path, "segment-label file") as f:
        if "labels" not in f:
            raise UserError(f"{path} has no 'labels' group; not a segment-label file from `cmaskill segment`")
        out = {str(d): f["labels"][d][()].astype(np.int64) for d in f["labels"]}
        fingerprint = _attr(f, "source_fingerprint") or None
    if data_path is not None:
        check_same_dataset(fingerprint, data_path, f"segment-label file {path}")  # type: ignore[arg-type]
    return out


def labels_info(path: str | Path) -> dict[str, object]:
    """The attrs of a segment-label file (JSON attrs decoded)."""
    with _open(path, "segment-label file") as f:
        return {k: _maybe_json(_attr(f, k)) for k in f.attrs}


def _maybe_json(v: object) -> object:
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v.item() if isinstance(v, np.generic) else v


# ---- attention file -----------------------------------------------------------------------------


@dataclass
class AttentionFile:
    """Contents of an attention file: ``meta`` (decoded attrs) and per-demo arrays.

    arrays[field][demo] with the shapes listed in the module docstring.
    """

    path: str
    meta: dict[str, object]
    demos: list[str]
    arrays: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def get(self, name: str) -> list[np.ndarray]:
        """Per-demo arrays of field ``name`` in ``demos`` order."""
        return [self.arrays[name][d] for d in self.demos]

    @property
    def modalities(self) -> list[str]:
        return list(self.meta["modalities"])  # type: ignore[arg-type]


class AttentionWriter:
    """Write an attention file demo by demo; ``close`` renames it into place (crash-safe)."""

    def __init__(self, path: str | Path, meta: Mapping[str, object]) -> None:
        self.path = Path(path)
        self._tmp = _atomic_path(self.path)
        self._f = h5py.File(self._tmp, "w")
        self._f.attrs["format"] = ATTENTION_FORMAT
        self._f.attrs["format_version"] = FORMAT_VERSION
        for key, value in meta.items():
            self._f.attrs[key] = value if isinstance(value, str | int | float) else json.dumps(value)
        self._demos = self._f.create_group("demos")

    def add(self, demo: str, arrays: Mapping[str, np.ndarray]) -> None:
        g = self._demos.create_group(demo)
        for name, arr in arrays.items():
            arr = np.asarray(arr)
            big = arr.ndim >= 2 and arr.nbytes > 1 << 20
            g.create_dataset(
                name, data=arr, compression="gzip" if big else None, compression_opts=1 if big else None
            )

    def set_attr(self, key: str, value: object) -> None:
        self._f.attrs[key] = value if isinstance(value, str | int | float) else json.dumps(value)

    def close(self) -> Path:
        self._f.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._f.close()
        self._tmp.unlink(missing_ok=True)


def read_attention(
    path: str | Path,
    fields: Sequence[str] = ATTENTION_FIELDS,
    data_path: str | Path | None = None,
    demos: Sequence[str] | None = None,
) -> AttentionFile:
    """Read an attention file (only ``fields``; the embedding is the large one).

    With ``data_path``, refuses (UserError) a file derived from another dataset.
    """
    with _open(path, "attention file") as f:
        if _attr(f, "format") != ATTENTION_FORMAT or "demos" not in f:
            raise UserError(f"{path} is not an attention file from `cmaskill attend`")
        meta = {k: _maybe_json(_attr(f, k)) for k in f.attrs}
        names = list(meta.get("demos") or sorted(f["demos"].keys()))  # type: ignore[arg-type]
        if demos is not None:
            unknown = [d for d in demos if d not in f["demos"]]
            if unknown:
                raise UserError(f"demos {unknown} are not in attention file {path}")
            names = list(demos)
        arrays: dict[str, dict[str, np.ndarray]] = {}
        for name in fields:
            arrays[name] = {}
            for d in names:
                if name in f["demos"][d]:
                    arrays[name][d] = f["demos"][d][name][()]
            if not arrays[name]:
                del arrays[name]
    if data_path is not None:
        check_same_dataset(meta.get("source_fingerprint") or None, data_path, f"attention file {path}")  # type: ignore[arg-type]
    return AttentionFile(str(path), meta, names, arrays)
