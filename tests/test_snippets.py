"""`collect --snippets K`: short expert corrections from states pushed off the sleeve axis near the
insertion, usable beside the demos (real simulator, the scripted expert)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli.main import run
from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.dataset import WindowDataset
from cmaskill.data.files import mask_demos
from cmaskill.data.info import describe
from cmaskill.data.merge import merge_demo_files
from cmaskill.improve.labels import stud_offsets
from cmaskill.improve.snippets import SnippetSettings, snippet_source
from cmaskill.policy import PolicyConfig
from cmaskill.train import end_window_margin
from cmaskill_sim import names
from cmaskill_sim.screw import ENGAGE_OFFSET

INSERT = names.PRIMITIVES.index("insert")
SCREW = names.PRIMITIVES.index("screw")
IN_SLEEVE = names.STAGES.index("leg_in_sleeve")


@pytest.fixture(scope="module")
def snippets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("snippets") / "snippets.h5"
    settings = SnippetSettings(per_demo=3, first_seed=0)
    cfg = CollectConfig(n=3, out=str(out), image_size=32, workers=1, seed=0)
    summary = collect(cfg, progress=False, source=snippet_source(settings))
    assert summary["successful_demos"] == 3
    return out


def test_snippets_start_off_the_axis_and_end_inserted(snippets: Path) -> None:
    settings = SnippetSettings()
    with h5py.File(snippets, "r") as f:
        demos = schema.sorted_demo_names(f["data"].keys())
        assert len(demos) == 3
        for d in demos:
            grp = f["data"][d]
            info = json.loads(grp.attrs["info"])["snippet"]
            assert grp.attrs[schema.DEMO_SOURCE] == "snippet" and info["demo_seed"] == 0
            marked = grp[schema.DELIBERATE][()]
            p = settings.perturb_steps
            assert marked[:p].all() and not marked[p:].any()  # the push is never imitated
            labels = grp[schema.PRIMITIVE][()]
            assert (labels[: p + 1] == INSERT).all()  # the push and the correction are insert...
            assert set(labels[p:].tolist()) <= {INSERT, SCREW}  # ...then the expert screws, never back
            assert (np.diff(labels) >= 0).all()
            n = grp[schema.ACTIONS].shape[0]
            assert p < n <= p + settings.max_steps + settings.after_steps
            offsets = 1000.0 * stud_offsets(grp[schema.OBS][names.PARTS_POSES][()])
            # the push starts on the expert's path (near the axis) and moves the stud off it...
            assert offsets[0] < 1.0 + info["branch_stud"]["offset_mm"]
            start = offsets[p]  # the first step the expert corrects from
            assert start >= 0.6 * info["lateral_mm"] and start >= settings.lateral_mm[0] * 0.6
            assert start == pytest.approx(info["start_stud"]["offset_mm"], abs=0.05)
            # ...and the snippet ends with the leg in the sleeve, back on the axis
            states = grp[schema.STATES][()]
            assert states[-1, 1] >= IN_SLEEVE and states[p, 1] < IN_SLEEVE
            assert offsets[-1] < 1000.0 * ENGAGE_OFFSET
            assert grp[schema.OBS][names.FRONT_RGB].shape == (n, 32, 32, 3)
            assert grp[schema.OBS][names.FRONT_RGB][()].std() > 0  # rendered, not blank
        branches = {json.loads(f["data"][d].attrs["info"])["snippet"]["branch_step"] for d in demos}
        assert len(branches) > 1  # the K snippets of an episode branch at different points


def test_snippets_train_beside_the_demos(snippets: Path, tmp_path: Path) -> None:
    demos = tmp_path / "demos.h5"
    collect(CollectConfig(n=1, out=str(demos), image_size=32, workers=1), progress=False)
    merged = tmp_path / "merged.h5"
    merge_demo_files([str(demos), str(snippets)], str(merged))
    assert describe(merged)["sources"] == {"snippet": 3, "expert": 1}
    keep = WindowDataset(merged, [names.PROPRIO, names.FRONT_RGB], mask="train")
    skip = WindowDataset(merged, [names.PROPRIO, names.FRONT_RGB], mask="train", skip_deliberate=8)
    assert 0 < len(skip) < len(keep)
    item = skip[len(skip) - 1]
    assert item["obs"][names.FRONT_RGB].shape == (2, 32, 32, 3)
    # the recipe's training filters (the push skipped, the end windows dropped) keep the correction's
    # windows: each snippet contributes several
    n_action_steps = PolicyConfig().n_action_steps
    recipe = dict(skip_deliberate=n_action_steps, end_margin=end_window_margin("drop", n_action_steps))
    only_snippets = WindowDataset(snippets, [names.PROPRIO], mask="train", **recipe)
    with h5py.File(snippets, "r") as f:
        n_train = len(mask_demos(f, "train"))
    assert len(only_snippets) >= 5 * n_train


def test_snippet_settings_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.h5"
    for extra, words in (
        (["--snippets", "0"], "--snippets"),
        (["--snippets", "2", "--recovery", "0.5"], "--recovery"),
        (["--snippets", "2", "--takeover", str(tmp_path)], "not both"),
    ):
        assert run(["collect", "--n", "2", "--out", str(out), "--workers", "1", *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and words in err, err
        assert not out.exists()
    with pytest.raises(ValueError):
        SnippetSettings(per_demo=2, first_seed=5).branch(4)
    assert SnippetSettings(per_demo=2, first_seed=5).branch(8) == (6, 1)
    np.testing.assert_equal(SnippetSettings(tilt_deg=(1, 2)).to_dict()["tilt_deg"], [1.0, 2.0])
