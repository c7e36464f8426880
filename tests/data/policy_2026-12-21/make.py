"""How this folder was made: run from a checkout of the code before the 2026-12-21 sampler and encoder
fast paths (``PYTHONPATH=<that checkout> python make.py <folder>``). It saves a tiny seeded policy
(config.json, model.safetensors) and, in expected.json, what that code computed on fixed inputs; the
test tests/test_fast_paths.py loads the folder with the current code and compares."""

import json
import sys

import numpy as np
import torch

from cmaskill.policy import DiffusionPolicy, PolicyConfig
from cmaskill_sim import names

SHAPES = {
    names.FRONT_RGB: [16, 16, 3],
    names.WRIST_RGB: [16, 16, 3],
    names.PROPRIO: [16],
    names.TACTILE: [38],
}


def window(batch: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = {}
    for m in names.MODALITIES:
        if m in names.CAMERAS:
            obs[m] = torch.randint(0, 256, (batch, 2, *SHAPES[m]), generator=g, dtype=torch.uint8)
        else:
            obs[m] = torch.randn((batch, 2, *SHAPES[m]), generator=g)
    return obs


def main(out: str) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = PolicyConfig(
        down_dims=(8, 16),
        token_dim=8,
        cma_heads=2,
        conv_width=4,
        step_embed_dim=8,
        n_groups=4,
        horizon=8,
        n_action_steps=4,
        crop_ratio=0.875,
    )
    policy = DiffusionPolicy(cfg, SHAPES, {"preset": "test"})
    rng = np.random.default_rng(0)
    stats = {
        m: (rng.uniform(-1, 0, SHAPES[m]), rng.uniform(1, 2, SHAPES[m]))
        for m in (names.PROPRIO, names.TACTILE)
    }
    stats["action"] = (np.full(10, -0.5), np.full(10, 0.5))
    policy.fit_normalizer(stats)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # weights away from their initialisation, and an EMA that differs from them
        for p in policy.net.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    policy.update_ema(5)
    policy.save(out)
    policy = DiffusionPolicy.load(out)
    obs = window(2, 3)
    res = {
        "chunk_1_draw": policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(4)).tolist()
    }
    policy.set_sampler(plan_samples=4)
    res["chunk_4_draws"] = policy.predict_action_chunk(
        obs, generator=torch.Generator().manual_seed(5)
    ).tolist()
    policy.set_sampler(plan_samples=1)
    res["attention"] = policy.attention(obs).modality_weights().tolist()
    policy.net.train()
    batch = {
        "obs": window(3, 6),
        "action": torch.rand(3, 8, 10, generator=torch.Generator().manual_seed(7)) - 0.5,
    }
    torch.manual_seed(8)  # the training crop's random offsets
    loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(9))
    res["train_loss"] = float(loss.detach())
    with open(f"{out}/expected.json", "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
