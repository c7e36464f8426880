"""`train --resume` and `train-skills --resume` after a SIGKILL between checkpoints continue the same
run: the final weights (net, EMA net, normaliser) and metrics equal the uninterrupted run's bit for bit.

The training items draw from torch's, numpy's and python's generators (RandomisedWindows), so a
resumed run matches only if every generator, the data order and the optimiser come back as they were.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_train_fakes import RandomisedWindows, write_demo_file

import cmaskill.train as train_mod
from cmaskill.segment.io import dataset_fingerprint, save_labels
from cmaskill.skills.selector import SelectorConfig, SkillSelector
from cmaskill.skills.train_skills import TrainSkillsConfig, train_skills
from cmaskill.train import TrainConfig, train

TINY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}
BATCH = 8


def run_killed(target: Callable[[], object]) -> None:
    """Run ``target`` in a child process (forked: it inherits this test's settings) that must end
    killed by SIGKILL, as a crash or an out-of-memory kill would end it."""
    child = multiprocessing.get_context("fork").Process(target=target)
    child.start()
    # polled, not join(timeout): that waits for a pipe the child's DataLoader workers hold open too,
    # and orphaned workers take seconds to notice their parent is gone
    deadline = time.monotonic() + 300
    while child.exitcode is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if child.exitcode is None:
        child.kill()
    assert child.exitcode == -signal.SIGKILL, child.exitcode


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demo_file(tmp_path_factory.mktemp("data") / "demo.h5")  # 90 training windows


@pytest.fixture
def randomised(monkeypatch: pytest.MonkeyPatch) -> None:
    """train() reads RandomisedWindows in this process too (the uninterrupted runs, the resumes)."""
    monkeypatch.setattr(train_mod, "WindowDataset", RandomisedWindows)
    monkeypatch.setattr(RandomisedWindows, "KILL", None)


def train_config(data: Path, out: Path, **kw: Any) -> TrainConfig:
    values: dict[str, Any] = dict(
        data=str(data),
        out=str(out),
        modalities="front_rgb,proprio",  # the conv encoder's random crops draw from torch's generator
        steps=12,
        batch_size=BATCH,
        checkpoint_every=4,
        eval_every=5,
        log_every=3,  # rows that straddle a checkpoint: the losses since the last row are saved too
        val_items=8,
        mse_items=2,
        device="cpu",
        policy=TINY,
    )
    values.update(kw)
    return TrainConfig(**values)


def metric_rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return [{k: v for k, v in row.items() if k != "steps_per_s"} for row in csv.DictReader(f)]


def assert_same_run(a: Path, b: Path) -> None:
    """Same final weights (net, EMA net, normaliser) and the same metrics, bit for bit."""
    wa, wb = (
        load_file(str(a / "policy" / "model.safetensors")),
        load_file(str(b / "policy" / "model.safetensors")),
    )
    assert wa.keys() == wb.keys() and any(k.startswith("ema_net.") for k in wa)
    differ = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not differ, differ[:5]
    assert metric_rows(a) == metric_rows(b)
    da, db = (json.loads((run / "done.json").read_text()) for run in (a, b))
    assert [da[k] for k in ("train_loss", "val_loss", "action_mse")] == [
        db[k] for k in ("train_loss", "val_loss", "action_mse")
    ]


# 90 windows in batches of 8: an epoch is 11 batches (the last 2 windows dropped).
CASES = {
    # plain shuffle; the checkpoint at step 4 is mid-epoch, the run then crosses into epoch 2
    "shuffle, mid-epoch": ({"primitive_balance": 0.0}, 6),
    # label-balanced draws; the checkpoint at step 11 ends an epoch exactly
    "balanced, epoch end": ({"primitive_balance": 0.5, "checkpoint_every": 11, "steps": 14}, 12),
    # two DataLoader workers make the items (and their draws); the parent dies part-way
    "two workers": ({"primitive_balance": 0.0, "num_workers": 2}, 8),
    # modality dropout draws its masks from torch's generator, which the checkpoint saves
    "modality dropout": ({"primitive_balance": 0.0, "modality_dropout": 0.5}, 6),
}


@pytest.mark.parametrize("case", list(CASES))
def test_train_killed_between_checkpoints_resumes_bit_for_bit(
    case: str, demo_file: Path, tmp_path: Path, randomised: None
) -> None:
    options, kill_step = CASES[case]
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    train(train_config(demo_file, whole, **options), progress=False)
    workers = options.get("num_workers", 0)
    # a worker makes every workers-th batch: worker 0 starts batch kill_step with its item below
    items = kill_step // max(1, workers) * BATCH + 1

    def killed_run() -> None:
        RandomisedWindows.KILL = {"items": items}
        train(train_config(demo_file, broken, **options), progress=False)

    run_killed(killed_run)
    state = json.loads((broken / "checkpoint" / "train_state.json").read_text())
    steps = train_config(demo_file, broken, **options).resolved("steps")
    assert 0 < state["step"] < steps and not (broken / "done.json").exists()
    result = train(train_config(demo_file, broken, resume=True, **options), progress=False)
    assert result.steps == steps
    assert_same_run(whole, broken)


def test_two_uninterrupted_runs_give_identical_weights(
    demo_file: Path, tmp_path: Path, randomised: None
) -> None:
    """Determinism on any machine (no recorded figures): the same config trains the same weights."""
    for name in ("one", "two"):
        train(train_config(demo_file, tmp_path / name, steps=5), progress=False)
    assert_same_run(tmp_path / "one", tmp_path / "two")


def test_a_checkpoint_without_rng_state_resumes_with_a_warning(
    demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "old"
    train(train_config(demo_file, out, steps=4), progress=False)
    ckpt = out / "checkpoint"
    (ckpt / "rng_state.safetensors").unlink()  # as written before the RNG state was saved
    (ckpt / "train_state.json").write_text(json.dumps({"step": 4}))
    (out / "done.json").unlink()
    capsys.readouterr()
    result = train(train_config(demo_file, out, steps=6, resume=True), progress=False)
    assert result.steps == 6 and json.loads((out / "done.json").read_text())["steps"] == 6
    err = capsys.readouterr().err.strip()
    assert err.startswith("warning:") and "not bit for bit" in err and "\n" not in err, err


# ---- train-skills ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_skills(demo_file: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    """Segment labels with two skills: each demo's first and second half."""
    with h5py.File(demo_file, "r") as f:
        lengths = {d: f["data"][d]["actions"].shape[0] for d in f["data"]}
    labels = {d: (np.arange(n) * 2 // n).astype(np.int64) for d, n in lengths.items()}
    path = tmp_path_factory.mktemp("labels") / "halves.h5"
    fp = dataset_fingerprint(demo_file)
    save_labels(
        path, labels, source=str(demo_file), source_fingerprint=fp, method="halves", k=2, features="t"
    )
    return str(path)


def skills_config(data: Path, labels: str, out: Path, **kw: Any) -> TrainSkillsConfig:
    return TrainSkillsConfig(
        data=str(data),
        labels=labels,
        out=str(out),
        total_steps=8,  # 4 steps for each of the two skills
        modalities="proprio,tactile",
        batch_size=4,
        device="cpu",
        train_options={
            "policy": TINY,
            "log_every": 3,
            "eval_every": 4,
            "checkpoint_every": 2,
            "val_items": 8,
            "mse_items": 2,
        },
        selector=SelectorConfig(epochs=4, hidden=(16,), batch_size=16),
        **kw,
    )


@pytest.fixture(scope="module")
def skills_whole(demo_file: Path, two_skills: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("skills") / "whole"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_mod, "WindowDataset", RandomisedWindows)
        mp.setattr(RandomisedWindows, "KILL", None)
        train_skills(skills_config(demo_file, two_skills, out), progress=False)
    return out


def selector_files(run: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    doc = json.loads((run / "selector" / "selector.json").read_text())
    doc["metrics"].pop("train_seconds")
    return load_file(str(run / "selector" / "selector.safetensors")), doc


def kill_in_skill_1() -> None:  # skill 1 after 3 of its 4 steps (its checkpoint at 2)
    RandomisedWindows.KILL = {"items": 3 * 4 + 1, "label": 1}


def kill_in_selector() -> None:  # at the selector's third batch
    calls, forward = [0], torch.nn.CrossEntropyLoss.forward

    def counting(self: torch.nn.Module, *args: torch.Tensor) -> torch.Tensor:
        calls[0] += 1
        if calls[0] == 3:
            die()
        return forward(self, *args)

    torch.nn.CrossEntropyLoss.forward = counting


def kill_after_selector() -> None:  # once the selector is saved, before the manifest
    save = SkillSelector.save

    def save_and_die(self: SkillSelector, directory: str | Path) -> None:
        save(self, directory)
        die()

    SkillSelector.save = save_and_die


SKILL_KILLS = {
    "during a skill": kill_in_skill_1,
    "during the selector": kill_in_selector,
    "after the selector": kill_after_selector,
}


@pytest.mark.parametrize("case", list(SKILL_KILLS))
def test_train_skills_killed_resumes_bit_for_bit(
    case: str, demo_file: Path, two_skills: str, skills_whole: Path, tmp_path: Path, randomised: None
) -> None:
    broken = tmp_path / "broken"

    def killed_run() -> None:
        SKILL_KILLS[case]()
        train_skills(skills_config(demo_file, two_skills, broken), progress=False)

    run_killed(killed_run)
    assert not (broken / "skills.json").exists()
    if case == "during a skill":
        state = json.loads(next(broken.glob("skill_1_*/checkpoint/train_state.json")).read_text())
        assert state["step"] == 2 and not list(broken.glob("skill_1_*/done.json"))
    manifest = train_skills(skills_config(demo_file, two_skills, broken, resume=True), progress=False)
    whole = json.loads((skills_whole / "skills.json").read_text())
    assert [s["dir"] for s in manifest["skills"]] == [s["dir"] for s in whole["skills"]]
    for skill in whole["skills"]:
        assert_same_run(skills_whole / skill["dir"], broken / skill["dir"])
    wa, da = selector_files(skills_whole)
    wb, db = selector_files(broken)
    assert da == db and wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert manifest["skills"] == whole["skills"] and manifest["total_steps"] == whole["total_steps"]
    assert {k: v for k, v in manifest["selector_metrics"].items() if k != "train_seconds"} == db["metrics"]
    varying = ("wall_s", "steps_per_s", "out", "policy_dir")  # times, and paths that name the run dir
    results = [
        [{k: v for k, v in r.items() if k not in varying} for r in m["skill_results"]]
        for m in (manifest, whole)
    ]
    assert results[0] == results[1]
