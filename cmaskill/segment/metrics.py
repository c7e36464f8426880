"""Segmentation metrics against ground-truth per-step labels (MS-TCN conventions).

All functions take lists of per-demo 1-D integer arrays: ``pred[i]`` and ``gt[i]`` have the same
length T_i. Predicted labels are cluster ids (any integers); they are mapped to ground-truth classes
by one Hungarian matching over the whole set (``hungarian_map``) before the label-sensitive metrics
(MoF, Edit, F1) — the usual protocol for unsupervised action segmentation. Per-demo MoF matches each
demo separately (an upper bound that ignores cross-demo consistency). Percentages are in [0, 100].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

# Label given to frames of a predicted cluster that Hungarian matching leaves unmatched (more
# clusters than classes): never equal to a ground-truth class, so those frames count as wrong.
UNMATCHED = -1

F1_THRESHOLDS: tuple[float, ...] = (0.10, 0.25, 0.50)


def _check(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> None:
    if len(pred) != len(gt):
        raise ValueError(f"pred has {len(pred)} demos but gt has {len(gt)}")
    for i, (p, g) in enumerate(zip(pred, gt, strict=True)):
        if np.shape(p) != np.shape(g) or np.ndim(p) != 1:
            raise ValueError(
                f"demo {i}: pred shape {np.shape(p)} != gt shape {np.shape(g)} (want 1-D, equal)"
            )


def hungarian_map(pred: np.ndarray, gt: np.ndarray) -> dict[int, int]:
    """One-to-one map cluster id -> class id maximising the number of agreeing frames.

    pred, gt: (N,) int. Clusters left unmatched (more clusters than classes) are absent from the map.
    """
    clusters = np.unique(pred)
    classes = np.unique(gt)
    # contingency[c, g] = frames with cluster c and class g
    ci = np.searchsorted(clusters, pred)
    gi = np.searchsorted(classes, gt)
    contingency = np.zeros((len(clusters), len(classes)), dtype=np.int64)
    np.add.at(contingency, (ci, gi), 1)
    rows, cols = linear_sum_assignment(contingency, maximize=True)
    return {int(clusters[r]): int(classes[c]) for r, c in zip(rows, cols, strict=True)}


def apply_map(labels: np.ndarray, mapping: dict[int, int]) -> np.ndarray:
    """Relabel clusters with ``mapping``; unmapped clusters become ``UNMATCHED - cluster`` (distinct, < 0)."""
    out = np.empty_like(labels, dtype=np.int64)
    for c in np.unique(labels):
        out[labels == c] = mapping.get(int(c), UNMATCHED - abs(int(c)) - 1)
    return out


def mof(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray], per_demo: bool = False) -> float:
    """Mean over frames, % of frames whose (Hungarian-mapped) label equals the ground truth.

    per_demo=False: one matching over all frames of all demos (labels must be consistent across
    demos). per_demo=True: a matching per demo, frames pooled afterwards.
    """
    _check(pred, gt)
    if per_demo:
        correct = 0
        for p, g in zip(pred, gt, strict=True):
            correct += int(np.sum(apply_map(p, hungarian_map(p, g)) == g))
        total = sum(len(g) for g in gt)
        return 100.0 * correct / max(total, 1)
    p_all, g_all = np.concatenate(pred), np.concatenate(gt)
    return 100.0 * float(np.mean(apply_map(p_all, hungarian_map(p_all, g_all)) == g_all))


def segments(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of equal labels: (label per segment, start index, end index exclusive)."""
    labels = np.asarray(labels)
    if len(labels) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(labels)]])
    return labels[starts], starts, ends


def levenshtein(a: Sequence[int], b: Sequence[int]) -> int:
    """Edit distance (insert, delete, substitute all cost 1); one numpy pass per element of ``a``."""
    b_arr = np.asarray(b)
    j = np.arange(len(b_arr) + 1)
    prev = j.copy()
    for i, x in enumerate(a, start=1):
        # without insertions: deletion from prev[j], substitution from prev[j-1]
        tmp = np.empty_like(prev)
        tmp[0] = i
        tmp[1:] = np.minimum(prev[1:] + 1, prev[:-1] + (b_arr != x))
        # insertions chain left to right: cur[j] = min_{l <= j} tmp[l] + (j - l)
        prev = np.minimum.accumulate(tmp - j) + j
    return int(prev[-1])


def edit_score(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray], mapped: bool = False) -> float:
    """Segmental edit score: (1 - Levenshtein(segment labels) / max(#segments)) x 100, mean over demos.

    Unless ``mapped`` (labels already in ground-truth ids), predictions are first Hungarian-mapped
    over the whole set.
    """
    _check(pred, gt)
    pred = pred if mapped else _map_global(pred, gt)
    scores = []
    for p, g in zip(pred, gt, strict=True):
        sp, sg = segments(p)[0], segments(g)[0]
        denom = max(len(sp), len(sg), 1)
        scores.append((1.0 - levenshtein(list(sp), list(sg)) / denom) * 100.0)
    return float(np.mean(scores)) if scores else 0.0


