"""The episode runner's "checkpoint" kind: a trained flat DiffusionPolicy in closed loop.

``make_checkpoint_policy`` loads the checkpoint inside each rollout worker; ``checkpoint_env_kwargs``
rebuilds the env the policy was trained on (from the dataset's ``env_args`` saved in the checkpoint),
rendering only the cameras the policy reads; ``training_seeds`` lists the env seeds of the training demos
so a rollout can warn when its seeds overlap them; ``effective_sampler`` gives the sampler settings a
policy runs with; ``split_mask`` and ``flat_mask`` read the spec's ``--mask`` (cmaskill.episodes.parse_mask).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import torch

from cmaskill.data import schema
from cmaskill.data.provenance import env_kwargs_from_args
from cmaskill.episodes import MASK_OPTION
from cmaskill.errors import UserError
from cmaskill.policy import (
    SAMPLER_FIELDS,
    DiffusionPolicy,
    PolicyConfig,
    check_mask,
    read_policy_config,
    with_sampler,
)
from cmaskill_sim import names


def spec_device(spec: Any) -> str:
    """The torch device a runner spec asks for, with "auto" resolved (CUDA when present)."""
    device = getattr(spec, "device", "cpu") or "cpu"
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return device


def split_mask(options: Mapping[str, Any] | None) -> tuple[dict[str, Any], Any]:
    """A learned policy spec's options as (the rest, its ``--mask`` or None)."""
    rest = dict(options or {})
    return rest, rest.pop(MASK_OPTION, None)


def make_checkpoint_policy(spec: Any) -> Any:
    """Runner factory (kind "checkpoint"): ``spec.path`` is a `cmaskill train --out` dir or its policy/."""
    options, mask = split_mask(getattr(spec, "options", None))
    policy = load_with_sampler(spec.path, spec_device(spec), options)
    return policy.set_mask(flat_mask(mask)) if mask else policy


def flat_mask(mask: Any) -> list[str]:
    """The modalities a flat policy's ``--mask`` names (UserError for the per-skill form)."""
    if isinstance(mask, Mapping):
        raise UserError(
            f"--mask per skill ({';'.join(mask)}) applies to a skills run with --hierarchical; a flat "
            "policy takes a comma list of modalities"
        )
    return list(mask or [])


def load_with_sampler(path: Any, device: str, options: Mapping[str, Any] | None) -> Any:
    """``DiffusionPolicy.load`` with the spec's sampler options (``--inference-steps``/``--action-steps``/``--plan-samples``)."""
    policy = DiffusionPolicy.load(path, device=device)
    return policy.set_sampler(**options) if options else policy


def _read(spec_or_path: Any) -> dict[str, Any]:
    path = getattr(spec_or_path, "path", spec_or_path)
    if path is None:
        raise UserError("a checkpoint rollout needs --policy PATH (a `cmaskill train --out` dir)")
    return read_policy_config(path)


def env_kwargs_from_env_args(env_args: Mapping[str, Any]) -> dict[str, Any]:
    """EnvConfig kwargs recorded in a dataset's env_args (unknown keys and randomness dropped: the
    rollout's ``--randomness`` decides). Reads env_args the way ``cmaskill replay`` does."""
    return {k: v for k, v in env_kwargs_from_args(dict(env_args)).items() if k != "randomness"}


def checkpoint_env_kwargs(spec: Any) -> dict[str, Any]:
    """Env kwargs for a checkpoint: the training data's settings, with only the cameras it reads.

    UserError when the env could not provide a modality the policy needs (e.g. the data had no
    tactile, or a camera the policy reads is missing from the recorded settings).
    """
    doc = _read(spec)
    # masked cameras are not read, so not rendered (a flat policy's --mask)
    _, mask = split_mask(getattr(spec, "options", None))
    masked = set(flat_mask(mask)) if not isinstance(mask, Mapping) else set()
    modalities = [m for m in doc["policy"].get("modalities", []) if m not in masked]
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

    Each demo records its seed; a demo without one has the collection seed plus its attempt index (see
    cmaskill.data.collect). The recorded seeds count in merged files, whose demos come from several
    collections (e.g. a policy's own rollouts added by `cmaskill improve`).
    """
    meta = _read(path).get("metadata", {})
    data = meta.get("data")
    seed0 = meta.get("env_args", {}).get("collection", {}).get("seed")
    if not data or not Path(data).is_file():
        return None
    try:
        with h5py.File(data, "r", locking=False) as f:
            group = f[schema.DATA]
            seeds = set()
            for d in group:
                attrs = group[d].attrs
                if schema.DEMO_SEED in attrs:
                    seeds.add(int(attrs[schema.DEMO_SEED]))
                elif seed0 is not None:
                    seeds.add(int(seed0) + int(attrs.get(schema.DEMO_ATTEMPT, -1)))
            return seeds or None
    except (OSError, KeyError):
        return None


def effective_sampler(dirs: Sequence[str | Path], sampler: Mapping[str, int] | None = None) -> dict[str, Any]:
    """The sampler settings the policies in ``dirs`` run with: their checkpoints', then ``sampler`` on
    top (checked: UserError when a value does not fit a checkpoint). One value per setting when all
    agree, else the list of the policies' values."""
    configs = [
        with_sampler(PolicyConfig.from_dict(read_policy_config(d)["policy"]), **(sampler or {})) for d in dirs
    ]
    out: dict[str, Any] = {}
    for name in SAMPLER_FIELDS:
        values = [getattr(c, name) for c in configs]
        out[name] = values[0] if len(set(values)) == 1 else values
    return out


def check_checkpoint_spec(spec: Any) -> None:
    """Runner hook (kind "checkpoint"): the spec's sampler settings and mask fit the checkpoint
    (UserError)."""
    options, mask = split_mask(spec.options)
    if options:
        effective_sampler([spec.path], options)
    if mask:
        check_mask(PolicyConfig.from_dict(_read(spec)["policy"]), flat_mask(mask))


def describe_checkpoint_spec(spec: Any) -> dict[str, Any]:
    """Runner hook (kind "checkpoint"): the sampler settings the policy runs with, and the modalities it
    runs masked (``rollout --mask``), for the result."""
    options, mask = split_mask(spec.options)
    out: dict[str, Any] = {"sampler": effective_sampler([spec.path], options)}
    if mask:
        out["mask"] = list(check_mask(PolicyConfig.from_dict(_read(spec)["policy"]), flat_mask(mask)))
    return out


def checkpoint_training_seeds(spec: Any) -> set[int] | None:
    """Runner hook (kind "checkpoint"): the env seeds of the training demos (None when unknown)."""
    try:
        return training_seeds(spec.path)
    except UserError:
        return None
