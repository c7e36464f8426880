"""Frozen R3M features, computed once per frame and cached in HDF5 beside the demo file.

The cache is keyed to the source file (resolved path, size, mtime) and to the weights (hash of the
trunk state dict) and input size, so a changed dataset or checkpoint never reuses stale features.
Layout: ``features/<demo_name>/<camera>`` float32 (N, 512); attrs ``source``, ``source_size``,
``source_mtime_ns``, ``weights_sha256``, ``input_size``, ``complete``. Written to a temporary file and
renamed, so a killed run never leaves a cache that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from cmaskill.data import schema
from cmaskill.models.encoders import R3M_FEATURE_DIM, R3MFeatureExtractor


def _source_identity(data_path: Path) -> dict[str, object]:
    st = data_path.stat()
    return {
        "source": str(data_path.resolve()),
        "source_size": int(st.st_size),
        "source_mtime_ns": int(st.st_mtime_ns),
    }


def cache_path(
    data_path: str | Path, weights_sha256: str, input_size: int | None, cache_dir: str | Path | None = None
) -> Path:
    """Where the cache for (data file, weights, input size) lives: ``<dir>/<stem>.r3m-<key>.h5``."""
    data_path = Path(data_path)
    ident = _source_identity(data_path)
    key = hashlib.sha256(
        json.dumps([ident, weights_sha256, input_size], sort_keys=True).encode()
    ).hexdigest()[:16]
    directory = Path(cache_dir) if cache_dir is not None else data_path.parent
    return directory / f"{data_path.stem}.r3m-{key}.h5"


def _is_valid(
    path: Path, ident: dict[str, object], weights_sha256: str, input_size: int | None, cameras: Sequence[str]
) -> bool:
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            a = f.attrs
            ok = bool(a.get("complete", False)) and a.get("weights_sha256") == weights_sha256
            ok = ok and int(a.get("input_size", -1)) == (-1 if input_size is None else input_size)
            ok = ok and all(a.get(k) == v for k, v in ident.items())
            cams = json.loads(a.get("cameras", "[]"))
            return ok and all(c in cams for c in cameras)
    except OSError:
        return False


@torch.no_grad()
def build_feature_cache(
    data_path: str | Path,
    cameras: Sequence[str],
    extractor: R3MFeatureExtractor,
    weights_sha256: str,
    cache_dir: str | Path | None = None,
    batch_size: int = 64,
    progress: bool = False,
) -> tuple[Path, bool]:
    """Make sure the feature cache exists; returns (path, reused). Computes every frame of every demo."""
    data_path = Path(data_path)
    ident = _source_identity(data_path)
    path = cache_path(data_path, weights_sha256, extractor.input_size, cache_dir)
    if _is_valid(path, ident, weights_sha256, extractor.input_size, cameras):
        return path, True
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    device = next(extractor.parameters()).device
    with h5py.File(data_path, "r", locking=False) as src, h5py.File(tmp, "w") as dst:
        demos = schema.sorted_demo_names(src[schema.DATA].keys())
        bar = None
        if progress:
            total = sum(int(src[schema.DATA][d][schema.ACTIONS].shape[0]) for d in demos) * len(cameras)
            bar = tqdm(total=total, desc="R3M features", unit="frame")
        root = dst.create_group("features")
        for demo in demos:
            group = root.create_group(demo)
            for cam in cameras:
                images = src[schema.DATA][demo][schema.OBS][cam]
                out = np.empty((images.shape[0], R3M_FEATURE_DIM), dtype=np.float32)
                for start in range(0, images.shape[0], batch_size):
                    chunk = torch.from_numpy(np.ascontiguousarray(images[start : start + batch_size])).to(
                        device
                    )
                    out[start : start + len(chunk)] = extractor(chunk).cpu().numpy()
                    if bar is not None:
                        bar.update(len(chunk))
                group.create_dataset(cam, data=out)
        for k, v in ident.items():
            dst.attrs[k] = v
        dst.attrs["weights_sha256"] = weights_sha256
        dst.attrs["input_size"] = -1 if extractor.input_size is None else int(extractor.input_size)
        dst.attrs["cameras"] = json.dumps(list(cameras))
        dst.attrs["complete"] = True
        if bar is not None:
            bar.close()
    os.replace(tmp, path)
    return path, False


def load_feature_cache(path: str | Path, cameras: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
    """{demo_name: {camera: (N, 512) float32}} read fully into memory (about 2 KB per frame per camera)."""
    with h5py.File(path, "r") as f:
        return {demo: {cam: f["features"][demo][cam][()] for cam in cameras} for demo in f["features"]}
