"""Modality dropout and masking: the dropout masks, the learned absent tokens, ``set_mask`` (with the
traced and the eager encoder), training with ``--modality-dropout`` (saved, trained, resumable), and
a checkpoint saved before masking existed, which loads and runs unchanged and refuses to be masked."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_policy import small_policy, window
from test_train_fakes import write_demo_file

from cmaskill.errors import UserError
from cmaskill.models import tracing
from cmaskill.policy import DiffusionPolicy, PolicyConfig, check_mask, dropout_mask
from cmaskill.train import TrainConfig, train
from cmaskill_sim import names

OLD_POLICY = Path(__file__).parent / "data" / "policy_2026-12-21"
TINY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}


def masking_policy(seed: int = 0) -> DiffusionPolicy:
    """small_policy with absent tokens (as training with modality dropout builds it)."""
    plain = small_policy(seed=seed)
    torch.manual_seed(seed)
    cfg = PolicyConfig.from_dict({**plain.config.to_dict(), "mask_tokens": True})
    policy = DiffusionPolicy(cfg, plain.shape_meta, plain.metadata)
    policy.normalizer.load_state_dict(plain.normalizer.state_dict())
    return policy.eval()


@pytest.mark.parametrize("p", [0.25, 0.6, 0.9])
def test_dropout_never_drops_every_modality_and_keeps_the_conditional_rate(p: float) -> None:
    drop = dropout_mask(20_000, 4, p, torch.Generator().manual_seed(0))
    assert drop.shape == (20_000, 4) and drop.dtype == torch.bool
    assert not drop.all(dim=1).any()
    # i.i.d. Bernoulli(p) conditioned on not all four: P(dropped) = (p - p^4) / (1 - p^4)
    want = (p - p**4) / (1 - p**4)
    assert drop.float().mean().item() == pytest.approx(want, abs=0.01)
    same = dropout_mask(20_000, 4, p, torch.Generator().manual_seed(0))
    assert torch.equal(drop, same)


def test_dropout_mask_rejects_bad_probabilities_and_single_modalities() -> None:
    for p in (-0.1, 1.0):
        with pytest.raises(UserError, match=r"\[0, 1\)"):
            dropout_mask(4, 4, p)
    with pytest.raises(UserError, match="at least 2 modalities"):
        dropout_mask(4, 1, 0.5)


def test_absent_tokens_have_the_token_shape_and_replace_the_masked_tokens() -> None:
    policy = masking_policy()
    d = policy.config.token_dim
    tokens = dict(policy.ema_net.absent_tokens.items())
    assert sorted(tokens) == sorted(names.MODALITIES)
    assert all(t.shape == (d,) and t.requires_grad is False for t in tokens.values())  # the EMA copy
    assert all(t.requires_grad for t in policy.net.absent_tokens.values())
    obs = policy._prepare_obs(window(3))
    net = policy.ema_net
    with torch.no_grad():
        full = net.encode_eager(obs)[0]
        masked = net.encode_eager(obs, masked=("front_rgb", "tactile"))[0]
        # a per-sample drop of the same modalities in every sample is the same computation
        drop = torch.tensor([[True, False, False, True]] * 3)
        dropped = net.encode_eager(obs, drop=drop)[0]
    assert full.shape == masked.shape == (3, 2 * 4 * d)
    assert not torch.allclose(full, masked)
    assert torch.allclose(masked, dropped, atol=1e-6)


def test_masked_encoders_are_not_run_and_masked_inputs_may_be_missing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    policy = masking_policy().set_mask(["front_rgb", "wrist_rgb"])

    def fail(*args: object) -> None:
        raise AssertionError("a masked modality's encoder ran")

    for m in names.CAMERAS:
        monkeypatch.setattr(policy.ema_net.encoders[m], "forward", fail)
    obs = {m: v for m, v in window(2).items() if m not in names.CAMERAS}
    chunk = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    assert chunk.shape == (2, policy.config.horizon, 10) and torch.isfinite(chunk).all()
    policy.reset()
    step = {m: v[0, 0].numpy() for m, v in obs.items()}  # an env observation without the cameras
    assert policy.select_action(step).shape == (10,)


def test_a_mask_changes_the_samples_and_unmasking_restores_them() -> None:
    policy = masking_policy()
    obs = window(2, seed=4)

    def chunk() -> torch.Tensor:
        return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(5))

    full = chunk()
    policy.set_mask(["proprio"])
    assert policy.mask == ("proprio",) and not torch.allclose(chunk(), full)
    policy.set_mask([])
    assert torch.equal(chunk(), full)


def test_the_traced_encoder_with_a_mask_is_bit_identical_to_the_eager_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    policy = masking_policy().set_mask(["wrist_rgb", "tactile"])
    obs = window(1, seed=6)

    def chunk(trace_after: int | None) -> torch.Tensor:
        monkeypatch.setattr(tracing, "TRACE_AFTER", trace_after)
        return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))

    eager = chunk(None)
    assert torch.equal(chunk(0), eager) and torch.equal(chunk(0), eager)
    policy.set_mask(["front_rgb"])  # another mask is another trace, not the first one replayed
    other = chunk(None)
    assert torch.equal(chunk(0), other) and not torch.equal(other, eager)


def test_bad_masks_are_one_line_errors() -> None:
    policy = masking_policy()
    with pytest.raises(UserError, match="cannot mask \\['sonar'\\]"):
        policy.set_mask(["sonar"])
    with pytest.raises(UserError, match="every modality"):
        policy.set_mask(list(names.MODALITIES))
    only_proprio = small_policy((names.PROPRIO, names.TACTILE))
    with pytest.raises(UserError, match="front_rgb"):
        check_mask(only_proprio.config, ["front_rgb"])
    # the empty coalition of an importance analysis: every modality masked, on request only
    policy.set_mask(list(names.MODALITIES), allow_all=True)
    batch = {"obs": window(3), "action": torch.rand(3, 16, 10) - 0.5}
    loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)


def test_a_checkpoint_saved_before_masking_loads_unchanged_and_refuses_a_mask() -> None:
    """tests/data/policy_2026-12-21 predates the absent tokens: its config has no mask_tokens, its
    weights load strictly without them (its outputs are checked in test_fast_paths), and a mask is
    refused with a line that names the training option."""
    policy = DiffusionPolicy.load(OLD_POLICY)
    assert policy.config.mask_tokens is False
    assert not any("absent_tokens" in k for k in policy.state_dict())
    with pytest.raises(UserError, match="--modality-dropout") as err:
        policy.set_mask(["tactile"])
    assert "\n" not in str(err.value)
    assert policy.set_mask([]).mask == ()


def test_bad_modality_dropout_settings_are_refused(tmp_path: Path) -> None:
    data = str(tmp_path / "none.h5")
    for bad in (-0.5, 1.0, "0.2"):
        with pytest.raises(UserError, match="--modality-dropout"):
            TrainConfig(data=data, modality_dropout=bad)
    with pytest.raises(UserError, match="at least 2 modalities"):
        TrainConfig(data=data, modalities="proprio", modality_dropout=0.25)
    cfg = TrainConfig(data=data, modality_dropout=0.25)
    assert cfg.policy_config().mask_tokens is True
    assert TrainConfig(data=data).policy_config().mask_tokens is False


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demo_file(tmp_path_factory.mktemp("data") / "demo.h5")


def run_config(data: Path, out: Path, **kw: object) -> TrainConfig:
    values: dict = dict(
        data=str(data),
        out=str(out),
        modalities="front_rgb,proprio,tactile",
        steps=6,
        batch_size=8,
        eval_every=0,
        checkpoint_every=0,
        val_items=8,
        mse_items=2,
        device="cpu",
        policy=TINY,
    )
    values.update(kw)
    return TrainConfig(**values)


def test_dropped_windows_train_the_absent_tokens() -> None:
    policy = masking_policy()
    policy.net.train()
    batch = {"obs": window(6), "action": torch.rand(6, 16, 10) - 0.5}
    loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(1), modality_dropout=0.6)
    loss.backward()
    grads = {m: policy.net.absent_tokens[m].grad for m in names.MODALITIES}
    assert all(g is not None and g.abs().sum() > 0 for g in grads.values())
    # without dropout nothing reaches them
    policy.net.zero_grad(set_to_none=True)
    loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    loss.backward()
    assert all(policy.net.absent_tokens[m].grad is None for m in names.MODALITIES)


def test_training_with_dropout_is_saved_and_the_policy_runs_masked(demo_file: Path, tmp_path: Path) -> None:
    result = train(run_config(demo_file, tmp_path / "drop", modality_dropout=0.5), progress=False)
    policy = DiffusionPolicy.load(result.policy_dir)
    assert policy.config.mask_tokens is True
    doc = json.loads((tmp_path / "drop" / "config.json").read_text())
    assert doc["train"]["modality_dropout"] == 0.5 and doc["policy"]["mask_tokens"] is True
    policy.set_mask(["front_rgb"])
    obs = {m: torch.as_tensor(v) for m, v in window(1, (names.PROPRIO, names.TACTILE)).items()}
    assert torch.isfinite(policy.predict_action_chunk(obs)).all()


def test_without_dropout_a_run_is_the_run_it_was_before(demo_file: Path, tmp_path: Path) -> None:
    """modality_dropout 0 draws nothing and builds no absent tokens: the same weights as a config that
    never mentions it."""
    a = train(run_config(demo_file, tmp_path / "a"), progress=False).policy
    b = train(run_config(demo_file, tmp_path / "b", modality_dropout=0.0), progress=False).policy
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and not any("absent" in k for k in sa)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_a_dropout_run_starts_from_a_run_without_dropout(demo_file: Path, tmp_path: Path) -> None:
    base = train(run_config(demo_file, tmp_path / "base"), progress=False)
    init = DiffusionPolicy.load(base.policy_dir)
    cfg = run_config(
        demo_file, tmp_path / "tuned", modality_dropout=0.25, init_from=str(tmp_path / "base"), steps=2
    )
    tuned = train(cfg, progress=False).policy
    assert tuned.config.mask_tokens is True and "net.absent_tokens.proprio" in tuned.state_dict()
    # and back: a run without dropout starts from the dropout run (its absent tokens are dropped)
    cfg = run_config(demo_file, tmp_path / "plain", init_from=str(tmp_path / "tuned"), steps=1)
    plain = train(cfg, progress=False).policy
    assert not any("absent" in k for k in plain.state_dict())
    assert init.config.mask_tokens is False
