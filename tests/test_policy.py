"""DiffusionPolicy: loss and one optimiser step, sampling, select_action queue, attention, save/load."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cmaskill.errors import UserError
from cmaskill.policy import DiffusionPolicy, PolicyConfig, ema_decay, state_dict_for_modalities
from cmaskill_sim import names

SHAPES = {
    names.FRONT_RGB: [24, 24, 3],
    names.WRIST_RGB: [24, 24, 3],
    names.PROPRIO: [16],
    names.TACTILE: [38],
}


def small_policy(modalities: tuple[str, ...] = names.MODALITIES, seed: int = 0) -> DiffusionPolicy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(
        modalities=modalities, down_dims=(16, 32, 64), token_dim=32, conv_width=8, step_embed_dim=16
    )
    policy = DiffusionPolicy(cfg, {m: SHAPES[m] for m in modalities}, {"preset": "test"})
    rng = np.random.default_rng(seed)
    stats = {
        m: (rng.uniform(-1, 0, SHAPES[m]), rng.uniform(1, 2, SHAPES[m]))
        for m in (names.PROPRIO, names.TACTILE)
    }
    stats["action"] = (np.full(10, -0.5), np.full(10, 0.5))
    policy.fit_normalizer({k: v for k, v in stats.items() if k in policy.normalizer.keys})
    return policy


def window(
    batch: int, modalities: tuple[str, ...] = names.MODALITIES, seed: int = 0
) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = {}
    for m in modalities:
        if m in names.CAMERAS:
            obs[m] = torch.randint(0, 256, (batch, 2, *SHAPES[m]), generator=g, dtype=torch.uint8)
        else:
            obs[m] = torch.randn((batch, 2, *SHAPES[m]), generator=g)
    return obs


def test_one_step_finite_loss_and_params_change() -> None:
    policy = small_policy()
    batch = {"obs": window(4), "action": torch.rand(4, 16, 10) - 0.5}
    opt = torch.optim.AdamW(policy.net.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in policy.net.parameters()]
    loss, info = policy.compute_loss(batch)
    assert torch.isfinite(loss) and info["loss"] == pytest.approx(float(loss.detach()))
    loss.backward()
    opt.step()
    changed = sum(not torch.equal(a, p) for a, p in zip(before, policy.net.parameters(), strict=True))
    assert changed > 0.9 * len(before)


def test_fixed_generator_gives_fixed_loss() -> None:
    policy = small_policy()
    batch = {"obs": window(4), "action": torch.rand(4, 16, 10)}
    a, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(3))
    b, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(3))
    c, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(4))
    assert float(a) == float(b) and float(a) != float(c)


def test_predict_chunk_shape_and_units() -> None:
    policy = small_policy()
    chunk = policy.predict_action_chunk(window(3), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, 16, 10)
    # clip_sample keeps normalised samples in [-1, 1]: env units within the fitted action range
    assert float(chunk.min()) >= -0.5 - 1e-5 and float(chunk.max()) <= 0.5 + 1e-5


def test_plan_samples_runs_the_medoid_of_the_draws() -> None:
    policy = small_policy()
    w = window(1)
    # k = 1 is the plain sampler: a batch of one noise draw
    one = policy.predict_action_chunk(w, generator=torch.Generator().manual_seed(3))
    policy.set_sampler(plan_samples=5)
    picked = policy.predict_action_chunk(w, generator=torch.Generator().manual_seed(3))
    assert picked.shape == one.shape == (1, 16, 10)
    # the same 5 draws, sampled as 5 copies of the window with one draw each
    policy.set_sampler(plan_samples=1)
    draws = policy.predict_action_chunk(
        {m: v.repeat(5, *[1] * (v.dim() - 1)) for m, v in w.items()},
        generator=torch.Generator().manual_seed(3),
    )
    executed = policy.normalizer.normalize("action", draws)[:, 1:9].flatten(1)
    medoid = int(torch.cdist(executed, executed).sum(1).argmin())
    assert torch.allclose(picked[0], draws[medoid], atol=1e-5)
    assert not torch.allclose(draws[0], draws[1], atol=1e-3)  # the draws differ, so the pick matters


def test_medoid_ignores_an_outlier_and_the_unexecuted_actions() -> None:
    policy = small_policy()
    samples = torch.zeros(1, 4, 16, 10)
    samples[0, 1, 1:9, 0] = 0.1  # central among 0, 0.1, 0.3 on one axis and an outlier on another
    samples[0, 2, 1:9, 0] = 0.3
    samples[0, 3, 1:9, 1] = 5.0
    samples[0, :, 9:] = 100.0
    samples[0, 1, 9:] = 0.0  # an outlier in the actions never executed: must not count
    assert torch.equal(policy._medoid(samples), samples[:, 1])


def test_plan_samples_is_a_checked_sampler_setting() -> None:
    policy = small_policy()
    with pytest.raises(UserError, match="plan_samples=0 must be >= 1"):
        policy.set_sampler(plan_samples=0)
    assert policy.config.plan_samples == 1
    old = {k: v for k, v in policy.config.to_dict().items() if k != "plan_samples"}
    assert PolicyConfig.from_dict(old).plan_samples == 1  # checkpoints saved before the setting load


def test_attention_contract() -> None:
    mods = (names.WRIST_RGB, names.PROPRIO)
    policy = small_policy(mods)
    att = policy.attention(window(2, mods))
    assert att.weights.shape == (2, 4, 4)
    assert torch.allclose(att.weights.sum(-1), torch.ones(2, 4), atol=1e-5)
    assert att.embedding.shape == (2, 4, 32)
    assert att.token_modalities == [names.WRIST_RGB, names.PROPRIO] * 2
    assert att.token_steps == [0, 0, 1, 1]
    assert torch.allclose(att.modality_weights().sum(-1), torch.ones(2), atol=1e-5)


def test_select_action_queue_and_attention() -> None:
    policy = small_policy()
    calls = []
    original = policy._sample

    def counting(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        calls.append(1)
        return original(*args, **kwargs)

    policy._sample = counting  # type: ignore[method-assign]
    w = window(1)
    obs = {m: v[0, 0].numpy() for m, v in w.items()}
    obs[names.PARTS_POSES] = np.zeros(35, np.float32)  # extra keys are ignored
    policy.reset()
    actions = [policy.select_action(obs) for _ in range(17)]
    assert len(calls) == 3  # re-plans at steps 0, 8, 16
    assert all(a.shape == (10,) and a.dtype == np.float32 for a in actions)
    assert set(policy.last_attention) == set(names.MODALITIES)
    assert sum(policy.last_attention.values()) == pytest.approx(1.0, abs=1e-5)
    policy.reset()
    assert policy.last_attention is None
    with pytest.raises(UserError, match="tactile"):
        policy.select_action({k: v for k, v in obs.items() if k != names.TACTILE})


def test_prime_hands_over_the_history() -> None:
    """prime(previous steps) + select_action(now) plans on [previous..., now], as a training window
    that starts at a skill's first step holds them; the queue of the old plan is gone."""
    policy = small_policy((names.PROPRIO,))
    seen = []
    original = policy._sample

    def recording(window, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(window[names.PROPRIO][0, :, 0].copy())
        return original(window, *args, **kwargs)

    policy._sample = recording  # type: ignore[method-assign]
    obs = [{names.PROPRIO: np.full(16, float(i), np.float32)} for i in range(4)]
    policy.reset()
    policy.select_action(obs[0])  # leaves 7 queued actions
    policy.prime(obs[:3])
    policy.select_action(obs[3])
    assert len(seen) == 2 and seen[1].tolist() == [2.0, 3.0]  # replanned at once, on obs 2 and 3
    policy.prime([])
    policy.select_action(obs[1])
    assert seen[2].tolist() == [1.0, 1.0]  # no history: the first observation repeated


def test_state_dict_for_a_subset_of_modalities() -> None:
    """The weights of a 4-modality policy restricted to proprio + tactile load strictly into that
    network; its U-Net gives exactly the source's output with the dropped tokens' condition at zero."""
    source = small_policy()
    keep = (names.PROPRIO, names.TACTILE)
    target = small_policy(keep, seed=1)
    target.load_state_dict(state_dict_for_modalities(source, keep))  # strict: every key, every shape
    src, got = source.state_dict(), target.state_dict()
    assert all(torch.equal(got[k], src[k]) for k in got if ".encoders." in k or ".cma.layers." in k)
    assert torch.equal(got["net.cma.modality_embed"], src["net.cma.modality_embed"][[2, 3]])
    to, d = source.config.obs_steps, source.config.token_dim
    tokens = torch.randn(3, to, len(keep), d)
    full = torch.zeros(3, to, len(names.MODALITIES), d)
    full[:, :, 2:] = tokens  # proprio and tactile are the last two modalities in canonical order
    x, steps = torch.randn(3, source.config.horizon, 10), torch.tensor([0, 5, 9])
    with torch.no_grad():
        want = source.net.unet(x, steps, full.flatten(1))
        have = target.net.unet(x, steps, tokens.flatten(1))
    assert torch.allclose(have, want, atol=1e-5)
    with pytest.raises(UserError, match="subset"):
        state_dict_for_modalities(target, (names.FRONT_RGB,))


def test_save_load_predict_is_bit_exact(tmp_path: Path) -> None:
    policy = small_policy()
    # make the EMA differ from the trained net so both must round-trip
    with torch.no_grad():
        for p in policy.net.parameters():
            p.add_(0.01)
    policy.save(tmp_path / "ckpt", metadata={"steps_trained": 7})
    loaded = DiffusionPolicy.load(tmp_path / "ckpt")
    for (k, a), (k2, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b), k
    w = window(2)
    for use_ema in (True, False):
        a = policy.predict_action_chunk(w, generator=torch.Generator().manual_seed(1), use_ema=use_ema)
        b = loaded.predict_action_chunk(w, generator=torch.Generator().manual_seed(1), use_ema=use_ema)
        assert torch.equal(a, b)
    assert loaded.metadata["steps_trained"] == 7 and loaded.config == policy.config
    doc = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert doc["policy"]["modalities"] == list(names.MODALITIES)


def test_bad_checkpoints_are_user_errors(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not a policy checkpoint"):
        DiffusionPolicy.load(tmp_path)
    policy = small_policy()
    policy.save(tmp_path / "a")
    other = small_policy((names.PROPRIO,))
    other.save(tmp_path / "b")
    # weights of another architecture under a's config
    (tmp_path / "b" / "config.json").write_text((tmp_path / "a" / "config.json").read_text())
    with pytest.raises(UserError, match="does not match"):
        DiffusionPolicy.load(tmp_path / "b")
    (tmp_path / "a" / "config.json").write_text("{not json")
    with pytest.raises(UserError, match="cannot parse"):
        DiffusionPolicy.load(tmp_path / "a")


def test_config_validation_names_field() -> None:
    with pytest.raises(UserError, match="modalities"):
        PolicyConfig(modalities=("sonar",))
    with pytest.raises(UserError, match="horizon"):
        PolicyConfig(horizon=10)
    with pytest.raises(UserError, match="image_encoder"):
        PolicyConfig(image_encoder="vit")
    assert PolicyConfig(modalities=(names.TACTILE, names.FRONT_RGB)).modalities == (
        names.FRONT_RGB,
        names.TACTILE,
    )
    assert PolicyConfig.from_dict(PolicyConfig().to_dict()) == PolicyConfig()


def test_ema_decay_schedule() -> None:
    assert ema_decay(0) == 0.0
    assert 0 < ema_decay(10) < ema_decay(1000) <= 0.9999
    assert ema_decay(10**9) == 0.9999
