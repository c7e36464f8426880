"""An installed (non-editable) cmaskill must hold every package and the URDF assets."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_package_folder_is_listed_in_pyproject() -> None:
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(init.parent.relative_to(ROOT).parts)
        for top in ("cmaskill", "cmaskill_sim", "cli")
        for init in (ROOT / top).rglob("__init__.py")
    }
    assert found - listed == set(), f"add these packages to pyproject.toml: {sorted(found - listed)}"


def test_assets_are_package_data() -> None:
    from cmaskill_sim.paths import asset_dir

    urdfs = sorted(p.name for p in (asset_dir() / "urdf").glob("*.urdf"))
    assert urdfs, "no URDF found through cmaskill_sim.paths.asset_dir()"
