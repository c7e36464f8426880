"""`cmaskill info FILE`: what is in a robomimic-layout HDF5 file (works without optional keys)."""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cmaskill.data import schema
from cmaskill.data.files import demo_source, open_demo_file
from cmaskill_sim import names


def _attr(value: Any) -> Any:
    """An HDF5 attribute as plain JSON-able Python (JSON strings parsed)."""
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return [_attr(v) for v in value.tolist()] if value.dtype.kind in "SO" else value.tolist()
    return value


def _runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """(label, length) of each constant run."""
    if labels.size == 0:
        return []
    cut = np.flatnonzero(np.diff(labels)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [labels.size]])
    return [(int(labels[s]), int(e - s)) for s, e in zip(starts, ends, strict=True)]


def describe(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Summary of a demo file as a JSON-able dict.

    Keys: path, file_bytes, format_version, demos, sources (demos by what made them: expert, takeover,
    policy, snippet), samples (total, min/mean/max per demo), keys
    ({"actions": {shape (per step), dtype, demos (how many have it)}, "obs/<k>": ...}), primitives
    (per name: steps, segments, mean_duration_steps / _s) when labels exist, masks ({name: count}),
    env_args, attrs (other data attrs), warnings (inconsistencies). UserError if not readable.
    """
    with open_demo_file(path) as f:
        data = f[schema.DATA]
        demos = schema.sorted_demo_names(data.keys())
        warnings: list[str] = []
        keys: dict[str, dict[str, Any]] = {}
        lengths: list[int] = []
        prim_steps: dict[int, int] = defaultdict(int)
        prim_runs: dict[int, list[int]] = defaultdict(list)
        success = 0
        recovery = 0  # demos whose expert missed an insertion on purpose and retried (collect --recovery)
        takeovers = 0  # demos a learned policy began and the expert finished (collect --takeover)
        early_takeovers = 0  # of those, taken over before contact (--takeover-above)
        sources: dict[str, int] = defaultdict(int)  # demos by what made them (schema.SOURCE_*)
        for d in demos:
            grp = data[d]
            if not isinstance(grp, h5py.Group):
                warnings.append(f"{d} is not a group")
                continue
            n = grp.attrs.get(schema.NUM_SAMPLES)
            if schema.ACTIONS in grp:
                n_act = int(grp[schema.ACTIONS].shape[0])
                if n is not None and int(n) != n_act:
                    warnings.append(f"{d}: num_samples {int(n)} != {n_act} actions")
                n = n_act
            if n is None:
                warnings.append(f"{d}: no num_samples attr and no actions")
                n = 0
            lengths.append(int(n))
            success += bool(grp.attrs.get(schema.DEMO_SUCCESS, True))
            sources[demo_source(grp)] += 1
            info = _attr(grp.attrs.get("info", "{}"))
            expert = info.get("expert") if isinstance(info, dict) else None
            recovery += isinstance(expert, dict) and expert.get("insert_misses", 0) > 0
            took = info.get("takeover") if isinstance(info, dict) else None
            takeovers += isinstance(took, dict)
            early_takeovers += isinstance(took, dict) and took.get("trigger") is not None

            def visit(name: str, obj: Any, grp: h5py.Group = grp, d: str = d, n: int = int(n)) -> None:
                if not isinstance(obj, h5py.Dataset):
                    return
                entry = keys.setdefault(
                    name, {"shape": list(obj.shape[1:]), "dtype": str(obj.dtype), "demos": 0}
                )
                entry["demos"] += 1
                if list(obj.shape[1:]) != entry["shape"] or str(obj.dtype) != entry["dtype"]:
                    entry.setdefault("inconsistent", True)
                if obj.shape and obj.shape[0] != n:
                    warnings.append(f"{d}/{name} has {obj.shape[0]} rows, demo has {n} samples")
                if obj.chunks and "compression" not in entry:
                    entry["chunks"] = list(obj.chunks)
                    entry["compression"] = obj.compression

            grp.visititems(visit)
            if schema.PRIMITIVE in grp:
                lab = grp[schema.PRIMITIVE][()].astype(np.int64).reshape(-1)
                for value, length in _runs(lab):
                    prim_steps[value] += length
                    prim_runs[value].append(length)
        for name, entry in keys.items():
            # only demos with a deliberate mistake have the marks (collect --recovery / --takeover)
            if entry["demos"] != len(demos) and name != schema.DELIBERATE:
                warnings.append(f"{name} is in {entry['demos']} of {len(demos)} demos")

        prim_names = data.attrs.get(schema.PRIMITIVE_NAMES)
        prim_names = _attr(prim_names) if prim_names is not None else list(names.PRIMITIVES)
        hz = names.CONTROL_HZ
        primitives = {}
        for value in sorted(prim_steps):
            label = (
                prim_names[value]
                if isinstance(prim_names, list) and 0 <= value < len(prim_names)
                else str(value)
            )
            runs = prim_runs[value]
            primitives[label] = {
                "steps": prim_steps[value],
                "segments": len(runs),
                "mean_duration_steps": round(float(np.mean(runs)), 2),
                "mean_duration_s": round(float(np.mean(runs)) / hz, 2),
            }

        masks: dict[str, int] = {}
        if schema.MASK in f:
            order = {schema.TRAIN: 0, schema.VALID: 1}  # the usual two first, then the rest by name
            for k in sorted(f[schema.MASK].keys(), key=lambda k: (order.get(k, 2), k)):
                ds = f[schema.MASK][k]
                masks[k] = int(ds.shape[0]) if isinstance(ds, h5py.Dataset) and ds.shape else 0
        attrs = {k: _attr(v) for k, v in data.attrs.items()}
        env_args = attrs.pop(schema.ENV_ARGS, None)
        total = attrs.get(schema.TOTAL)
        if total is not None and lengths and int(total) != sum(lengths):
            warnings.append(f"data.attrs total {total} != sum of demo samples {sum(lengths)}")
        arr = np.asarray(lengths) if lengths else np.zeros(0)
        return {
            "path": str(Path(os.fspath(path))),
            "file_bytes": Path(os.fspath(path)).stat().st_size,
            "format_version": attrs.get(schema.FORMAT_VERSION_ATTR),
            "demos": len(demos),
            "successful_demos": success,
            "recovery_demos": recovery,
            "takeover_demos": takeovers,
            "early_takeover_demos": early_takeovers,
            "sources": dict(sorted(sources.items(), key=lambda kv: (-kv[1], kv[0]))),
            "attempts": attrs.get(schema.ATTEMPTS),
            "samples": {
                "total": int(arr.sum()),
                "min": int(arr.min()) if arr.size else 0,
                "mean": round(float(arr.mean()), 2) if arr.size else 0.0,
                "max": int(arr.max()) if arr.size else 0,
            },
            "keys": dict(sorted(keys.items())),
            "primitives": primitives,
            "masks": masks,
            "env_args": env_args,
            "attrs": attrs,
            "warnings": warnings,
        }


def format_description(desc: dict[str, Any]) -> str:
    """Human-readable text of :func:`describe`'s dict."""
    mb = desc["file_bytes"] / 1e6
    s = desc["samples"]
    lines = [
        f"{desc['path']}  ({mb:.1f} MB, format {desc['format_version'] if desc['format_version'] is not None else 'unknown'})",
        f"demos: {desc['demos']} ({desc['successful_demos']} successful"
        + (f", {desc['attempts']} attempts)" if desc["attempts"] is not None else ")"),
        *(
            [f"recovery demos (a missed insertion, lifted and retried): {desc['recovery_demos']}"]
            if desc.get("recovery_demos")
            else []
        ),
        *(
            [
                f"takeover demos (a policy's episode finished by the expert): {desc['takeover_demos']}"
                f" ({desc.get('early_takeover_demos', 0)} taken over before contact, the others at a miss)"
            ]
            if desc.get("takeover_demos")
            else []
        ),
        *(
            ["sources: " + ", ".join(f"{k} {v}" for k, v in desc["sources"].items())]
            if desc.get("sources")
            else []
        ),
        f"samples: {s['total']} total, per demo min {s['min']} / mean {s['mean']} / max {s['max']}"
        + (f"  ({mb / desc['demos']:.2f} MB per demo)" if desc["demos"] else ""),
        "keys (per-step shape, dtype):",
    ]
    width = max((len(k) for k in desc["keys"]), default=0)
    for k, e in desc["keys"].items():
        extra = f"  [{e['compression']}, chunks {tuple(e['chunks'])}]" if e.get("compression") else ""
        partial = f"  (in {e['demos']} of {desc['demos']} demos)" if e["demos"] != desc["demos"] else ""
        lines.append(f"  {k:<{width}}  {tuple(e['shape'])!s:<14} {e['dtype']}{extra}{partial}")
    if desc["primitives"]:
        lines.append("primitives (steps, segments, mean duration):")
        for p, e in desc["primitives"].items():
            lines.append(
                f"  {p:<16} {e['steps']:>7} {e['segments']:>5}  {e['mean_duration_steps']:.1f} steps = {e['mean_duration_s']:.1f} s"
            )
    lines.append("masks: " + (", ".join(f"{k} {v}" for k, v in desc["masks"].items()) or "none"))
    if desc["env_args"] is not None:
        lines.append("env_args: " + json.dumps(desc["env_args"], sort_keys=True))
    units = desc["attrs"].get(schema.ACTION_UNITS)
    if units:
        lines.append(f"actions: {units}")
    for w in desc["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def diff_files(
    a: str | os.PathLike[str], b: str | os.PathLike[str], ignore_attrs: tuple[str, ...] = ()
) -> list[str]:
    """Differences between two demo files' ``data`` and ``mask`` trees (datasets bit-exact, attributes
    equal); an empty list means the same demos. ``ignore_attrs``: attribute names not compared."""
    diffs: list[str] = []
    with open_demo_file(a) as fa, open_demo_file(b) as fb:

        def attrs(x: Any, y: Any, where: str) -> None:
            for k in sorted(set(x.attrs) | set(y.attrs)):
                if k in ignore_attrs:
                    continue
                if k not in x.attrs or k not in y.attrs:
                    diffs.append(f"{where}: attr {k} only in one file")
                elif not np.array_equal(np.asarray(x.attrs[k]), np.asarray(y.attrs[k])):
                    diffs.append(f"{where}: attr {k} differs")

        def walk(x: h5py.Group, y: h5py.Group, where: str) -> None:
            attrs(x, y, where)
            for k in sorted(set(x.keys()) | set(y.keys())):
                path = f"{where}/{k}"
                if k not in x or k not in y:
                    diffs.append(f"{path}: only in one file")
                elif isinstance(x[k], h5py.Group) and isinstance(y[k], h5py.Group):
                    walk(x[k], y[k], path)
                elif isinstance(x[k], h5py.Dataset) and isinstance(y[k], h5py.Dataset):
                    attrs(x[k], y[k], path)
                    if x[k].dtype != y[k].dtype or not np.array_equal(x[k][()], y[k][()]):
                        diffs.append(f"{path}: data differs")
                else:
                    diffs.append(f"{path}: group in one file, dataset in the other")

        for top in (schema.DATA, schema.MASK):
            if top in fa and top in fb:
                walk(fa[top], fb[top], top)
            elif (top in fa) != (top in fb):
                diffs.append(f"{top}: only in one file")
    return diffs
