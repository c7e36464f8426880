"""Reading demo files: open one read-only with errors a user can act on, list a mask's demos, decode a
JSON attribute. (No torch here: `cmaskill info`, `replay` and `collect --resume` use these.)"""

from __future__ import annotations

import json
import os
from typing import Any

import h5py

from cmaskill.data import schema
from cmaskill.errors import UserError


def open_demo_file(path: str | os.PathLike[str]) -> h5py.File:
    """Open a robomimic-layout file read-only (UserError if missing, not HDF5, or without ``data``).

    A file that a running ``collect`` holds open for writing is refused (HDF5 file lock): a reader
    without SWMR could see a half-written commit. Locking is best-effort, so file systems without
    locks still work.
    """
    p = os.fspath(path)
    if not os.path.exists(p):
        raise UserError(f"{p} does not exist; give the path of an HDF5 demo file (see cmaskill collect)")
    if os.path.isdir(p) or not h5py.is_hdf5(p):
        raise UserError(f"{p} is not an HDF5 file; give a demo file written by cmaskill collect or robomimic")
    try:
        f = h5py.File(p, "r", locking="best-effort")
    except BlockingIOError:
        raise UserError(
            f"{p} is open for writing in another process (a running cmaskill collect?); wait for it to "
            "finish or read a copy"
        ) from None
    except OSError as exc:
        raise UserError(f"cannot read {p} ({exc})") from None
    if schema.DATA not in f or not isinstance(f[schema.DATA], h5py.Group):
        f.close()
        raise UserError(f"{p} has no '{schema.DATA}' group; not a robomimic-layout demo file")
    return f


def mask_demos(f: h5py.File, mask: str | None) -> list[str]:
    """Demo names of ``mask`` (``None``: every demo), in robomimic order."""
    all_demos = schema.sorted_demo_names(f[schema.DATA].keys())
    if mask is None:
        return all_demos
    masks = f.get(schema.MASK)
    if masks is None or mask not in masks:
        have = ", ".join(masks.keys()) if masks is not None else "none"
        raise UserError(f"mask {mask!r} not in {f.filename} (masks: {have}); pass one of them or mask=None")
    listed = [m.decode() if isinstance(m, bytes) else str(m) for m in masks[mask][()]]
    missing = [d for d in listed if d not in f[schema.DATA]]
    if missing:
        raise UserError(f"mask {mask!r} of {f.filename} names missing demos: {', '.join(missing[:5])}")
    return schema.sorted_demo_names(listed)


def json_attr(value: Any) -> Any:
    """An HDF5 attribute written as JSON, decoded (the raw value when it is not JSON)."""
    if isinstance(value, bytes):
        value = value.decode()
    try:
        return json.loads(value)
    except (TypeError, ValueError):
        return value


def demo_source(group: h5py.Group) -> str:
    """What made a demo (``schema.SOURCE_*``): its ``source`` attribute; for a demo written before
    demos recorded it, "takeover" when its info records a takeover, else "expert"."""
    source = group.attrs.get(schema.DEMO_SOURCE)
    if source is not None:
        return source.decode() if isinstance(source, bytes) else str(source)
    info = json_attr(group.attrs.get("info", "{}"))
    if isinstance(info, dict) and isinstance(info.get("takeover"), dict):
        return schema.SOURCE_TAKEOVER
    return schema.SOURCE_EXPERT
