"""`cmaskill merge`: the demos of several collect files in one training file.

The first file is copied as it is (its demo names, its train/valid masks, its attributes); the
successful demos of every later file follow as ``demo_<k>``, k counting on, all in ``mask/train``. The
validation demos are therefore exactly the first file's, so runs trained on the merged file report
validation losses comparable with runs trained on the first file alone (the use: clean demos plus
`collect --takeover` demos). The merged file records where each demo came from and cannot be continued
with `collect --resume`.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cmaskill.data import schema
from cmaskill.data.files import json_attr, mask_demos
from cmaskill.errors import UserError

MERGED_FROM = "merged_from"  # data attr: JSON list of {path, demos, first_demo}


def _env_kwargs(f: h5py.File) -> dict[str, Any]:
    env_args = json_attr(f[schema.DATA].attrs.get(schema.ENV_ARGS, "{}"))
    return dict(env_args.get("env_kwargs") or {}) if isinstance(env_args, dict) else {}


def merge_demo_files(inputs: Sequence[str], out: str, overwrite: bool = False) -> dict[str, Any]:
    """Write ``out`` from ``inputs`` (see the module doc); returns {path, demos, valid, added}."""
    paths = [Path(p) for p in inputs]
    if len(paths) < 2:
        raise UserError("merge needs at least two demo files (the first keeps its validation demos)")
    target = Path(out)
    for p in paths:
        if not p.is_file() or not h5py.is_hdf5(p):
            raise UserError(f"{p} is not an HDF5 demo file; give files written by `cmaskill collect`")
        if p.resolve() == target.resolve():
            raise UserError(f"--out {target} is one of the inputs; choose a new file")
    if target.exists() and not overwrite:
        raise UserError(f"{target} exists; pass --overwrite to replace it")
    first_env = None
    for p in paths:
        with h5py.File(p, "r", locking=False) as f:
            if schema.DATA not in f:
                raise UserError(f"{p} has no '{schema.DATA}' group; it is not a demo file")
            env = _env_kwargs(f)
            if first_env is None:
                first_env = env
            elif env != first_env:
                diff = sorted(k for k in set(env) | set(first_env) if env.get(k) != first_env.get(k))
                raise UserError(
                    f"{p} was collected with other env settings than {paths[0]} ({', '.join(diff)}); "
                    "merge only files of the same cameras, image size and env"
                )

    tmp = target.with_name(target.name + ".merging")
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(paths[0], tmp)
    try:
        with h5py.File(tmp, "a", locking=False) as dst:
            data = dst[schema.DATA]
            names_now = schema.sorted_demo_names(data.keys())
            have = dst[schema.MASK].keys() if schema.MASK in dst else ()
            train = mask_demos(dst, schema.TRAIN) if schema.TRAIN in have else list(names_now)
            valid = mask_demos(dst, schema.VALID) if schema.VALID in have else []
            origin = [{"path": str(paths[0]), "demos": len(names_now), "first_demo": 0}]
            settings = [json_attr(data.attrs.get(schema.COLLECT_SETTINGS, "{}"))]
            k, total, added = len(names_now), int(data.attrs.get(schema.TOTAL, 0)), 0
            counts = {key: int(data.attrs.get(key, 0)) for key in (schema.ATTEMPTS, schema.FAILURES)}
            for p in paths[1:]:
                with h5py.File(p, "r", locking=False) as src:
                    sdata = src[schema.DATA]
                    good = [
                        d
                        for d in schema.sorted_demo_names(sdata.keys())
                        if bool(sdata[d].attrs.get(schema.DEMO_SUCCESS, True))
                    ]
                    origin.append({"path": str(p), "demos": len(good), "first_demo": k})
                    settings.append(json_attr(sdata.attrs.get(schema.COLLECT_SETTINGS, "{}")))
                    for key in counts:  # the episodes run to make all the demos
                        counts[key] += int(sdata.attrs.get(key, 0))
                    for d in good:
                        name = schema.demo_name(k)
                        src.copy(sdata[d], data, name=name)
                        train.append(name)
                        total += int(sdata[d].attrs[schema.NUM_SAMPLES])
                        k += 1
                        added += 1
            data.attrs[schema.TOTAL] = total
            for key, value in counts.items():
                data.attrs[key] = value
            data.attrs[MERGED_FROM] = json.dumps(origin)
            # not the settings of any one collect run: `collect --resume` refuses this file
            data.attrs[schema.COLLECT_SETTINGS] = json.dumps({"merged": settings}, sort_keys=True)
            mask = dst.require_group(schema.MASK)
            for key, demo_names in ((schema.TRAIN, train), (schema.VALID, valid)):
                if key in mask:
                    del mask[key]
                mask.create_dataset(key, data=np.array(demo_names, dtype="S"))
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return {"path": str(target), "demos": k, "valid": len(valid), "added": added}
