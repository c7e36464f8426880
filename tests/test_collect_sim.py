"""collect with the real simulator and scripted expert: images rendered afterwards from the recorded
states equal images rendered live, and a short real collect writes a contract-shaped demo."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect, run_expert_episode
from cmaskill.data.dataset import WindowDataset
from cmaskill.data.info import describe
from cmaskill_sim import names

SHORT = {"image_size": 32, "max_steps": 25, "randomness": "low", "cameras": names.CAMERAS, "tactile": True}


def _same_episode(kw: dict, seed: int) -> None:
    live = run_expert_episode(seed, kw, {}, images="live")
    after = run_expert_episode(seed, kw, {}, images="after")
    np.testing.assert_array_equal(live.states, after.states)  # rendering does not touch the physics
    np.testing.assert_array_equal(live.actions, after.actions)
    assert list(live.obs) == list(after.obs)
    for cam in names.CAMERAS:
        np.testing.assert_array_equal(live.obs[cam], after.obs[cam])


def test_images_rendered_after_equal_live_images() -> None:
    _same_episode(SHORT, seed=3)


def test_failed_attempt_comes_back_without_images() -> None:
    ep = run_expert_episode(3, SHORT, {}, images="after_success")
    assert not ep.success  # 25 steps cannot assemble the leg
    assert names.FRONT_RGB not in ep.obs and ep.obs[names.PROPRIO].shape == (
        ep.num_samples,
        names.PROPRIO_DIM,
    )


def test_short_real_collect_keeps_failures_with_images(tmp_path: Path) -> None:
    out = tmp_path / "real.h5"
    cfg = CollectConfig(
        n=1, out=str(out), image_size=32, max_steps=10, keep_failures=True, max_attempts=1, workers=1
    )
    s = collect(cfg, progress=False)
    assert s["demos"] == 1 and s["successful_demos"] == 0 and not s["complete"]
    desc = describe(out)
    assert desc["keys"]["obs/front_rgb"]["shape"] == [32, 32, 3]
    assert desc["keys"]["states"]["dtype"] == "float64" and desc["masks"][schema.FAILED] == 1
    assert desc["env_args"]["env_kwargs"]["substeps"] >= 1  # the env's full config is recorded
    with h5py.File(out, "r") as f:  # the expert's counts go into each demo's info
        assert json.loads(f["data/demo_0"].attrs["info"])["expert"]["insert_misses"] == 0


@pytest.mark.slow
def test_full_expert_episode_images_after_equal_live() -> None:
    _same_episode(dict(SHORT, image_size=96, max_steps=700), seed=0)


def test_recovery_collect_marks_the_deliberate_steps(tmp_path: Path) -> None:
    out = tmp_path / "rec.h5"
    cfg = CollectConfig(n=1, out=str(out), seed=4, recovery=1.0, cameras=(), workers=1, max_attempts=1)
    assert collect(cfg, progress=False)["successful_demos"] == 1
    assert describe(out)["recovery_demos"] == 1
    with h5py.File(out, "r") as f:
        marked = f["data/demo_0"][schema.DELIBERATE][()]
        labels = f["data/demo_0"][schema.PRIMITIVE][()]
    assert marked.any() and set(labels[marked == 1].tolist()) == {names.PRIMITIVES.index("insert")}
    keep = WindowDataset(out, [names.PROPRIO], mask=None)
    skip = WindowDataset(out, [names.PROPRIO], mask=None, skip_deliberate=8)
    assert len(keep) - len(skip) == int(marked.sum()) + 7  # each marked step and the 7 windows before it
