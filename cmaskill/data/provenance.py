"""What a demo file records about where its demos came from: the simulator code version, the software
versions, the full env settings, and how to rebuild that env from a file's ``env_args``."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pybullet

import cmaskill
import cmaskill_sim
from cmaskill_sim.env import EnvConfig
from cmaskill_sim.paths import asset_dir


def sim_code_version() -> str:
    """A short hash of the simulator's code and assets (cmaskill_sim/*.py, assets/urdf/**).

    Recorded in every file: demos replay exactly only under the code that made them, and --resume
    refuses to mix demos from two versions.
    """
    digest = hashlib.sha256()
    roots = [(Path(cmaskill_sim.__file__).parent, "*.py"), (asset_dir() / "urdf", "**/*")]
    for root, pattern in roots:
        for path in sorted(p for p in root.glob(pattern) if p.is_file()):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def software_versions() -> dict[str, str]:
    """Versions recorded in env_args (informational)."""
    return {
        "cmaskill": cmaskill.__version__,
        "pybullet_api": str(pybullet.getAPIVersion()),
        "numpy": np.__version__,
        "h5py": h5py.__version__,
    }


def sim_env_settings(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Every simulator setting (defaults included) for env_args, from the env's own config (UserError
    for a bad setting)."""
    return EnvConfig(**env_kwargs).to_dict()


def env_kwargs_from_args(env_args: Mapping[str, Any]) -> dict[str, Any]:
    """The kwargs to rebuild the env a file was collected with (from its env_args): the recorded env
    settings that are ``EnvConfig`` fields."""
    coll = env_args.get("collection", {}) if isinstance(env_args, Mapping) else {}
    kw = dict(coll.get("env_kwargs") or env_args.get("env_kwargs") or {})
    if "cameras" in kw:
        kw["cameras"] = tuple(kw["cameras"])
    known = {f.name for f in dataclasses.fields(EnvConfig)}
    return {k: v for k, v in kw.items() if k in known}
