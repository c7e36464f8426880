"""Data layer: collect expert demos into robomimic-layout HDF5 (or the expert's takeovers of a learned
policy's missed insertions), merge demo files, read training windows, inspect, replay.

Imports are lazy so that expert collection workers (spawned processes) never import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "WindowDataset": "cmaskill.data.dataset",
    "CollectConfig": "cmaskill.data.collect",
    "collect": "cmaskill.data.collect",
    "run_expert_episode": "cmaskill.data.collect",
    "Episode": "cmaskill.data.episode",
    "DemoWriter": "cmaskill.data.writer",
    "merge_demo_files": "cmaskill.data.merge",
    "describe": "cmaskill.data.info",
    "ReplayConfig": "cmaskill.data.replay",
    "replay": "cmaskill.data.replay",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'cmaskill.data' has no attribute {name!r}")
