"""The evaluation runner's "checkpoint" kind: a trained flat DiffusionPolicy in closed loop.

``make_checkpoint_policy`` loads the checkpoint inside each rollout worker; ``checkpoint_env_kwargs``
rebuilds the env the policy was trained on (from the dataset's ``env_args`` saved in the checkpoint),
rendering only the cameras the policy reads; ``training_seeds`` lists the env seeds of the training demos
so a rollout can warn when its seeds overlap them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cmaskill.errors import UserError
from cmaskill_sim import names


def spec_device(spec: Any) -> str:
    """The torch device a runner spec asks for, with "auto" resolved (CUDA when present)."""
    device = getattr(spec, "device", "cpu") or "cpu"
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    return device


def make_checkpoint_policy(spec: Any) -> Any:
    """Runner factory (kind "checkpoint"): ``spec.path`` is a `cmaskill train --out` dir or its policy/."""
    return load_with_sampler(spec.path, spec_device(spec), getattr(spec, "options", None))


def load_with_sampler(path: Any, device: str, options: Mapping[str, Any] | None) -> Any:
    """``DiffusionPolicy.load`` with the spec's sampler options (``--inference-steps``/``--action-steps``/``--plan-samples``)."""
    from cmaskill.policy import DiffusionPolicy

    policy = DiffusionPolicy.load(path, device=device)
    return policy.set_sampler(**options) if options else policy


def _read(spec_or_path: Any) -> dict[str, Any]:
    from cmaskill.policy import read_policy_config

    path = getattr(spec_or_path, "path", spec_or_path)
    if path is None:
        raise UserError("a checkpoint rollout needs --policy PATH (a `cmaskill train --out` dir)")
    return read_policy_config(path)


def env_kwargs_from_env_args(env_args: Mapping[str, Any]) -> dict[str, Any]:
    """EnvConfig kwargs recorded in a dataset's env_args (unknown keys and randomness dropped: the
    rollout's ``--randomness`` decides). Reads env_args the way ``cmaskill replay`` does."""
    from cmaskill.data.replay import env_kwargs_from_args
    from cmaskill_sim.env import EnvConfig

    known = {f.name for f in dataclasses.fields(EnvConfig)}
    raw = env_kwargs_from_args(dict(env_args))
    return {k: v for k, v in raw.items() if k in known and k != "randomness"}


def checkpoint_env_kwargs(spec: Any) -> dict[str, Any]:
    """Env kwargs for a checkpoint: the training data's settings, with only the cameras it reads.

    UserError when the env could not provide a modality the policy needs (e.g. the data had no
    tactile, or a camera the policy reads is missing from the recorded settings).
    """
    doc = _read(spec)
    modalities = list(doc["policy"].get("modalities", []))
    env_args = doc.get("metadata", {}).get("env_args") or {}
    kwargs = env_kwargs_from_env_args(env_args)
    kwargs["cameras"] = tuple(m for m in names.CAMERAS if m in modalities)
    for cam in kwargs["cameras"]:
        shape = doc["shape_meta"].get(cam)
        if shape and kwargs.get("image_size", shape[0]) != shape[0]:
            raise UserError(
                f"checkpoint {spec.path} reads {cam} at {shape[0]} px but its data were recorded at "
                f"{kwargs['image_size']} px; retrain on matching data"
            )
        if shape:
            kwargs["image_size"] = int(shape[0])
    if names.TACTILE in modalities:
        if kwargs.get("tactile") is False:
            raise UserError(f"checkpoint {spec.path} reads tactile but its env settings have tactile off")
        kwargs["tactile"] = True
    return kwargs


def training_seeds(path: str | Path) -> set[int] | None:
    """Env seeds of the demos a checkpoint was trained on (None when the data file is gone).

    Demo seeds are the collection seed plus each demo's attempt index (see cmaskill.data.collect).
    """
    import h5py

    from cmaskill.data import schema

    meta = _read(path).get("metadata", {})
    data = meta.get("data")
    seed0 = meta.get("env_args", {}).get("collection", {}).get("seed")
    if not data or seed0 is None or not Path(data).is_file():
        return None
    try:
        with h5py.File(data, "r", locking=False) as f:
            group = f[schema.DATA]
            return {int(seed0) + int(group[d].attrs.get(schema.DEMO_ATTEMPT, -1)) for d in group}
    except (OSError, KeyError):
        return None
