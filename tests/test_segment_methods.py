"""Segmentation methods on synthetic signals with known boundaries (6 ordered skills per demo)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cmaskill.errors import UserError
from cmaskill.segment import methods, metrics
from cmaskill.segment.synthetic import make_demos

CONTIGUOUS = ("temporal", "changepoint", "ordered", "hmm")


@pytest.fixture(scope="module")
def noisy() -> tuple[list[np.ndarray], list[np.ndarray]]:
    # per-frame noise large enough that single frames are often closer to the wrong skill mean
    return make_demos(n_demos=16, k=6, dim=24, mean_len=50, noise=1.0, separation=2.5, seed=3)


@pytest.fixture(scope="module")
def scores(noisy) -> dict[str, dict[str, float]]:
    x, y = noisy
    return {name: metrics.score_all(methods.fit(name, x, 6), y) for name in methods.method_names()}


@pytest.mark.parametrize("name", CONTIGUOUS)
def test_contiguous_methods_recover_boundaries(scores, name: str) -> None:
    s = scores[name]
    assert s["mof"] >= 95.0, s
    assert s["edit"] >= 95.0, s
    assert s["f1@50"] >= 95.0, s


@pytest.mark.parametrize("name", ["ordered", "hmm"])
def test_shared_chain_methods_are_near_exact(scores, name: str) -> None:
    s = scores[name]
    assert s["mof"] >= 98.0 and s["boundary_recall"] >= 95.0, s


def test_hmm_weighs_steady_dimensions() -> None:
    """One dimension switches cleanly at the true boundary (like the gripper opening) while many
    others drift smoothly across it: per-state variances let the hmm put the boundary at the switch,
    while the squared-error chain may split the drift anywhere."""
    rng = np.random.default_rng(0)
    feats, labels = [], []
    for _ in range(10):
        n1, n2 = rng.integers(30, 50, size=2)
        lab = np.repeat([0, 1], [n1, n2])
        t = np.linspace(0, 1, n1 + n2)
        drift = np.stack([np.sin(3 * t + p) * 3 for p in rng.uniform(0, 6, 10)], 1)  # large, smooth
        switch = (lab == 1)[:, None] * 1.0 + 0.01 * rng.normal(size=(n1 + n2, 1))  # small, clean
        feats.append(np.hstack([drift + 0.05 * rng.normal(size=drift.shape), switch]))
        labels.append(lab)
    x = methods.prepare([feats], pca_dim=None)
    hmm = metrics.score_all(methods.fit("hmm", x, 2, prepared=True), labels)
    ordered = metrics.score_all(methods.fit("ordered", x, 2, prepared=True), labels)
    assert hmm["boundary_recall"] >= 90.0, hmm
    assert hmm["mof"] > ordered["mof"], (hmm, ordered)


def test_framewise_kmeans_is_worse_under_noise(scores) -> None:
    km = scores["kmeans"]
    for name in CONTIGUOUS:
        assert scores[name]["mof"] > km["mof"] + 10.0
        assert scores[name]["edit"] > km["edit"] + 40.0
    assert km["n_segments_per_demo"] > 20  # labels flicker


@pytest.mark.parametrize("name", methods.method_names())
def test_labels_consistent_across_demos_and_ordered_by_start(name: str) -> None:
    # clean, well separated signal: every method should give exactly the ground-truth ids
    x, y = make_demos(n_demos=6, k=6, dim=8, mean_len=30, noise=0.05, separation=4.0, seed=1)
    labels = methods.fit(name, x, 6)
    for lab, gt in zip(labels, y, strict=True):
        assert lab.dtype == np.int64 and lab.shape == gt.shape
        np.testing.assert_array_equal(lab, gt)


def test_optimal_partition_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(9, 2))
    k = 3

    def sse(seg: np.ndarray) -> float:
        return sum(float(((x[seg == j] - x[seg == j].mean(0)) ** 2).sum()) for j in range(k))

    best = min(
        sse(np.repeat(np.arange(k), np.diff([0, a, b, 9]))) for a, b in itertools.combinations(range(1, 9), 2)
    )
    seg = methods.optimal_partition(x, k)
    assert np.all(np.diff(seg) >= 0) and set(seg) == {0, 1, 2}
    assert sse(seg) == pytest.approx(best)


def test_ordered_alignment_is_monotone_and_visits_every_state() -> None:
    x, _ = make_demos(n_demos=5, k=6, dim=8, mean_len=12, noise=2.0, separation=1.0, seed=4)
    labels, cost = methods.fit_ordered(methods.prepare([x]), 6)
    assert np.isfinite(cost)
    for lab in labels:
        assert lab[0] == 0 and lab[-1] == 5
        assert set(np.diff(lab)) <= {0, 1}


def test_prepare_weighs_blocks_equally() -> None:
    x, _ = make_demos(n_demos=3, dim=100, seed=0)
    small = [f[:, :4] * 1000 for f in x]
    out = methods.prepare([x, small], pca_dim=16)
    flat = np.concatenate(out)
    assert flat.shape[1] == 16 + 4
    assert flat[:, :16].var(0).sum() == pytest.approx(1.0)
    assert flat[:, 16:].var(0).sum() == pytest.approx(1.0)


def test_select_k_finds_six_by_elbow() -> None:
    x, _ = make_demos(n_demos=8, k=6, dim=16, mean_len=30, noise=0.3, separation=4.0, seed=2)
    sel = methods.select_k(methods.prepare([x]), ks=range(2, 11))
    assert sel["best_elbow"] == 6
    assert [r["k"] for r in sel["rows"]] == list(range(2, 11))


def test_bad_k_and_method_are_user_errors() -> None:
    x, _ = make_demos(n_demos=2, mean_len=4, seed=0)
    with pytest.raises(UserError, match="k=1"):
        methods.fit("kmeans", x, 1)
    with pytest.raises(UserError, match="shortest demo"):
        methods.fit("kmeans", x, 10_000)
    with pytest.raises(UserError, match="kmeans") as err:
        methods.fit("no_such_method", x, 3)
    assert "ordered" in str(err.value)


def test_the_config_lists_the_registered_methods() -> None:
    """SegmentConfig (light, read by the CLI at start-up) names the methods the registry holds."""
    from cmaskill.segment.config import METHOD_NAMES
    from cmaskill.segment.methods import method_names

    assert list(METHOD_NAMES) == method_names()
