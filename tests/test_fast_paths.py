"""Fast paths against the plain computations they replace: U-Net GEMM convs and precomputed FiLM,
the exact DDIM update, the sampler loop, training steps, and a checkpoint saved before them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from cmaskill.errors import UserError
from cmaskill.models import tracing
from cmaskill.models.unet import ConditionalUnet1D, PointwiseConv1d, SameConv1d
from cmaskill.policy import DiffusionPolicy, ddim_steps
from cmaskill_sim import names

OLD_POLICY = Path(__file__).parent / "data" / "policy_2026-12-21"
# fp32 rewrites of the same function (another GEMM, a fused multiply-add, FiLM terms as S-row GEMMs)
# differ from the plain computation by float rounding only: well under this, on outputs of size ~1
ATOL = 2e-5


def small_unet(film_scale: bool = True) -> ConditionalUnet1D:
    torch.manual_seed(0)
    return ConditionalUnet1D(10, 24, step_embed_dim=16, down_dims=(16, 128, 256), film_scale=film_scale)


@pytest.mark.parametrize("batch", [1, 8])
@pytest.mark.parametrize("film_scale", [True, False])
def test_film_plan_forward_matches_the_plain_forward(batch: int, film_scale: bool) -> None:
    unet = small_unet(film_scale).eval()
    cond = torch.randn(batch, 24)
    steps = torch.tensor([90, 40, 0])
    x = torch.randn(batch, 16, 10)
    with torch.no_grad():
        plan = unet.film_plan(cond, steps)
        for i, t in enumerate(steps):
            plain = unet(x, t, cond)
            fast = unet(x, None, None, films=plan[i])
            assert torch.allclose(fast, plain, atol=ATOL), (i, (fast - plain).abs().max())
    assert len(plan) == 3 and len(plan[0]) == len(unet.blocks())


@pytest.mark.parametrize(
    ("c_in", "c_out", "t", "stride"), [(128, 64, 8, 1), (16, 32, 16, 1), (64, 64, 16, 2)]
)
def test_gemm_convs_match_torch_convs(c_in: int, c_out: int, t: int, stride: int) -> None:
    torch.manual_seed(0)
    conv = SameConv1d(c_in, c_out, 3 if stride == 2 else 5, stride=stride)
    point = PointwiseConv1d(c_in, c_out)
    for batch in (1, 8):
        x = torch.randn(batch, c_in, t)
        with torch.no_grad():
            assert conv.uses_gemm(x)
            want = F.conv1d(x, conv.weight, conv.bias, stride=stride, padding=conv.padding[0])
            assert torch.allclose(conv(x), want, atol=ATOL)
            assert torch.allclose(point(x), F.conv1d(x, point.weight, point.bias), atol=ATOL)


def test_training_steps_with_and_without_the_gemm_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Three SGD steps of the U-Net: the GEMM convs (training over <= 4 steps) against torch's convs.
    (Not Adam: its per-parameter normalisation turns rounding-level differences in near-zero
    gradients into lr-sized steps, which would hide whether the gradients themselves agree.)"""
    x, cond = torch.randn(8, 16, 10), torch.randn(8, 24)
    steps = torch.randint(0, 100, (8,), generator=torch.Generator().manual_seed(0))

    def train(gemm: bool) -> tuple[list[float], list[torch.Tensor]]:
        monkeypatch.setattr(SameConv1d, "GEMM_MAX_TRAIN_STEPS", 4 if gemm else 0)
        unet = small_unet()
        opt = torch.optim.SGD(unet.parameters(), lr=0.05, momentum=0.9)
        losses = []
        for _ in range(3):
            loss = F.mse_loss(unet(x, steps, cond), x)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        return losses, [p.detach().clone() for p in unet.parameters()]

    fast_losses, fast_params = train(True)
    plain_losses, plain_params = train(False)
    assert fast_losses == pytest.approx(plain_losses, abs=1e-5)
    for a, b in zip(fast_params, plain_params, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("n", [1, 3, 10, 16])
def test_ddim_steps_are_bit_identical_to_diffusers(n: int) -> None:
    from diffusers import DDIMScheduler

    sched = DDIMScheduler(
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        prediction_type="epsilon",
        set_alpha_to_one=True,
        steps_offset=0,
    )
    g = torch.Generator().manual_seed(n)
    steps = ddim_steps(sched, n)
    assert [int(s.timestep) for s in steps] == sched.timesteps.tolist()
    for step in steps:
        sample, eps = 2 * torch.randn(4, 16, 10, generator=g), torch.randn(4, 16, 10, generator=g)
        assert torch.equal(step.apply(eps, sample), sched.step(eps, step.timestep, sample).prev_sample)


def plain_sample(policy: DiffusionPolicy, obs: dict, seed: int) -> torch.Tensor:
    """The sampler as written before the fast path: the U-Net on the full condition at every step,
    diffusers' DDIM step, the medoid of ``plan_samples`` draws."""
    net = policy.ema_net
    with torch.no_grad():
        cond, _, _ = net.encode(policy._prepare_obs(obs))
        k = policy.config.plan_samples
        cond = cond.repeat_interleave(k, dim=0)
        traj = torch.randn(
            (cond.shape[0], policy.config.horizon, policy.config.action_dim),
            generator=torch.Generator().manual_seed(seed),
        )
        sched = policy.sample_scheduler
        sched.set_timesteps(policy.config.num_inference_steps)
        for t in sched.timesteps:
            traj = sched.step(net.unet(traj, t, cond), t, traj).prev_sample
        if k > 1:
            traj = policy._medoid(traj.view(-1, k, *traj.shape[1:]))
        return policy.normalizer.unnormalize("action", traj)


def old_window(policy: DiffusionPolicy, batch: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = {}
    for m in names.MODALITIES:
        shape = policy.shape_meta[m]
        if m in names.CAMERAS:
            obs[m] = torch.randint(0, 256, (batch, 2, *shape), generator=g, dtype=torch.uint8)
        else:
            obs[m] = torch.randn((batch, 2, *shape), generator=g)
    return obs


@pytest.mark.parametrize("draws", [1, 4])
def test_sampler_matches_the_plain_sampler(draws: int) -> None:
    policy = DiffusionPolicy.load(OLD_POLICY).set_sampler(plan_samples=draws)
    obs = old_window(policy, 2, seed=11)
    fast = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(12))
    assert torch.allclose(fast, plain_sample(policy, obs, 12), atol=ATOL)


def test_a_checkpoint_saved_before_the_fast_paths_gives_the_same_outputs() -> None:
    """tests/data/policy_2026-12-21 was saved by the code before these fast paths, with the outputs it
    gave on fixed inputs (its make.py): the parameter names load strictly and the outputs agree."""
    expected = json.loads((OLD_POLICY / "expected.json").read_text())
    policy = DiffusionPolicy.load(OLD_POLICY)
    obs = old_window(policy, 2, seed=3)
    chunk = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(chunk, torch.tensor(expected["chunk_1_draw"]), atol=ATOL)
    policy.set_sampler(plan_samples=4)
    chunk = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(5))
    assert torch.allclose(chunk, torch.tensor(expected["chunk_4_draws"]), atol=ATOL)
    weights = policy.attention(obs).modality_weights()
    assert torch.allclose(weights, torch.tensor(expected["attention"]), atol=1e-6)
    policy.net.train()
    batch = {
        "obs": old_window(policy, 3, seed=6),
        "action": torch.rand(3, 8, 10, generator=torch.Generator().manual_seed(7)) - 0.5,
    }
    torch.manual_seed(8)  # the training crop's random offsets
    loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(9))
    assert float(loss.detach()) == pytest.approx(expected["train_loss"], abs=1e-5)


