"""Small real data (slow): expert demos from the simulator -> tiny policy -> attend -> segment."""

from __future__ import annotations

import json

import pytest

from cli.main import run
from cmaskill.data.dataset import WindowDataset
from cmaskill.segment import io
from cmaskill_sim import names

pytestmark = pytest.mark.slow


def test_pipeline_on_simulated_expert_demos(tmp_path) -> None:
    import torch

    torch.set_num_threads(1)
    data = tmp_path / "demos.h5"
    assert run(["collect", "--n", "3", "--out", str(data), "--workers", "1", "--image-size", "32",
                "--no-progress", "--max-attempts", "6"]) == 0  # fmt: skip

    from cmaskill.policy import DiffusionPolicy, PolicyConfig

    mods = (names.WRIST_RGB, names.PROPRIO, names.TACTILE)
    ds = WindowDataset(data, list(mods), mask=None)
    cfg = PolicyConfig(modalities=mods, token_dim=32, cma_heads=4, down_dims=(16, 32), conv_width=8)
    policy = DiffusionPolicy(cfg, ds.shape_meta)  # untrained: tests the plumbing, not the science
    policy.fit_normalizer({k: ds.stats(k) for k in (names.PROPRIO, names.TACTILE, "action")})
    policy.save(tmp_path / "run" / "policy")

    att = tmp_path / "attention.h5"
    assert run(["attend", "--policy", str(tmp_path / "run"), "--data", str(data), "--out", str(att),
                "--figures", str(tmp_path / "att")]) == 0  # fmt: skip
    a = io.read_attention(att, data_path=data, fields=("modality_importance", "primitive"))
    assert len(a.demos) == 3
    assert all(len(a.arrays["primitive"][d]) == n for d, n in zip(ds.demo_keys, ds.lengths, strict=True))

    out = tmp_path / "segments.h5"
    assert run(["segment", "--attention", str(att), "--k", "6", "--data", str(data), "--out", str(out),
                "--figures", str(tmp_path / "seg"), "--tsne-points", "300"]) == 0  # fmt: skip
    res = json.loads((tmp_path / "seg" / "segment_results.json").read_text())
    rows = {(r["method"], r["features"]): r for r in res["rows"]}
    majority = res["best"]["mof_majority_class"]
    # the shared-order method on raw proprioception already beats labelling everything Screw
    assert rows[("ordered", "proprio")]["mof"] > majority + 5
    assert rows[("ordered", "proprio")]["n_segments_per_demo"] == 6
    # labels are accepted by the dataset reader (same demos, same lengths)
    labels = io.load_labels(out, data_path=data)
    assert len(WindowDataset(data, [names.PROPRIO], mask=None, labels=labels)) == int(ds.lengths.sum())
