"""`attend` with a FAKE policy that implements the attention contract, on a small fake demo file."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from cmaskill.attention import attend, importance, iter_windows, load_attention, select_demos
from cmaskill.data.dataset import WindowDataset
from cmaskill.data.episode import Episode
from cmaskill.data.writer import DemoWriter
from cmaskill.errors import UserError
from cmaskill_sim import names

MODS = (names.WRIST_RGB, names.PROPRIO, names.TACTILE)


def make_episode(seed: int, n: int) -> Episode:
    """An episode whose proprio depends on the primitive (so attention computed from it does too)."""
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.choice(np.arange(3, n - 3), size=5, replace=False))
    prim = np.searchsorted(cuts, np.arange(n), side="right").astype(np.int64)
    proprio = rng.normal(size=(n, names.PROPRIO_DIM)).astype(np.float32) * 0.3
    proprio[:, 0] += prim  # the fake policy reads this
    proprio[:, names.PROPRIO_SLICES["gripper_width"]] = 0.065
    obs = {
        names.WRIST_RGB: rng.integers(0, 255, size=(n, 8, 8, 3), dtype=np.uint8),
        names.PROPRIO: proprio,
        names.TACTILE: rng.random((n, names.TACTILE_DIM)).astype(np.float32),
    }
    return Episode(
        obs=obs,
        actions=rng.normal(size=(n, names.ACTION_DIM)).astype(np.float32),
        rewards=np.zeros(n, np.float32),
        dones=np.zeros(n, np.uint8),
        states=rng.normal(size=(n, 4)),
        primitive=prim,
        success=True,
        seed=seed,
    )


def write_demo_file(path: Path, n_demos: int = 6, seed: int = 0, env_args: dict | None = None) -> Path:
    w = DemoWriter.create(path, env_args or {"env_name": "fake"}, {"seed": seed})
    for i in range(n_demos):
        w.append(make_episode(seed * 100 + i, 30 + 3 * i), attempt=i)
    w.close()
    return path


class FakePolicy:
    """Attention contract: weights (B, L, L) rows summing to 1, embedding (B, L, D), token metadata.

    Every query attends with softmax(W proprio_t) (the newest step), so the pattern follows the
    primitive encoded in proprio[0]."""

    def __init__(self, modalities=MODS, obs_steps: int = 2, d: int = 4) -> None:
        self.config = SimpleNamespace(modalities=list(modalities), obs_steps=obs_steps)
        self.n_tok = len(modalities) * obs_steps
        self.w = np.random.default_rng(1).normal(size=(self.n_tok, names.PROPRIO_DIM)) * 2
        self.d = d
        self.calls = 0
        self.windows: list[dict] = []

    def attention(self, obs_window):
        self.calls += 1
        self.windows.append(obs_window)
        p = np.asarray(obs_window[names.PROPRIO])  # (B, To, 16)
        # a non-linear code of proprio[0] (the primitive) plus a small generic dependence on proprio
        freq = np.arange(1, self.n_tok + 1) * 0.9
        logits = 3 * np.cos(p[:, -1, :1] * freq) + 0.1 * p[:, -1] @ self.w.T  # (B, L)
        row = np.exp(logits - logits.max(1, keepdims=True))
        row /= row.sum(1, keepdims=True)
        weights = np.repeat(row[:, None, :], self.n_tok, axis=1)
        emb = np.repeat(p[:, :, None, : self.d], len(self.config.modalities), axis=2).reshape(
            len(p), self.n_tok, self.d
        )
        return SimpleNamespace(
            weights=torch.as_tensor(weights),
            embedding=torch.as_tensor(emb),
            token_modalities=[m for _ in range(self.config.obs_steps) for m in self.config.modalities],
            token_steps=[s for s in range(self.config.obs_steps) for _ in self.config.modalities],
        )


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> Path:
    return write_demo_file(tmp_path_factory.mktemp("data") / "demos.hdf5")


@pytest.fixture(scope="module")
def attended(demo_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("att")
    policy = FakePolicy()
    res = attend(
        policy, demo_file, demos="all", out=out / "attention.h5", figures_dir=out / "fig", batch_size=16
    )
    return res, out, policy


def test_importance_sums_to_one_and_follows_tokens() -> None:
    w = np.zeros((1, 4, 4))
    w[0, :, 1] = 1.0  # every query looks at token 1 = (step 0, modality b)
    tok, mod, steps = importance(w, ["a", "b", "a", "b"], [0, 0, 1, 1], ["a", "b"])
    np.testing.assert_allclose(tok, [[0, 1, 0, 0]])
    np.testing.assert_allclose(mod, [[0, 1]])
    np.testing.assert_allclose(steps, [[1, 0]])


def test_windows_are_repeat_padded(demo_file) -> None:
    ds = WindowDataset(demo_file, [names.PROPRIO], mask=None, obs_steps=2, horizon=2)
    batches = list(iter_windows(ds, "demo_1", 7))
    with h5py.File(demo_file, "r") as f:
        raw = f["data/demo_1/obs/proprio"][()]
    win = np.concatenate([np.asarray(b[names.PROPRIO]) for b in batches])
    assert win.shape == (len(raw), 2, names.PROPRIO_DIM)
    np.testing.assert_array_equal(win[0, 0], raw[0])  # step -1 clamps to 0
    np.testing.assert_array_equal(win[5], raw[4:6])


def test_attention_file_contents(attended, demo_file) -> None:
    res, out, policy = attended
    att = load_attention(out / "attention.h5", data_path=demo_file)
    assert att.demos == [f"demo_{i}" for i in range(6)] == res.demos
    assert att.modalities == list(MODS)
    with h5py.File(demo_file, "r") as f:
        for d in att.demos:
            n = int(f["data"][d].attrs["num_samples"])
            assert att.arrays["attention"][d].shape == (n, 6, 6)
            np.testing.assert_allclose(att.arrays["modality_importance"][d].sum(1), 1.0, rtol=1e-5)
            np.testing.assert_allclose(att.arrays["step_importance"][d].sum(1), 1.0, rtol=1e-5)
            np.testing.assert_array_equal(att.arrays["primitive"][d], f["data"][d]["primitive"][()])
    with h5py.File(out / "attention.h5", "r") as f:
        assert f["demos/demo_0/embedding"].shape == (30, 6 * 4)
        assert json.loads(f.attrs["token_modalities"]) == list(MODS) * 2
    assert policy.windows[0][names.WRIST_RGB].shape == (16, 2, 8, 8, 3)


def test_pattern_differs_and_beats_controls(attended) -> None:
    c = attended[0].classification
    assert c["accuracy_attention"] > c["chance_majority"] + 0.3
    assert c["accuracy_attention"] > c["accuracy_shuffled_labels"] + 0.3
    assert c["accuracy_shuffled_labels"] < c["chance_majority"] + 0.15


def test_reports_written(attended) -> None:
    res, out, _ = attended
    fig = out / "fig"
    for name in (
        "heatmap_demo_0.png",
        "attention_per_primitive.png",
        "attention_per_primitive.csv",
        "attention_per_primitive.md",
        "attention_summary.json",
    ):
        assert (fig / name).stat().st_size > 0, name
    rows = (fig / "attention_per_primitive.csv").read_text().splitlines()
    assert rows[0].startswith("primitive,frames," + ",".join(MODS))
    assert len(rows) == 1 + 6
    assert set(res.per_primitive) == set(names.PRIMITIVES)


def test_demo_selection(demo_file) -> None:
    assert select_demos(demo_file, "0,3") == ["demo_0", "demo_3"]
    with h5py.File(demo_file, "r") as f:
        valid = [v.decode() for v in f["mask/valid"][()]]
    assert select_demos(demo_file, "valid") == valid
    with pytest.raises(UserError, match="not a demo"):
        select_demos(demo_file, "0,99")


def test_attention_file_of_other_dataset_is_refused(attended, tmp_path) -> None:
    _, out, _ = attended
    other = write_demo_file(tmp_path / "other.hdf5", n_demos=3, seed=5)
    with pytest.raises(UserError, match="another dataset"):
        load_attention(out / "attention.h5", data_path=other)


def test_real_policy_through_cli_attend_then_segment(demo_file, tmp_path, capsys) -> None:
    """A tiny untrained DiffusionPolicy, saved and loaded as `cmaskill attend` does, then `segment`."""
    from cli.main import run
    from cmaskill.policy import DiffusionPolicy, PolicyConfig
    from cmaskill.segment import io

    ds = WindowDataset(demo_file, list(MODS), mask=None)
    cfg = PolicyConfig(
        modalities=MODS, token_dim=16, cma_heads=2, down_dims=(16, 32), conv_width=8, step_embed_dim=16
    )
    policy = DiffusionPolicy(cfg, ds.shape_meta)
    policy.fit_normalizer({k: ds.stats(k) for k in (names.PROPRIO, names.TACTILE, "action")})
    policy.save(tmp_path / "run" / "policy")
    att = tmp_path / "attention.h5"
    code = run(
        [
            "attend",
            "--policy",
            str(tmp_path / "run"),
            "--data",
            str(demo_file),
            "--demos",
            "0,2,4",
            "--out",
            str(att),
            "--figures",
            str(tmp_path / "fig"),
        ]
    )
    assert code == 0, capsys.readouterr()
    a = io.read_attention(att, data_path=demo_file)
    assert a.demos == ["demo_0", "demo_2", "demo_4"]
    w = a.arrays["attention"]["demo_0"]
    assert w.shape == (30, 6, 6)
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-4)  # rows of a softmax
    assert a.arrays["embedding"]["demo_0"].shape == (30, 6 * 16)
    summary = json.loads((tmp_path / "fig" / "attention_summary.json").read_text())
    assert 0.0 <= summary["classification"]["accuracy_attention_untrained"] <= 1.0  # the control ran
    code = run(
        [
            "segment",
            "--attention",
            str(att),
            "--k",
            "6",
            "--data",
            str(demo_file),
            "--out",
            str(tmp_path / "s.h5"),
            "--figures",
            str(tmp_path / "fig2"),
            "--tsne-points",
            "100",
            "--method",
            "ordered,kmeans",
            "--features",
            "embedding,proprio",
        ]
    )
    assert code == 0, capsys.readouterr()
    labels = io.load_labels(tmp_path / "s.h5", data_path=demo_file)
    assert sorted(labels) == ["demo_0", "demo_2", "demo_4"]
    # the label file is accepted by the dataset reader for exactly the demos it covers
    assert (
        len(WindowDataset(demo_file, [names.PROPRIO], mask=None, labels=labels | _rest(demo_file, labels)))
        > 0
    )


def _rest(demo_file: Path, labels: dict) -> dict:
    with h5py.File(demo_file, "r") as f:
        return {
            d: np.zeros(int(f["data"][d].attrs["num_samples"]), np.int64)
            for d in f["data"]
            if d not in labels
        }


def test_untrained_copy_reinitialises_trainable_weights_only(demo_file) -> None:
    import torch

    from cmaskill.attention import untrained_copy
    from cmaskill.policy import DiffusionPolicy, PolicyConfig

    ds = WindowDataset(demo_file, list(MODS), mask=None)
    cfg = PolicyConfig(
        modalities=MODS, token_dim=16, cma_heads=2, down_dims=(16, 32), conv_width=8, step_embed_dim=16
    )
    policy = DiffusionPolicy(cfg, ds.shape_meta)
    policy.fit_normalizer({k: ds.stats(k) for k in (names.PROPRIO, names.TACTILE, "action")})
    with torch.no_grad():
        for p in policy.ema_net.parameters():
            p.add_(1.0)  # "training"
    fresh = untrained_copy(policy, seed=0)
    a, b = policy.ema_net.state_dict(), fresh.ema_net.state_dict()
    changed = [k for k in a if not torch.equal(a[k], b[k])]
    assert len(changed) > 0.9 * len(list(policy.ema_net.parameters()))
    window = next(iter_windows(ds, "demo_0", 4))
    w = fresh.attention(window).weights
    assert w.shape == (4, 6, 6) and torch.allclose(w.sum(-1), torch.ones(4, 6), atol=1e-5)
    assert not torch.allclose(w, policy.attention(window).weights)
