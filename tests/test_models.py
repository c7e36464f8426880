"""Networks: U-Net parameter parity with the reference, CMA attention weights, encoders, R3M loading."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cmaskill.errors import UserError
from cmaskill.models.cma import CrossModalityAttention, SelfAttention
from cmaskill.models.encoders import (
    ConvImageEncoder,
    R3MImageEncoder,
    ResNet18Trunk,
    load_r3m_state_dict,
    state_dict_hash,
)
from cmaskill.models.unet import ConditionalUnet1D
from cmaskill.normalizer import MinMaxNormalizer
from cmaskill_sim import names


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(
    ("down_dims", "expected"), [((256, 512, 1024), 77_675_402), ((64, 128, 256), 8_089_802)]
)
def test_unet_parameter_count_matches_reference(down_dims: tuple[int, ...], expected: int) -> None:
    unet = ConditionalUnet1D(
        10, 1024, step_embed_dim=128, down_dims=down_dims, kernel_size=5, n_groups=8, film_scale=True
    )
    assert n_params(unet) == expected


def test_unet_shapes_and_conditioning() -> None:
    torch.manual_seed(0)
    unet = ConditionalUnet1D(10, 32, step_embed_dim=16, down_dims=(16, 32, 64))
    x = torch.randn(3, 16, 10)
    cond = torch.randn(3, 32)
    y = unet(x, torch.tensor([1, 50, 99]), cond)
    assert y.shape == x.shape
    # both the step and the global condition must change the output
    assert not torch.allclose(y, unet(x, torch.tensor([2, 50, 99]), cond))
    assert not torch.allclose(y, unet(x, torch.tensor([1, 50, 99]), cond + 1))
    # the sampling path (global FiLM terms precomputed once) computes the same function
    films = unet.precompute_global(cond)
    assert torch.allclose(unet(x, torch.tensor([1, 50, 99]), None, global_films=films), y, atol=1e-5)
    with pytest.raises(ValueError, match="divisible"):
        unet(torch.randn(1, 10, 10), 0, torch.randn(1, 32))


def test_gemm_conv_path_matches_conv1d() -> None:
    from cmaskill.models.unet import SameConv1d

    conv = SameConv1d(128, 64, 5)
    x = torch.randn(1, 128, 8)
    with torch.no_grad():
        fast = conv(x)  # GEMM path: no grad, small
    assert torch.allclose(fast, torch.nn.functional.conv1d(x, conv.weight, conv.bias, padding=2), atol=1e-5)
    # training over <= 4 steps also takes the GEMM path: same output and the same gradients
    x = torch.randn(6, 128, 4, requires_grad=True)
    assert conv.uses_gemm(x) and not conv.uses_gemm(torch.randn(6, 128, 8))
    g = torch.randn(6, 64, 4)
    conv(x).backward(g)
    grads = [t.grad.clone() for t in (x, conv.weight, conv.bias)]
    for t in (x, conv.weight, conv.bias):
        t.grad = None
    torch.nn.functional.conv1d(x, conv.weight, conv.bias, padding=2).backward(g)
    for got, t in zip(grads, (x, conv.weight, conv.bias), strict=True):
        assert torch.allclose(got, t.grad, atol=1e-4)


def test_self_attention_returns_softmax_weights() -> None:
    torch.manual_seed(0)
    attn = SelfAttention(32, heads=4)
    x = torch.randn(2, 6, 32)
    out, w = attn(x)
    assert out.shape == (2, 6, 32) and w.shape == (2, 4, 6, 6)
    assert torch.allclose(w.sum(-1), torch.ones(2, 4, 6), atol=1e-6)
    # recompute softmax(QK^T / sqrt(d_k)) by hand from the projection weights
    q, k, _ = attn.qkv(x).chunk(3, dim=-1)
    q = q.view(2, 6, 4, 8).transpose(1, 2)
    k = k.view(2, 6, 4, 8).transpose(1, 2)
    ref = torch.softmax(q @ k.transpose(-1, -2) / 8**0.5, dim=-1)
    assert torch.allclose(w, ref, atol=1e-6)


def test_cma_token_order_and_weights() -> None:
    mods = (names.FRONT_RGB, names.PROPRIO, names.TACTILE)
    cma = CrossModalityAttention(mods, obs_steps=2, dim=32, layers=2, heads=8)
    out, weights = cma(torch.randn(5, 2, 3, 32))
    assert out.shape == (5, 6, 32)
    assert len(weights) == 2 and weights[-1].shape == (5, 8, 6, 6)
    assert torch.allclose(weights[-1].mean(1).sum(-1), torch.ones(5, 6), atol=1e-6)
    assert cma.token_modalities == [*mods, *mods]
    assert cma.token_steps == [0, 0, 0, 1, 1, 1]


def test_conv_encoder_any_leading_dims() -> None:
    enc = ConvImageEncoder(out_dim=16, width=8)
    img = torch.randint(0, 255, (2, 3, 24, 24, 3), dtype=torch.uint8)
    assert enc(img).shape == (2, 3, 16)


def test_normalizer_range_constant_dims_and_inverse() -> None:
    norm = MinMaxNormalizer()
    lo = torch.tensor([0.0, -2.0, 5.0])
    hi = torch.tensor([1.0, 2.0, 5.0])  # last dim constant
    norm.fit("x", lo.numpy(), hi.numpy())
    y = norm.normalize("x", torch.stack([lo, hi]))
    assert torch.allclose(y[:, :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    assert torch.allclose(y[:, 2], torch.zeros(2))  # constant dim: scale 1, shifted to 0
    x = torch.randn(4, 3)
    assert torch.allclose(norm.unnormalize("x", norm.normalize("x", x)), x, atol=1e-6)


def official_r3m_file(path: Path, seed: int = 0) -> Path:
    """A file in the official R3M format (random weights): {'r3m': {'module.convnet.*', lang keys}}."""
    torch.manual_seed(seed)
    trunk = ResNet18Trunk()
    for p in trunk.parameters():
        torch.nn.init.normal_(p, std=0.05)
    state = {f"module.convnet.{k}": v for k, v in trunk.state_dict().items()}
    state["module.lang_enc.model.weight"] = torch.randn(4, 4)
    state["module.lang_rew.0.weight"] = torch.randn(4, 4)
    torch.save({"r3m": state}, path)
    return path


def test_r3m_loads_official_format_and_features(tmp_path: Path) -> None:
    path = official_r3m_file(tmp_path / "model.pt")
    state = load_r3m_state_dict(path)
    assert not any(k.startswith(("lang", "module")) for k in state)
    enc = R3MImageEncoder(out_dim=16)
    enc.features.convnet.load_state_dict(state)
    assert all(not p.requires_grad for p in enc.features.parameters())
    enc.train()
    assert not enc.features.training  # frozen BatchNorm statistics
    img = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    feats = enc.features(img)
    assert feats.shape == (2, 512)
    # precomputed features give the same token as pixels
    assert torch.allclose(enc(img), enc(feats), atol=1e-6)
    assert state_dict_hash(state) == state_dict_hash(load_r3m_state_dict(path))


def test_r3m_bad_files_are_user_errors(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        load_r3m_state_dict(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="cannot read"):
        load_r3m_state_dict(tmp_path / "junk.pt")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(UserError, match="'r3m'"):
        load_r3m_state_dict(tmp_path / "other.pt")
    torch.save({"r3m": {"module.convnet.conv1.weight": torch.zeros(64, 3, 7, 7)}}, tmp_path / "part.pt")
    with pytest.raises(UserError, match="missing"):
        load_r3m_state_dict(tmp_path / "part.pt")


def test_conv_encoder_random_crop_in_training_centre_crop_in_eval() -> None:
    torch.manual_seed(0)
    enc = ConvImageEncoder(out_dim=16, width=8, crop_ratio=0.75)
    img = torch.randint(0, 255, (4, 32, 32, 3), dtype=torch.uint8)
    enc.eval()
    assert torch.equal(enc(img), enc(img))  # centre crop: deterministic
    pixels = torch.rand(4, 32, 32, 3)  # the crop works on (N, H, W, 3) pixels
    assert torch.equal(enc._crop(pixels), pixels[:, 4:28, 4:28])
    enc.train()
    assert not torch.equal(enc(img), enc(img))  # random crops differ