def test_traced_sampler_is_bit_identical_and_follows_weight_updates(monkeypatch: pytest.MonkeyPatch) -> None:
    traces = []
    real_trace = torch.jit.trace

    def counting_trace(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        traces.append(args[0])
        return real_trace(*args, **kwargs)

    monkeypatch.setattr(torch.jit, "trace", counting_trace)
    policy = DiffusionPolicy.load(OLD_POLICY).set_sampler(plan_samples=3)
    obs = old_window(policy, 1, seed=13)

    def chunk(trace_after: int | None) -> torch.Tensor:
        monkeypatch.setattr(tracing, "TRACE_AFTER", trace_after)
        return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(14))

    eager = chunk(None)
    assert torch.equal(chunk(0), eager) and torch.equal(chunk(0), eager)
    assert len(traces) == 2  # the encoders + CMA and the U-Net, once per input signature, reused
    with torch.no_grad():  # an in-place update, as the EMA makes: the trace follows it
        for p in policy.ema_net.parameters():
            p.mul_(1.01)
    assert torch.equal(chunk(0), chunk(None)) and not torch.equal(chunk(0), eager)
    assert len(traces) == 2


def test_traced_unet_at_the_cpu_size_is_bit_identical(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    unet = ConditionalUnet1D(10, 1024, 128, (64, 128, 256)).eval()
    monkeypatch.setattr(tracing, "TRACE_AFTER", 0)
    with torch.no_grad():
        for batch in (1, 8):
            x = torch.randn(batch, 16, 10)
            films = unet.film_plan(torch.randn(batch, 1024), torch.tensor([50]))[0]
            assert torch.equal(unet.sampling_forward(x)(x, films), unet(x, None, None, films=films))


def test_bf16_training_is_opt_in_recorded_and_close_to_fp32() -> None:
    """PolicyConfig.train_bf16 (off by default) runs the training forward under bf16 autocast: the
    loss on the same batch and noise stays within 1 % of fp32's, the gradients point the
    same way, and the setting is saved with the policy."""
    fp32 = DiffusionPolicy.load(OLD_POLICY)
    assert fp32.config.train_bf16 is False  # configs saved before the field load with it off
    bf16 = DiffusionPolicy.load(OLD_POLICY)
    bf16.config.train_bf16 = True
    batch = {
        "obs": old_window(fp32, 8, seed=15),
        "action": torch.rand(8, 8, 10, generator=torch.Generator().manual_seed(16)) - 0.5,
    }
    grads = []
    for policy in (fp32, bf16):
        loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(17))
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in policy.net.parameters()]))
        policy.net.zero_grad()
        assert loss.dtype == torch.float32
        if policy is fp32:
            ref = float(loss.detach())
    assert float(loss.detach()) == pytest.approx(ref, rel=0.01) and float(loss.detach()) != ref
    assert F.cosine_similarity(grads[0], grads[1], dim=0) > 0.995
    assert bf16.config.to_dict()["train_bf16"] is True
    with pytest.raises(UserError, match="train_bf16"):
        type(bf16.config).from_dict({**bf16.config.to_dict(), "train_bf16": "yes"})


