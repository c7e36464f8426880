"""Where the simulator's assets live, in a checkout and in an installed package alike."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def asset_dir() -> Path:
    """The folder holding ``urdf/`` (the top-level ``assets/`` folder, installed as ``cmaskill_sim.assets``)."""
    return Path(str(resources.files("cmaskill_sim.assets")))


def urdf_path(name: str) -> str:
    """Absolute path of ``assets/urdf/<name>``; raises FileNotFoundError naming the folder searched."""
    path = asset_dir() / "urdf" / name
    if not path.is_file():
        raise FileNotFoundError(f"asset {name!r} not found in {path.parent}")
    return str(path)
