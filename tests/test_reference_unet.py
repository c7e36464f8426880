"""The benchmarks' reference U-Net (benchmarks/reference_unet.py): the reference class's size, and the
same function as cmaskill's U-Net, so a ratio of their step times compares equal work."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest
import torch

from cmaskill.models.unet import ConditionalUnet1D


def reference_module() -> ModuleType:
    # benchmarks/ is a folder of scripts, not a package: load the file itself
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "reference_unet.py"
    spec = importlib.util.spec_from_file_location("reference_unet", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("down_dims", "expected"), [((64, 128, 256), 8_089_802), ((256, 512, 1024), 77_675_402)]
)
def test_reference_parameter_counts_equal_the_published_class(
    down_dims: tuple[int, ...], expected: int
) -> None:
    net = reference_module().ReferenceUnet1D(10, 1024, 128, down_dims, 5, 8)
    assert sum(p.numel() for p in net.parameters()) == expected


def test_reference_computes_what_cmaskills_unet_computes() -> None:
    torch.manual_seed(0)
    ref = reference_module().ReferenceUnet1D(10, 24, 16, (16, 32, 64), 5, 8)
    ours = ConditionalUnet1D(10, 24, 16, (16, 32, 64), 5, 8, True)
    # the same parameters in the same order (the reference names them differently)
    ref_params = list(ref.parameters())
    assert [p.shape for p in ref_params] == [p.shape for p in ours.parameters()]
    with torch.no_grad():
        for a, b in zip(ours.parameters(), ref_params, strict=True):
            a.copy_(b)
    x, cond, steps = torch.randn(4, 16, 10), torch.randn(4, 24), torch.tensor([0, 3, 50, 99])
    assert torch.allclose(ours(x, steps, cond), ref(x, steps, cond), atol=1e-5)


def test_reference_train_step_lowers_the_loss() -> None:
    _, step = reference_module().reference_train_step((16, 32, 64), batch=8)
    losses = [step() for _ in range(5)]
    assert losses[-1] < losses[0]