def test_replays_follow_replaced_parameters_and_never_stand_for_training_mode(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(tracing, "TRACE_AFTER", 0)
    policy = DiffusionPolicy.load(OLD_POLICY)
    obs = old_window(policy, 1, seed=18)

    def chunk() -> torch.Tensor:
        return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(19))

    before = chunk()
    head = policy.ema_net.unet.final[1]
    head.bias = torch.nn.Parameter(head.bias.detach() + 0.5)  # a new parameter object
    after = chunk()
    monkeypatch.setattr(tracing, "TRACE_AFTER", None)
    assert torch.equal(after, chunk()) and not torch.equal(after, before)
    monkeypatch.setattr(tracing, "TRACE_AFTER", 0)
    policy.net.train()  # random crops: every call draws new ones, so no trace may stand for them
    with torch.no_grad():
        first, second = (policy.net.encode(policy._prepare_obs(obs))[0] for _ in range(2))
    assert not torch.equal(first, second)


def test_a_traced_policy_is_freed_when_dropped(monkeypatch: pytest.MonkeyPatch) -> None:
    """The traces live beside the networks, not in them: a study that loads policy after policy must
    not keep every one alive."""
    import gc
    import weakref

    monkeypatch.setattr(tracing, "TRACE_AFTER", 0)
    policy = DiffusionPolicy.load(OLD_POLICY)
    obs = old_window(policy, 1, seed=20)
    for _ in range(2):
        policy.predict_action_chunk(obs)
    alive = weakref.ref(policy.ema_net)
    del policy
    gc.collect()
    assert alive() is None
