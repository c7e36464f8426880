"""`reproduce --resume` after SIGKILLs between checkpoints, once in the base run's training and once in a
skill's, trains the same base, flat and skill policies as the uninterrupted study, bit for bit."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_train_fakes import RandomisedWindows
from test_train_resume import assert_same_run, run_killed

import cmaskill.train as train_mod
from cmaskill.study import StudyConfig, reproduce


def smoke(out: Path, resume: bool = False) -> StudyConfig:
    return StudyConfig(budget="smoke", out=str(out), resume=resume, workers=2, device="cpu")


@pytest.mark.slow
def test_reproduce_killed_twice_and_resumed_trains_the_same_policies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(train_mod, "WindowDataset", RandomisedWindows)  # every generator matters
    monkeypatch.setattr(RandomisedWindows, "KILL", None)
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    reproduce(smoke(whole), progress=False)
    (broken / "data").mkdir(parents=True)  # the demos as collected: the collect stage finds them complete
    shutil.copy(whole / "data" / "one_leg.h5", broken / "data" / "one_leg.h5")
    batch = 8  # the smoke budget's
    for kill in ({"items": 4 * batch + 1}, {"items": 4 * batch + 1, "label": 2}):  # the base, then skill 2

        def killed_run(kill: dict[str, int] = kill) -> None:
            RandomisedWindows.KILL = kill
            reproduce(smoke(broken, resume=True), progress=False)

        run_killed(killed_run)
    state = json.loads((broken / "study.json").read_text())["stages"]
    assert "train_flat" in state and "train_skills_expert" not in state
    skill_2 = next((broken / "runs" / "skills_expert").glob("skill_2_*"))
    assert json.loads((skill_2 / "checkpoint" / "train_state.json").read_text())["step"] == 3
    reproduce(smoke(broken, resume=True), progress=False)
    for arm in ("base", "flat"):
        assert_same_run(whole / "runs" / arm, broken / "runs" / arm)
    for labels in ("expert", "unsupervised"):
        manifest = json.loads((whole / "runs" / f"skills_{labels}" / "skills.json").read_text())
        for skill in manifest["skills"]:
            assert_same_run(*(run / "runs" / f"skills_{labels}" / skill["dir"] for run in (whole, broken)))
        a, b = (
            load_file(str(run / "runs" / f"skills_{labels}" / "selector" / "selector.safetensors"))
            for run in (whole, broken)
        )
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
