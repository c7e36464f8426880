"""Skill labels for train-skills: the expert's primitives from the demo file, or the per-step
segment labels of ``cmaskill segment`` — checked against the demo file (same demos, same lengths).

Also the few read-only views of a robomimic-layout demo file that the skills code needs (demo names,
lengths, masks, low-dimensional arrays) so it does not depend on the dataset reader for them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from cmaskill.data import files, schema
from cmaskill.errors import UserError
from cmaskill.segment.io import check_same_dataset, labels_info, load_labels
from cmaskill_sim import names

EXPERT = "expert"


def open_demo_file(path: str | Path) -> h5py.File:
    """Open a demo file read-only (the data package's checks: exists, HDF5, has ``data``)."""
    return files.open_demo_file(path)


def demo_names(f: h5py.File) -> list[str]:
    """Demo group names sorted by their integer suffix (demo_2 before demo_10)."""
    return schema.sorted_demo_names(k for k in f["data"] if k.startswith(schema.DEMO_PREFIX))


def demo_lengths(f: h5py.File) -> dict[str, int]:
    return {d: int(f["data"][d]["actions"].shape[0]) for d in demo_names(f)}


def mask(f: h5py.File, which: str) -> list[str]:
    """Demo names in ``mask/<which>`` (all demos when the file has no such mask)."""
    if "mask" not in f or which not in f["mask"]:
        return demo_names(f)
    return files.mask_demos(f, which)


def read_arrays(f: h5py.File, demo: str, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """{key: (T, ...)} observation arrays of one demo; a missing key is a UserError listing those present."""
    obs = f["data"][demo]["obs"]
    missing = [k for k in keys if k not in obs]
    if missing:
        raise UserError(f"{demo} lacks observation keys {missing}; the file has {sorted(obs)}")
    return {k: obs[k][()] for k in keys}


@dataclass
class SkillLabels:
    """Per-step skill ids for every demo, with the skills' names and where they came from."""

    labels: dict[str, np.ndarray]
    skill_names: list[str]
    source: str  # "expert" or the segment-label file path
    method: str | None = None

    @property
    def k(self) -> int:
        return len(self.skill_names)

    @property
    def is_expert(self) -> bool:
        return self.source == EXPERT


def expert_labels(f: h5py.File) -> SkillLabels:
    """The expert's primitive labels stored in the demo file (``data/demo_i/primitive``)."""
    raw = f["data"].attrs.get("primitive_names")
    skill_names = list(json.loads(raw)) if raw is not None else list(names.PRIMITIVES)
    labels = {}
    for d in demo_names(f):
        if "primitive" not in f["data"][d]:
            raise UserError(
                f"{d} has no 'primitive' labels; use --labels segments.h5 from `cmaskill segment`"
            )
        labels[d] = f["data"][d]["primitive"][()].astype(np.int64)
    return SkillLabels(labels, skill_names, EXPERT)


def _read_segment_file(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Labels and attrs through the segmentation package's reader (it validates its own format)."""
    raw = {d: np.asarray(v).astype(np.int64) for d, v in load_labels(str(path)).items()}
    return raw, labels_info(str(path))


def segment_labels(path: str | Path, f: h5py.File) -> SkillLabels:
    """Segment labels from ``cmaskill segment``; they must cover exactly the demo file's demos and
    lengths (labels of another dataset are refused)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"--labels {path!r}: not 'expert' and no such file")
    raw, attrs = _read_segment_file(p)
    lengths = demo_lengths(f)
    missing = [d for d in lengths if d not in raw]
    extra = [d for d in raw if d not in lengths]
    if missing or extra:
        raise UserError(
            f"labels in {p} do not match the demos of {f.filename}: "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unknown {extra[:5]}{'...' if len(extra) > 5 else ''}"
        )
    for d, n in lengths.items():
        if raw[d].shape != (n,):
            raise UserError(
                f"labels of {d} in {p} have shape {raw[d].shape} but the demo has {n} steps; "
                "the labels belong to another dataset"
            )
    k_attr = attrs.get("k")
    k = int(k_attr) if k_attr is not None else int(max(int(v.max()) for v in raw.values())) + 1
    lo = min(int(v.min()) for v in raw.values())
    hi = max(int(v.max()) for v in raw.values())
    if lo < 0 or hi >= k:
        raise UserError(f"labels in {p} hold ids {lo}..{hi}, outside 0..{k - 1} (k={k})")
    fingerprint = attrs.get("source_fingerprint")
    if fingerprint:  # demos and lengths agree; the fingerprint also covers the env args
        check_same_dataset(str(fingerprint), f.filename, f"segment-label file {p}")
    names_attr = attrs.get("label_names")
    skill_names = (
        [str(x) for x in names_attr]
        if isinstance(names_attr, list) and len(names_attr) == k
        else [f"skill{i}" for i in range(k)]
    )
    return SkillLabels({d: raw[d] for d in lengths}, skill_names, str(p), attrs.get("method"))


def resolve_labels(labels: str, f: h5py.File) -> SkillLabels:
    """``expert`` or a segment-label file path -> SkillLabels matching the demo file."""
    return expert_labels(f) if labels == EXPERT else segment_labels(labels, f)


def frames_per_skill(labels: Mapping[str, np.ndarray], demos: Sequence[str], k: int) -> list[int]:
    """Number of frames with each skill id over ``demos``."""
    counts = np.zeros(k, dtype=np.int64)
    for d in demos:
        counts += np.bincount(labels[d], minlength=k)[:k]
    return [int(c) for c in counts]
