"""The committed URDFs are what cmaskill_sim/assets_gen.py writes, and PyBullet loads them."""

from __future__ import annotations

from pathlib import Path

import pybullet as p

from cmaskill_sim import assets_gen
from cmaskill_sim.paths import urdf_path

FILES = [
    "table_top.urdf",
    "leg_0.urdf",
    "leg_3.urdf",
    "fixture.urdf",
    "workspace_table.urdf",
    "panda/panda.urdf",
]


def test_committed_urdfs_match_the_generator(tmp_path: Path) -> None:
    out = assets_gen.main(tmp_path)
    for name in FILES:
        assert (out / name).read_text() == Path(urdf_path(name)).read_text(), f"regenerate {name}"


def test_urdfs_load_with_expected_masses() -> None:
    cid = p.connect(p.DIRECT)
    try:
        top = p.loadURDF(urdf_path("table_top.urdf"), physicsClientId=cid)
        leg = p.loadURDF(urdf_path("leg_0.urdf"), physicsClientId=cid)
        assert abs(p.getDynamicsInfo(top, -1, physicsClientId=cid)[0] - assets_gen.TOP_MASS) < 1e-9
        assert abs(p.getDynamicsInfo(leg, -1, physicsClientId=cid)[0] - assets_gen.LEG_MASS) < 1e-9
        panda = p.loadURDF(urdf_path("panda/panda.urdf"), useFixedBase=True, physicsClientId=cid)
        assert p.getNumJoints(panda, physicsClientId=cid) == 12
    finally:
        p.disconnect(cid)
