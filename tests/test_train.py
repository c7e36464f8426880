"""`cmaskill train` / cmaskill.train.train on a tiny synthetic demo file (no simulator)."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from test_models import official_r3m_file
from test_train_fakes import FakeWindowDataset, write_demo_file

from cli.main import run
from cmaskill.data.dataset import WindowDataset
from cmaskill.errors import UserError
from cmaskill.policy import DiffusionPolicy
from cmaskill.train import TrainConfig, WeightedWindowSampler, balanced_window_weights, train
from cmaskill_sim import names

TINY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demo_file(tmp_path_factory.mktemp("data") / "demo.h5")


def tiny_cfg(data: Path, out: Path, **kw: object) -> TrainConfig:
    values = dict(
        data=str(data),
        out=str(out),
        steps=6,
        batch_size=8,
        eval_every=3,
        log_every=1,
        val_items=16,
        mse_items=4,
        policy=TINY,
    )
    values.update(kw)
    return TrainConfig(**values)


def metrics(out: Path) -> list[dict[str, str]]:
    with (out / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_cli_train_end_to_end(demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "run"
    code = run(
        [
            "train",
            "--data",
            str(demo_file),
            "--steps",
            "3",
            "--batch-size",
            "4",
            "--out",
            str(out),
            "--no-progress",
            "--modalities",
            "wrist_rgb,proprio,tactile",
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert "trained 3 steps (cpu preset" in capsys.readouterr().out
    for name in ("config.json", "metrics.csv", "loss.png", "done.json", "policy/model.safetensors"):
        assert (out / name).is_file(), name
    run_cfg = json.loads((out / "config.json").read_text())
    assert run_cfg["preset"] == "cpu" and run_cfg["policy"]["down_dims"] == [64, 128, 256]
    assert run_cfg["resolved"]["lr"] == 5e-4 and run_cfg["resolved"]["steps"] == 3
    rows = metrics(out)
    assert rows[-1]["step"] == "3" and rows[-1]["val_loss"] and rows[-1]["action_mse"]
    policy = DiffusionPolicy.load(out)
    assert policy.config.modalities == (names.WRIST_RGB, names.PROPRIO, names.TACTILE)
    assert policy.metadata["steps_trained"] == 3 and policy.metadata["preset"] == "cpu"
    assert policy.metadata["env_args"]["env_name"] == names.ENV_ID


def test_tiny_overfit_loss_falls(demo_file: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    small = {"down_dims": [32, 64, 128], "token_dim": 32, "step_embed_dim": 32}
    cfg = tiny_cfg(
        demo_file,
        tmp_path / "fit",
        steps=200,
        lr=3e-3,
        eval_every=0,
        log_every=40,
        modalities="proprio",
        batch_size=16,
        policy=small,
    )
    result = train(cfg, progress=False)
    rows = metrics(tmp_path / "fit")
    first, last = float(rows[0]["train_loss"]), float(rows[-1]["train_loss"])
    assert last < 0.75 * first, (first, last)
    assert result.val_loss is not None and result.val_loss < 0.9 * first


def test_metrics_rate_is_per_interval_and_leaves_out_evaluation(
    demo_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """metrics.csv's steps_per_s is the training rate since the previous row, so a run that slows
    down shows it; evaluation time is left out of it (done.json's overall rate includes it)."""
    import cmaskill.train as train_mod

    def slow_validation(*args: object, **kwargs: object) -> tuple[float, float]:
        time.sleep(1.0)
        return 0.5, 0.5

    monkeypatch.setattr(train_mod, "validation_metrics", slow_validation)
    out = tmp_path / "rate"
    result = train(tiny_cfg(demo_file, out, steps=6, eval_every=2, log_every=2), progress=False)
    overall = result.steps_per_s  # 6 steps and three 1-s evaluations: at most 2 steps/s
    assert overall < 2.0
    rates = [float(r["steps_per_s"]) for r in metrics(out)]
    assert len(rates) == 3 and min(rates) > 2 * overall, (rates, overall)


def test_fake_and_real_dataset_agree(demo_file: Path) -> None:
    real = WindowDataset(demo_file, [names.PROPRIO, names.FRONT_RGB], mask="train")
    fake = FakeWindowDataset(demo_file, [names.PROPRIO, names.FRONT_RGB], mask="train")
    assert len(real) == len(fake) and real.demo_keys == fake.demo_keys
    for i in (0, 5, len(real) - 1):
        a, b = real[i], fake[i]
        assert torch.equal(a["action"], b["action"]) and int(a["t"]) == int(b["t"])
        assert all(torch.equal(a["obs"][m], b["obs"][m]) for m in a["obs"])
    assert np.array_equal(real.window_labels(), fake.window_labels())
    assert real.window_labels().tolist() == [int(real[i]["label"]) for i in range(len(real))]


def test_resume_continues_and_checks_the_checkpoint(demo_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "res"
    train(tiny_cfg(demo_file, out, steps=4, checkpoint_every=2), progress=False)
    first = DiffusionPolicy.load(out).state_dict()
    result = train(tiny_cfg(demo_file, out, steps=6, checkpoint_every=2, resume=True), progress=False)
    assert result.steps == 6
    assert [r["step"] for r in metrics(out)] == [str(s) for s in range(1, 7)]
    assert DiffusionPolicy.load(out).metadata["steps_trained"] == 6
    assert not all(torch.equal(v, DiffusionPolicy.load(out).state_dict()[k]) for k, v in first.items())
    # a finished run with the same target is returned as is
    again = train(tiny_cfg(demo_file, out, steps=6, resume=True), progress=False)
    assert again.steps == 6
    with pytest.raises(UserError, match="modalities"):
        train(tiny_cfg(demo_file, out, steps=8, resume=True, modalities="proprio"), progress=False)
    with pytest.raises(UserError, match="already holds a run"):
        train(tiny_cfg(demo_file, out, steps=8), progress=False)


def test_resume_ignores_sampler_settings_and_their_absence(demo_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "old"
    train(tiny_cfg(demo_file, out, steps=2, checkpoint_every=2), progress=False)
    for cfg_file in out.rglob("config.json"):  # as saved before plan_samples existed
        doc = json.loads(cfg_file.read_text())
        if "policy" in doc and isinstance(doc["policy"], dict):
            doc["policy"].pop("plan_samples", None)
            cfg_file.write_text(json.dumps(doc))
    sampler = {**TINY, "plan_samples": 3, "n_action_steps": 4}  # sampling only: the weights fit
    result = train(tiny_cfg(demo_file, out, steps=4, resume=True, policy=sampler), progress=False)
    assert result.steps == 4
    assert DiffusionPolicy.load(out).config.plan_samples == 3
    with pytest.raises(UserError, match="another policy config"):
        other = {**TINY, "down_dims": [8, 16, 32]}
        train(tiny_cfg(demo_file, out, steps=6, resume=True, policy=other), progress=False)


def test_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = write_demo_file(
        tmp_path / "no_tactile.h5", n_demos=2, steps=20, modalities=(names.FRONT_RGB, names.PROPRIO)
    )
    base = ["train", "--data", str(data), "--no-progress"]
    cases = [
        (["--out", str(tmp_path / "a")], "lacks wrist_rgb,tactile"),
        (["--steps", "0", "--out", str(tmp_path / "b")], "steps=0"),
        (["--modalities", "sonar", "--out", str(tmp_path / "c")], "sonar"),
        (
            [
                "--image-encoder",
                "r3m",
                "--r3m-weights",
                str(tmp_path / "none.pt"),
                "--modalities",
                "front_rgb",
                "--out",
                str(tmp_path / "d"),
            ],
            "not found",
        ),
        (["--data", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "e")], "not found"),
    ]
    for extra, message in cases:
        assert run(base + extra) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and message in err and "\n" not in err, err
    assert "it has front_rgb,proprio" in run_err(base + ["--out", str(tmp_path / "f")], capsys)
    for name in "abcdef":
        assert not (tmp_path / name / "done.json").exists()


def run_err(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert run(argv) == 2
    return capsys.readouterr().err


def test_r3m_end_to_end_with_feature_cache(demo_file: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    weights = official_r3m_file(tmp_path / "r3m.pt")
    cache = tmp_path / "cache"
    kw = dict(
        image_encoder="r3m",
        r3m_weights=str(weights),
        feature_cache_dir=str(cache),
        modalities="front_rgb,proprio",
        steps=3,
    )
    t0 = time.perf_counter()
    first = train(tiny_cfg(demo_file, tmp_path / "r1", **kw), progress=False)
    t_first = time.perf_counter() - t0
    assert len(list(cache.glob("demo.r3m-*.h5"))) == 1
    second = train(tiny_cfg(demo_file, tmp_path / "r2", **kw), progress=False)
    m1, m2 = first.policy.metadata["feature_cache"], second.policy.metadata["feature_cache"]
    assert not m1["reused"] and m2["reused"] and m2["seconds"] < m1["seconds"]
    assert t_first > 0
    # the saved policy runs the frozen trunk itself on raw pixels at inference
    policy = DiffusionPolicy.load(tmp_path / "r2")
    assert policy.config.image_encoder == "r3m"
    item = WindowDataset(demo_file, [names.FRONT_RGB, names.PROPRIO], mask="valid")[0]
    chunk = policy.predict_action_chunk({m: v[None] for m, v in item["obs"].items()})
    assert chunk.shape == (1, 16, 10) and torch.isfinite(chunk).all()
    # cached features equal what the saved trunk computes from pixels
    feats = policy.ema_net.encoders[names.FRONT_RGB].features(item["obs"][names.FRONT_RGB])
    cached = first.policy.net.encoders[names.FRONT_RGB].features(item["obs"][names.FRONT_RGB])
    assert torch.allclose(feats, cached, atol=1e-5)


def test_config_validation() -> None:
    with pytest.raises(UserError, match="preset"):
        TrainConfig(data="x.h5", preset="gpu")
    with pytest.raises(UserError, match="device"):
        TrainConfig(data="x.h5", device="tpu")
    with pytest.raises(UserError, match="unknown PolicyConfig"):
        TrainConfig(data="x.h5", policy={"depth": 3})
    with pytest.raises(UserError, match="primitive_balance"):
        TrainConfig(data="x.h5", primitive_balance=1.5)
    with pytest.raises(UserError, match="end_windows"):
        TrainConfig(data="x.h5", end_windows="trim")
    with pytest.raises(UserError, match="deliberate"):
        TrainConfig(data="x.h5", deliberate="drop")
    cfg = TrainConfig(data="x.h5", modalities="tactile,proprio")
    assert cfg.policy_config().modalities == (names.PROPRIO, names.TACTILE)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_validation_metrics_are_reproducible(demo_file: Path) -> None:
    from test_policy import small_policy

    from cmaskill.train import validation_metrics

    policy = small_policy((names.PROPRIO,))
    ds = WindowDataset(demo_file, [names.PROPRIO], mask="valid")
    idx = list(range(0, len(ds), 3))
    first = validation_metrics(policy, ds, idx, batch_size=8, mse_items=4)
    assert first == validation_metrics(policy, ds, idx, batch_size=8, mse_items=4)
    assert all(v > 0 for v in first)


def test_init_from_starts_from_the_other_runs_ema_weights(demo_file: Path, tmp_path: Path) -> None:
    source = tmp_path / "source"
    train(tiny_cfg(demo_file, source, steps=4), progress=False)
    src = DiffusionPolicy.load(source).state_dict()
    # a vanishing lr keeps the weights where they started: the source's EMA net (and its normaliser)
    tuned = train(tiny_cfg(demo_file, tmp_path / "tuned", lr=1e-12, init_from=str(source)), progress=False)
    fresh = train(tiny_cfg(demo_file, tmp_path / "fresh", lr=1e-12), progress=False)
    got, scratch = tuned.policy.state_dict(), fresh.policy.state_dict()
    ema_keys = [k for k in src if k.startswith("ema_net.")]
    assert ema_keys and all(torch.allclose(got[k], src[k], atol=1e-6) for k in ema_keys)
    assert all(torch.allclose(got["net." + k[len("ema_net.") :]], src[k], atol=1e-6) for k in ema_keys)
    assert not all(torch.allclose(scratch[k], src[k], atol=1e-6) for k in ema_keys)
    assert tuned.policy.metadata["init_steps_trained"] == 4
    # a subset of the source's modalities starts from the source's weights for those
    sub = train(
        tiny_cfg(demo_file, tmp_path / "sub", modalities="proprio", lr=1e-12, init_from=str(source)),
        progress=False,
    ).policy.state_dict()
    assert torch.allclose(
        sub["ema_net.cma.layers.0.attn.qkv.weight"], src["ema_net.cma.layers.0.attn.qkv.weight"]
    )
    assert not any(".encoders.tactile." in k for k in sub)
    # ... but not a superset: the source lacks the weights
    sub_run = str(tmp_path / "sub")
    with pytest.raises(UserError, match="init-from .* modalities"):
        train(tiny_cfg(demo_file, tmp_path / "other", init_from=sub_run), progress=False)
    with pytest.raises(UserError, match="not a policy checkpoint"):
        tiny_cfg(demo_file, tmp_path / "x", init_from=str(tmp_path))


def test_primitive_balance_gives_each_label_its_stated_share() -> None:
    labels = np.array([0] * 60 + [1] * 30 + [2] * 10)
    for balance, expected in ((0.5, np.sqrt([0.6, 0.3, 0.1])), (1.0, np.ones(3))):
        w = balanced_window_weights(labels, balance)
        share = np.array([w[labels == k].sum() for k in range(3)])
        assert np.allclose(share / share.sum(), expected / expected.sum())
    assert balanced_window_weights(labels, 0.0) is None  # plain shuffling
    assert balanced_window_weights(np.full(5, 3), 1.0) is None  # one label: nothing to balance
    assert balanced_window_weights(np.array([0, -1, 1]), 1.0) is None  # unknown labels


def test_weighted_sampler_repeats_per_seed_and_epoch_and_follows_the_weights() -> None:
    labels = np.array([0] * 90 + [1] * 10)
    sampler = WeightedWindowSampler(balanced_window_weights(labels, 1.0), 2000, seed=3)
    first = list(sampler)
    assert len(first) == len(sampler) == 2000 and first == list(sampler)
    assert abs(np.mean(labels[first]) - 0.5) < 0.05  # the rare label drawn as often as the common one
    sampler.set_epoch(1)
    assert list(sampler) != first
    other_rank = WeightedWindowSampler(sampler.weights.numpy(), 2000, seed=3, rank=1)
    assert list(other_rank) != first


def test_the_resolved_balance_is_saved_with_the_run(demo_file: Path, tmp_path: Path) -> None:
    train(tiny_cfg(demo_file, tmp_path / "bal", steps=2, primitive_balance=1.0), progress=False)
    doc = json.loads((tmp_path / "bal" / "config.json").read_text())
    assert doc["resolved"]["primitive_balance"] == 1.0


def test_end_windows_drop_trains_only_on_windows_with_recorded_executed_actions(
    demo_file: Path, tmp_path: Path
) -> None:
    pad = train(tiny_cfg(demo_file, tmp_path / "pad", steps=1, end_windows="pad"), progress=False)
    drop = train(tiny_cfg(demo_file, tmp_path / "drop", steps=1), progress=False)  # the default
    assert pad.steps == drop.steps == 1
    docs = [json.loads((tmp_path / name / "config.json").read_text()) for name in ("pad", "drop")]
    n_exec = docs[1]["policy"]["n_action_steps"]
    demos = WindowDataset(demo_file, [names.PROPRIO], mask="train")
    dropped = int(np.minimum(demos.lengths, n_exec - 1).sum())
    assert docs[0]["train_windows"] - docs[1]["train_windows"] == dropped > 0
    assert docs[0]["valid_windows"] == docs[1]["valid_windows"]  # validation is the same either way
    assert docs[1]["train"]["end_windows"] == "drop"
    # demos without deliberate steps (this file's) keep every window with deliberate="skip"
    skip = train(
        tiny_cfg(demo_file, tmp_path / "skip", steps=1, end_windows="pad", deliberate="skip"), progress=False
    )
    assert skip.steps == 1
    doc = json.loads((tmp_path / "skip" / "config.json").read_text())
    assert doc["train_windows"] == docs[0]["train_windows"] and doc["train"]["deliberate"] == "skip"
