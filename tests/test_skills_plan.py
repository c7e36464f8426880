"""train-skills input checks and planning on a small fake demo file (no simulator, no training)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from cli.main import run
from cmaskill.data.episode import Episode
from cmaskill.data.writer import DemoWriter
from cmaskill.errors import UserError
from cmaskill.segment.io import AttentionWriter, dataset_fingerprint, save_labels
from cmaskill.skills.budget import split_budget
from cmaskill.skills.train_skills import TrainSkillsConfig, plan_skills
from cmaskill_sim import names


def fake_episode(seed: int, cameras: tuple[str, ...] = (), size: int = 16) -> Episode:
    """All six primitives in order, 4-9 steps each; proprio dim 0 = primitive id + noise."""
    rng = np.random.default_rng(seed)
    prim = np.repeat(np.arange(len(names.PRIMITIVES)), rng.integers(4, 10, size=len(names.PRIMITIVES)))
    n = len(prim)
    proprio = rng.normal(0, 0.05, (n, names.PROPRIO_DIM)).astype(np.float32)
    proprio[:, 0] += prim
    tactile = np.zeros((n, names.TACTILE_DIM), np.float32)
    tactile[prim >= 3] = 1.0
    obs = {names.PROPRIO: proprio, names.TACTILE: tactile}
    for cam in cameras:
        obs[cam] = rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8)
    obs[names.PARTS_POSES] = np.zeros((n, names.PARTS_POSES_DIM), np.float32)
    actions = np.zeros((n, names.ACTION_DIM), np.float32)
    actions[:, 0] = prim * 0.1 + np.arange(n) * 0.001
    return Episode(
        obs=obs,
        actions=actions,
        rewards=np.zeros(n, np.float32),
        dones=np.zeros(n, np.uint8),
        states=np.zeros((n, 4)),
        primitive=prim.astype(np.int64),
        success=True,
        seed=seed,
    )


def make_demo_file(path, n: int = 10, cameras: tuple[str, ...] = (), size: int = 16) -> str:
    env_args = {
        "env_name": names.ENV_ID,
        "type": 2,
        "env_kwargs": {"image_size": size, "cameras": list(cameras)},
    }
    with DemoWriter.create(path, env_args, {"seed": 0, "n": n}) as w:
        for i in range(n):
            w.append(fake_episode(i, cameras, size), attempt=i)
    return str(path)


def _lengths(path) -> dict[str, int]:
    import h5py

    with h5py.File(path, "r") as f:
        return {d: int(f["data"][d]["actions"].shape[0]) for d in f["data"]}


@pytest.fixture
def demo_file(tmp_path) -> str:
    return make_demo_file(tmp_path / "demos.h5")


def test_plan_expert_labels_equal_budget(demo_file) -> None:
    plans, total, lab = plan_skills(TrainSkillsConfig(data=demo_file, total_steps=600))
    assert total == 600 and [p.steps for p in plans] == [100] * 6
    assert [p.name for p in plans] == list(names.PRIMITIVES)
    assert all(p.modalities == [names.PROPRIO, names.TACTILE] for p in plans)
    assert all(p.train_frames > 0 for p in plans)
    assert plans[0].dir == "skill_0_reach_base"


def test_plan_segment_labels_and_mismatch(demo_file, tmp_path) -> None:
    lengths = _lengths(demo_file)
    labels = {d: (np.arange(n) * 3 // n).astype(np.int64) for d, n in lengths.items()}
    fp = dataset_fingerprint(demo_file)
    seg = save_labels(
        tmp_path / "seg.h5",
        labels,
        source=demo_file,
        source_fingerprint=fp,
        method="temporal",
        k=3,
        features="embedding",
    )
    plans, _, lab = plan_skills(
        TrainSkillsConfig(data=demo_file, labels=str(seg), total_steps=30, budget="matched")
    )
    assert lab.k == 3 and lab.method == "temporal" and sum(p.steps for p in plans) == 30
    # lengths that do not match the demos
    bad = dict(labels)
    first = sorted(bad)[0]
    bad[first] = bad[first][:-1]
    seg2 = save_labels(
        tmp_path / "seg2.h5", bad, source=demo_file, source_fingerprint=fp, method="t", k=3, features="e"
    )
    with pytest.raises(UserError, match="steps"):
        plan_skills(TrainSkillsConfig(data=demo_file, labels=str(seg2), total_steps=30))
    # demos that the data does not have
    bad = {f"demo_{100 + i}": v for i, v in enumerate(labels.values())}
    seg3 = save_labels(
        tmp_path / "seg3.h5", bad, source=demo_file, source_fingerprint=fp, method="t", k=3, features="e"
    )
    with pytest.raises(UserError, match="do not match the demos"):
        plan_skills(TrainSkillsConfig(data=demo_file, labels=str(seg3), total_steps=30))


def test_plan_skill_without_training_frames(demo_file, tmp_path) -> None:
    lengths = _lengths(demo_file)
    labels = {d: (np.arange(n) * 3 // n).astype(np.int64) for d, n in lengths.items()}  # id 3 never used
    seg = save_labels(
        tmp_path / "seg.h5",
        labels,
        source=demo_file,
        source_fingerprint=dataset_fingerprint(demo_file),
        method="t",
        k=4,
        features="e",
    )
    with pytest.raises(UserError, match="no training frames"):
        plan_skills(TrainSkillsConfig(data=demo_file, labels=str(seg), total_steps=40))


def _attention_file(path, demo_file) -> str:
    mods = [names.PROPRIO, names.TACTILE]
    w = AttentionWriter(
        path, {"source": demo_file, "source_fingerprint": dataset_fingerprint(demo_file), "modalities": mods}
    )
    import h5py

    with h5py.File(demo_file, "r") as f:
        for d in f["data"]:
            prim = f["data"][d]["primitive"][()]
            imp = np.where((prim < 3)[:, None], [0.9, 0.1], [0.3, 0.7]).astype(np.float32)
            w.add(d, {"modality_importance": imp, "primitive": prim})
    w.close()
    return str(path)


def test_plan_attention_selection(demo_file, tmp_path) -> None:
    att = _attention_file(tmp_path / "att.h5", demo_file)
    plans, _, _ = plan_skills(
        TrainSkillsConfig(data=demo_file, modalities="attention", attention=att, total_steps=60)
    )
    assert [p.modalities for p in plans[:3]] == [[names.PROPRIO]] * 3
    assert [p.modalities for p in plans[3:]] == [[names.PROPRIO, names.TACTILE]] * 3
    assert plans[0].selection["threshold"] == pytest.approx(0.25)
    with pytest.raises(UserError, match="no modality"):
        plan_skills(
            TrainSkillsConfig(
                data=demo_file, modalities="attention", attention=att, threshold=0.95, total_steps=60
            )
        )


def test_cli_plan_prints_selection_and_trains_nothing(demo_file, tmp_path, capsys) -> None:
    att = _attention_file(tmp_path / "att.h5", demo_file)
    out = tmp_path / "skills"
    args = ["train-skills", "--data", demo_file, "--modalities", "attention", "--attention", att]
    assert run([*args, "--total-steps", "60", "--out", str(out), "--plan"]) == 0
    text = capsys.readouterr().out
    rows = [ln.split() for ln in text.splitlines() if ln.strip()[:1].isdigit()]
    assert [r[1] for r in rows] == list(names.PRIMITIVES)
    assert [r[2] for r in rows] == ["10"] * 6  # steps
    assert [r[-1] for r in rows] == ["proprio"] * 3 + ["proprio,tactile"] * 3
    assert "kept: mean importance >= 0.250" in text
    assert not out.exists()
    assert run([*args, "--threshold", "0.95", "--out", str(out), "--plan"]) == 2  # the same checks as a run
    assert "no modality" in capsys.readouterr().err


def test_config_bad_values(demo_file) -> None:
    with pytest.raises(UserError, match="needs --attention"):
        TrainSkillsConfig(data=demo_file, modalities="attention")
    with pytest.raises(UserError, match="modalities"):
        TrainSkillsConfig(data=demo_file, modalities="sonar")
    with pytest.raises(UserError, match="total_steps"):
        TrainSkillsConfig(data=demo_file, total_steps=0)
    with pytest.raises(UserError, match="total_steps"):
        plan_skills(TrainSkillsConfig(data=demo_file, total_steps=3))  # fewer steps than skills
    with pytest.raises(UserError, match="lacks"):
        plan_skills(TrainSkillsConfig(data=demo_file, modalities="front_rgb", total_steps=60))


def test_cli_bad_input_one_line(demo_file, tmp_path, capsys) -> None:
    seg = tmp_path / "nope.h5"
    assert (
        run(
            [
                "train-skills",
                "--data",
                demo_file,
                "--labels",
                str(seg),
                "--total-steps",
                "60",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")
    assert not (tmp_path / "o").exists()


def test_bad_baseline_and_train_options(demo_file, tmp_path, capsys) -> None:
    with pytest.raises(UserError, match="not a policy checkpoint"):
        plan_skills(TrainSkillsConfig(data=demo_file, baseline=str(tmp_path), total_steps=60))
    with pytest.raises(UserError, match="unknown TrainConfig"):
        TrainSkillsConfig(data=demo_file, train_options={"stepz": 3})
    with pytest.raises(UserError, match="may not set"):
        TrainSkillsConfig(data=demo_file, train_options={"steps": 3})
    assert (
        run(["train-skills", "--data", demo_file, "--train-options", "{bad", "--out", str(tmp_path / "o")])
        == 2
    )
    assert "train-options" in capsys.readouterr().err


def tiny_init_run(demo_file: str, out) -> str:
    """A finished 3-step whole-trajectory run on proprio + touch, to start skill policies from."""
    from cmaskill.train import TrainConfig, train

    tiny = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}
    cfg = TrainConfig(
        data=demo_file,
        out=str(out),
        modalities="proprio,tactile",
        steps=3,
        batch_size=8,
        eval_every=0,
        policy=tiny,
    )
    train(cfg, progress=False)
    return str(out)


def test_plan_init_from_counts_its_steps(demo_file, tmp_path, capsys) -> None:
    init = tiny_init_run(demo_file, tmp_path / "init")
    # the init run's steps are part of the equal budget: baseline 3 steps - init 3 steps leaves none
    with pytest.raises(UserError, match="nothing is left"):
        plan_skills(TrainSkillsConfig(data=demo_file, baseline=init, init_from=init))
    plans, total, _ = plan_skills(TrainSkillsConfig(data=demo_file, init_from=init, total_steps=60))
    assert total == 60 and [p.steps for p in plans] == [10] * 6
    # skills may see a subset of the init run's modalities, not one it lacks
    plan_skills(TrainSkillsConfig(data=demo_file, init_from=init, total_steps=60, modalities="proprio"))
    with pytest.raises(UserError, match="modalities it lacks"):
        plan_skills(TrainSkillsConfig(data=demo_file, init_from=init, total_steps=60, modalities="wrist_rgb"))
    # matched budget: the init run's primitive balance (recorded in its config.json) decides the split
    from cmaskill.skills.budget import matched_exposure
    from cmaskill.skills.labels import expert_labels, mask, open_demo_file
    from cmaskill.skills.train_skills import flat_primitive_balance

    cfg = TrainSkillsConfig(data=demo_file, init_from=init, total_steps=600, budget="matched")
    assert flat_primitive_balance(cfg) == 0.5  # the cpu preset's, resolved and saved by the run
    plans, _, _ = plan_skills(cfg)
    with open_demo_file(demo_file) as f:
        lab = expert_labels(f)
        demos = mask(f, "train")
    share = matched_exposure([lab.labels[d] for d in demos], [lab.labels[d] for d in demos], 6, 0.5)
    assert sum(p.steps for p in plans) == 600
    assert [p.steps for p in plans] == split_budget(600, share, "matched")
    assert flat_primitive_balance(TrainSkillsConfig(data=demo_file, budget="matched", preset="paper")) == 0.0
    # a bare policy folder (no run config beside it) cannot say how its run sampled: one clear error
    bare = tmp_path / "elsewhere" / "policy"
    shutil.copytree(f"{init}/policy", bare)
    with pytest.raises(UserError, match="primitive balance"):
        plan_skills(TrainSkillsConfig(data=demo_file, init_from=str(bare), total_steps=60, budget="matched"))
    argv = ["train-skills", "--data", demo_file, "--init-from", init, "--total-steps", "60", "--plan"]
    assert run(argv + ["--out", str(tmp_path / "o")]) == 0
    assert "starting from the --init-from run's 3 steps" in capsys.readouterr().out


def test_cli_passes_selector_options(demo_file, tmp_path, monkeypatch) -> None:
    """--selector-features, --selector-progress, --max-jump and --compare-draws reach the config
    (they were once accepted and silently ignored)."""
    import cmaskill.skills.train_skills as ts

    seen = {}

    def fake_train(cfg, progress=True):
        seen["cfg"] = cfg
        return {"skills": []}

    monkeypatch.setattr(ts, "train_skills", fake_train)
    monkeypatch.setattr(ts, "format_report", lambda manifest: "")
    args = ["train-skills", "--data", demo_file, "--out", str(tmp_path / "o"), "--no-progress"]
    more = [
        "--selector-features",
        "proprio",
        "--selector-progress",
        "--max-jump",
        "0",
        "--compare-draws",
        "3",
    ]
    assert run([*args, *more]) == 0
    cfg = seen["cfg"]
    assert cfg.selector.features == (names.PROPRIO,) and cfg.selector.progress
    assert cfg.selector.switch.max_jump is None and cfg.compare_draws == 3
    assert run([*args, "--max-jump", "2"]) == 0
    assert seen["cfg"].selector.switch.max_jump == 2 and seen["cfg"].selector.features == (
        names.PROPRIO,
        names.TACTILE,
    )
    assert run([*args, "--selector-features", "sonar"]) == 2
    assert run([*args, "--compare-draws", "0"]) == 2
