"""Segmentation metrics on hand-made sequences with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from cmaskill.segment import metrics


def seq(*runs: tuple[int, int]) -> np.ndarray:
    """Build a label sequence from (label, length) runs."""
    return np.concatenate([np.full(n, lab, dtype=np.int64) for lab, n in runs])


GT = [seq((0, 10), (1, 10), (2, 10)), seq((0, 5), (1, 20), (2, 5))]


def test_perfect_prediction_scores_100() -> None:
    s = metrics.score_all(GT, GT)
    for key in ("mof", "mof_per_demo", "ari", "nmi", "edit", "f1@10", "f1@25", "f1@50"):
        assert s[key] == pytest.approx(100.0), key
    assert s["boundary_precision"] == s["boundary_recall"] == 100.0


def test_permuted_labels_still_perfect() -> None:
    perm = np.array([2, 0, 1])
    pred = [perm[g] + 10 for g in GT]  # renamed and shifted cluster ids
    s = metrics.score_all(pred, GT)
    assert s["mof"] == pytest.approx(100.0)
    assert s["edit"] == pytest.approx(100.0)
    assert s["f1@50"] == pytest.approx(100.0)


def test_mof_counts_known_errors() -> None:
    gt = [seq((0, 10), (1, 10))]
    pred = [seq((5, 12), (7, 8))]  # 2 frames of class 1 predicted as the cluster of class 0
    assert metrics.mof(pred, gt) == pytest.approx(90.0)


def test_global_vs_per_demo_matching() -> None:
    # demo 0 uses cluster ids (0, 1), demo 1 swaps them: inconsistent across demos
    gt = [seq((0, 10), (1, 10)), seq((0, 10), (1, 10))]
    pred = [seq((0, 10), (1, 10)), seq((1, 10), (0, 10))]
    assert metrics.mof(pred, gt, per_demo=True) == pytest.approx(100.0)
    assert metrics.mof(pred, gt) == pytest.approx(50.0)


def test_extra_clusters_count_as_wrong() -> None:
    gt = [seq((0, 10), (1, 10))]
    pred = [seq((0, 10), (1, 5), (2, 5))]  # class 1 split in two clusters
    assert metrics.mof(pred, gt) == pytest.approx(75.0)


def test_oversegmentation_lowers_edit_and_f1_not_mof() -> None:
    gt = [seq((0, 30), (1, 30))]
    # same labels everywhere but one stray frame of class 1 inside class 0's segment
    pred = [seq((0, 14), (1, 1), (0, 15), (1, 30))]
    assert metrics.mof(pred, gt) == pytest.approx(100 * 59 / 60)
    # segment sequences [0,1,0,1] vs [0,1]: distance 2 over 4
    assert metrics.edit_score(pred, gt) == pytest.approx(50.0)
    f1 = metrics.f1_at(pred, gt)
    # hits: the 15-frame tail of class 0 (IoU 15/30 = 0.5) and class 1's segment; 4 predicted, 2 gt
    assert f1[0.5] == pytest.approx(100 * 2 * 0.5 * 1.0 / 1.5)
    assert f1[0.1] == pytest.approx(100 * 2 * 0.5 * 1.0 / 1.5)


def test_levenshtein_known_values() -> None:
    assert metrics.levenshtein([0, 1, 2], [0, 1, 2]) == 0
    assert metrics.levenshtein([0, 1, 2], [0, 2]) == 1
    assert metrics.levenshtein([], [1, 2]) == 2
    assert metrics.levenshtein([1, 2, 3], [3, 2, 1]) == 2


def test_f1_iou_thresholds() -> None:
    gt = [seq((0, 10), (1, 10))]
    # class 0 predicted on frames 0..5 only: IoU 6/10 for that segment; class 1 segment 6..19 IoU 10/14
    pred = [seq((0, 6), (1, 14))]
    f1 = metrics.f1_at(pred, gt, thresholds=(0.5, 0.65, 0.75))
    assert f1[0.5] == pytest.approx(100.0)
    assert f1[0.65] == pytest.approx(50.0)  # one hit of two predicted, two gt -> P = R = 0.5
    assert f1[0.75] == 0.0


def test_boundary_precision_recall_tolerance() -> None:
    gt = [seq((0, 20), (1, 20), (2, 20))]  # boundaries at 20 and 40
    pred = [seq((0, 23), (1, 27), (2, 10))]  # boundaries at 23 (within 5) and 50 (off by 10)
    p, r = metrics.boundary_pr(pred, gt, tolerance=5)
    assert p == pytest.approx(50.0) and r == pytest.approx(50.0)
    p, r = metrics.boundary_pr(pred, gt, tolerance=10)
    assert p == pytest.approx(100.0) and r == pytest.approx(100.0)


def test_boundary_matching_is_one_to_one() -> None:
    gt = [seq((0, 20), (1, 20))]  # one boundary at 20
    pred = [seq((0, 19), (1, 1), (2, 20))]  # two predicted boundaries, both within 5 of 20
    p, r = metrics.boundary_pr(pred, gt, tolerance=5)
    assert p == pytest.approx(50.0) and r == pytest.approx(100.0)


def test_ari_nmi_chance_for_unrelated_labels() -> None:
    rng = np.random.default_rng(0)
    gt = [rng.integers(0, 4, 2000)]
    pred = [rng.integers(0, 4, 2000)]
    s = metrics.score_all(pred, gt)
    assert abs(s["ari"]) < 2.0 and s["nmi"] < 2.0
    assert s["mof"] < 35.0


def test_mismatched_shapes_raise() -> None:
    with pytest.raises(ValueError):
        metrics.mof([np.zeros(3, int)], [np.zeros(4, int)])
    with pytest.raises(ValueError):
        metrics.mof([np.zeros(3, int)], [])


def test_levenshtein_matches_textbook_dp() -> None:
    def ref(a: list[int], b: list[int]) -> int:
        d = [[i + j if i * j == 0 else 0 for j in range(len(b) + 1)] for i in range(len(a) + 1)]
        for i in range(1, len(a) + 1):
            for j in range(1, len(b) + 1):
                d[i][j] = min(d[i - 1][j] + 1, d[i][j - 1] + 1, d[i - 1][j - 1] + (a[i - 1] != b[j - 1]))
        return d[-1][-1]

    rng = np.random.default_rng(0)
    for _ in range(200):
        a = list(rng.integers(0, 4, rng.integers(0, 12)))
        b = list(rng.integers(0, 4, rng.integers(0, 12)))
        assert metrics.levenshtein(a, b) == ref(a, b), (a, b)