def f1_at(
    pred: Sequence[np.ndarray],
    gt: Sequence[np.ndarray],
    thresholds: Sequence[float] = F1_THRESHOLDS,
    mapped: bool = False,
) -> dict[float, float]:
    """Segmental F1@tau (MS-TCN): a predicted segment is a true positive when its IoU with a
    not-yet-matched ground-truth segment of the same label reaches tau; counts summed over demos.

    Returns {tau: F1 in %}.
    """
    _check(pred, gt)
    pred = pred if mapped else _map_global(pred, gt)
    out: dict[float, float] = {}
    for tau in thresholds:
        tp = fp = fn = 0
        for p, g in zip(pred, gt, strict=True):
            a, b, c = _f1_counts(p, g, tau)
            tp, fp, fn = tp + a, fp + b, fn + c
        precision = tp / max(tp + fp, 1)
        recall = tp / max(tp + fn, 1)
        out[tau] = 0.0 if tp == 0 else 100.0 * 2 * precision * recall / (precision + recall)
    return out


def _f1_counts(p: np.ndarray, g: np.ndarray, tau: float) -> tuple[int, int, int]:
    pl, ps, pe = segments(p)
    gl, gs, ge = segments(g)
    hit = np.zeros(len(gl), dtype=bool)
    tp = fp = 0
    for lab, s, e in zip(pl, ps, pe, strict=True):
        inter = np.minimum(e, ge) - np.maximum(s, gs)
        union = np.maximum(e, ge) - np.minimum(s, gs)
        iou = np.where(gl == lab, np.clip(inter, 0, None) / union, 0.0)
        best = int(np.argmax(iou)) if len(iou) else 0
        if len(iou) and iou[best] >= tau and not hit[best]:
            tp += 1
            hit[best] = True
        else:
            fp += 1
    return tp, fp, int(len(gl) - hit.sum())


def boundaries(labels: np.ndarray) -> np.ndarray:
    """Indices t where labels[t] != labels[t-1] (the first frame of each segment but the first)."""
    labels = np.asarray(labels)
    return np.flatnonzero(labels[1:] != labels[:-1]) + 1


def boundary_pr(
    pred: Sequence[np.ndarray], gt: Sequence[np.ndarray], tolerance: int = 5
) -> tuple[float, float]:
    """Boundary precision and recall (%) within +-``tolerance`` steps, summed over demos.

    Matching is one-to-one (each ground-truth boundary explains at most one predicted boundary),
    greedily by distance, so a burst of predicted boundaries around one true change counts once.
    Label ids do not matter, only where labels change. A demo with no boundaries on either side
    contributes nothing.
    """
    _check(pred, gt)
    tp = n_pred = n_gt = 0
    for p, g in zip(pred, gt, strict=True):
        bp, bg = boundaries(p), boundaries(g)
        n_pred += len(bp)
        n_gt += len(bg)
        if len(bp) == 0 or len(bg) == 0:
            continue
        dist = np.abs(bp[:, None] - bg[None, :])
        pairs = np.argwhere(dist <= tolerance)
        order = np.argsort(dist[pairs[:, 0], pairs[:, 1]], kind="stable")
        used_p: set[int] = set()
        used_g: set[int] = set()
        for i, j in pairs[order]:
            if i not in used_p and j not in used_g:
                used_p.add(int(i))
                used_g.add(int(j))
        tp += len(used_p)
    precision = 100.0 * tp / n_pred if n_pred else (100.0 if n_gt == 0 else 0.0)
    recall = 100.0 * tp / n_gt if n_gt else 100.0
    return precision, recall


def _map_global(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> list[np.ndarray]:
    mapping = hungarian_map(np.concatenate(pred), np.concatenate(gt))
    return [apply_map(p, mapping) for p in pred]


def score_all(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray], tolerance: int = 5) -> dict[str, float]:
    """Every metric in one dict (keys: mof, mof_per_demo, ari, nmi, edit, f1@10, f1@25, f1@50,
    boundary_precision, boundary_recall, n_segments_per_demo)."""
    _check(pred, gt)
    mapped = _map_global(pred, gt)
    p_all, g_all = np.concatenate(pred), np.concatenate(gt)
    f1 = f1_at(mapped, gt, mapped=True)
    bp, br = boundary_pr(pred, gt, tolerance)
    return {
        "mof": mof(pred, gt),
        "mof_per_demo": mof(pred, gt, per_demo=True),
        "ari": 100.0 * float(adjusted_rand_score(g_all, p_all)),
        "nmi": 100.0 * float(normalized_mutual_info_score(g_all, p_all)),
        "edit": edit_score(mapped, gt, mapped=True),
        **{f"f1@{round(t * 100)}": v for t, v in f1.items()},
        "boundary_precision": bp,
        "boundary_recall": br,
        "n_segments_per_demo": float(np.mean([len(segments(p)[0]) for p in pred])),
    }
