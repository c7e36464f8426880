"""Unsupervised segmentation methods: a registry of ``fit(features, k) -> labels``.

Every method takes per-demo feature arrays ``features[i]`` of shape (T_i, F) and returns per-demo
labels ``labels[i]`` of shape (T_i,), int64 in 0..k'-1 (k' <= k), consistent across demos (the same
skill has the same id in every demo) and numbered by typical start time (id 0 starts first).

Methods (``METHODS``):
- ``kmeans``: frame-wise k-means over all frames of all demos (the paper's clustering); no notion
  of time, so labels may flicker.
- ``tw_kmeans``: k-means on the features plus normalised time t/T as one more feature (weighted to
  carry ``TIME_WEIGHT`` of the total variance): a temporal prior in the spirit of TW-FINCH.
- ``temporal``: per demo, chain-constrained Ward agglomerative clustering (only neighbouring frames
  may merge) into k contiguous segments; segments of all demos are then clustered by their mean
  feature (length-weighted k-means) so ids agree across demos.
- ``changepoint``: per demo, the optimal partition into k segments minimising the within-segment
  squared error (exact dynamic programming on prefix sums); segments labelled across demos as in
  ``temporal``.
- ``ordered``: segmental k-means / left-to-right HMM with states shared by all demos: every demo
  passes through skills 0..k-1 in that order (each at least once), exploiting that the expert's
  demos share one skill order. Alternates a batched monotone Viterbi alignment of each demo to k
  shared means and re-estimation of the means; initialised from ``changepoint`` boundaries.

Features are standardised over all demos and reduced by PCA first (``prepare``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from sklearn.cluster import AgglomerativeClustering, KMeans
from sklearn.decomposition import PCA
from threadpoolctl import threadpool_limits

from cmaskill.errors import UserError
from cmaskill.segment.config import DEFAULT_PCA_DIM

Labels = list[np.ndarray]
MethodFn = Callable[[list[np.ndarray], int, int], Labels]

# Share of the total feature variance given to the normalised-time column in tw_kmeans.
TIME_WEIGHT = 0.5
# BLAS/OpenMP threads inside fit/select_k: the calls are small (see SegmentConfig.threads).
SKLEARN_THREADS = 1
# PCA dimensions kept by default: enough for 6-12 skills, and keeps every method fast on 20k frames.


@dataclass(frozen=True)
class Method:
    """A registered segmentation method."""

    name: str
    fn: MethodFn
    at_most_k_runs: bool  # True when every demo gets at most k contiguous runs by construction
    summary: str


METHODS: dict[str, Method] = {}


def _register(name: str, at_most_k_runs: bool, summary: str) -> Callable[[MethodFn], MethodFn]:
    def deco(fn: MethodFn) -> MethodFn:
        METHODS[name] = Method(name, fn, at_most_k_runs, summary)
        return fn

    return deco


def method_names() -> list[str]:
    """Registered method names, in registration order."""
    return list(METHODS)


def check_method(name: str) -> Method:
    """The method called ``name``; UserError listing the valid names otherwise."""
    if name not in METHODS:
        raise UserError(f"unknown segmentation method {name!r}; valid: {', '.join(METHODS)} or 'all'")
    return METHODS[name]


def check_k(features: Sequence[np.ndarray], k: int) -> None:
    """UserError unless 2 <= k <= the number of steps of the shortest demo."""
    if not isinstance(k, int | np.integer) or k < 2:
        raise UserError(f"k={k!r} is invalid: need at least 2 segments (e.g. --k 6)")
    shortest = min(len(f) for f in features) if len(features) else 0
    if k > shortest:
        raise UserError(f"k={k} is more than the {shortest} steps of the shortest demo; use a smaller --k")


# ---- preprocessing ------------------------------------------------------------------------------


def _standardise(x: np.ndarray) -> np.ndarray:
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std[std < 1e-8] = 1.0  # constant dimensions carry no information; leave them at zero
    return (x - mean) / std


# PCA is fitted on at most this many frames (then applied to all): the components of 20k highly
# correlated frames are estimated as well from 6k, at a third of the cost.
PCA_FIT_FRAMES = 6000


def prepare_block(
    block: Sequence[np.ndarray], pca_dim: int | None = DEFAULT_PCA_DIM, seed: int = 0
) -> list[np.ndarray]:
    """Standardise one feature block over all demos, reduce it by PCA, scale to unit total variance.

    block[i]: (T_i, F) (any trailing shape is flattened). Returns per-demo float64 (T_i, min(F, pca_dim)).
    """
    lengths = [len(f) for f in block]
    # float32: halves memory traffic on 20k x 1024 embeddings; the result is only used for clustering
    x = _standardise(np.concatenate([np.asarray(f, dtype=np.float32).reshape(len(f), -1) for f in block]))
    if pca_dim is not None and x.shape[1] > pca_dim:
        n_comp = min(pca_dim, x.shape[0])
        rng = np.random.default_rng(seed)
        fit_rows = rng.choice(len(x), size=min(len(x), max(PCA_FIT_FRAMES, n_comp)), replace=False)
        pca = PCA(n_components=n_comp, svd_solver="randomized", random_state=seed).fit(x[np.sort(fit_rows)])
        x = pca.transform(x)
    x = x.astype(np.float64)
    total = float(x.var(axis=0).sum())
    x = x / np.sqrt(total) if total > 0 else x
    return np.split(x, np.cumsum(lengths)[:-1])


def combine(prepared_blocks: Sequence[Sequence[np.ndarray]]) -> list[np.ndarray]:
    """Concatenate prepared blocks (each from ``prepare_block``) per demo: blocks weigh equally."""
    return [np.concatenate(parts, axis=1) for parts in zip(*prepared_blocks, strict=True)]


def prepare(
    blocks: Sequence[Sequence[np.ndarray]], pca_dim: int | None = DEFAULT_PCA_DIM, seed: int = 0
) -> list[np.ndarray]:
    """Standardise each feature block over all demos, reduce it by PCA, weigh blocks equally, concat.

    blocks[b][i]: (T_i, F_b) for block b (e.g. embedding, attention) and demo i.
    Returns per-demo float64 (T_i, sum_b D_b) with D_b = min(F_b, pca_dim); each block is scaled to
    unit total variance so a 1024-d block does not drown a 64-d one.
    """
    if not blocks:
        raise ValueError("prepare needs at least one feature block")
    lengths = [len(f) for f in blocks[0]]
    for b, block in enumerate(blocks):
        if [len(f) for f in block] != lengths:
            raise ValueError(f"feature block {b} has different demo lengths")
    return combine([prepare_block(block, pca_dim, seed) for block in blocks])


# ---- label bookkeeping --------------------------------------------------------------------------


def order_by_start(labels: Sequence[np.ndarray]) -> Labels:
    """Renumber labels 0..k'-1 by typical start time (10th percentile of the normalised times t/T_i
    of the label's frames over all demos: robust to a few stray early frames)."""
    times = np.concatenate([np.arange(len(lab)) / max(len(lab) - 1, 1) for lab in labels])
    flat = np.concatenate(labels)
    used = np.unique(flat)
    start = np.array([np.quantile(times[flat == c], 0.1) for c in used])
    order = used[np.argsort(start, kind="stable")]
    lut = np.full(int(flat.max()) + 1, -1, dtype=np.int64)
    lut[order] = np.arange(len(order))
    return [lut[np.asarray(lab)] for lab in labels]


def _label_segments(x: Sequence[np.ndarray], segs: Sequence[np.ndarray], k: int, seed: int) -> Labels:
    """Give contiguous per-demo segments (segs[i]: (T_i,) segment index) cross-demo ids by a
    length-weighted k-means on the segments' mean features."""
    means, weights, owner = [], [], []
    for i, (xi, si) in enumerate(zip(x, segs, strict=True)):
        for s in np.unique(si):
            m = si == s
            means.append(xi[m].mean(axis=0))
            weights.append(m.sum())
            owner.append((i, s))
    means_arr = np.asarray(means)
    n_clusters = min(k, len(means_arr))
    km = KMeans(n_clusters=n_clusters, n_init=10, random_state=seed)
    seg_label = km.fit_predict(means_arr, sample_weight=np.asarray(weights, dtype=np.float64))
    out = [np.zeros(len(si), dtype=np.int64) for si in segs]
    for (i, s), lab in zip(owner, seg_label, strict=True):
        out[i][segs[i] == s] = lab
    return out


# ---- methods ------------------------------------------------------------------------------------


@_register("kmeans", at_most_k_runs=False, summary="frame-wise k-means over all frames (the paper)")
def _kmeans(x: list[np.ndarray], k: int, seed: int) -> Labels:
    flat = np.concatenate(x)
    lab = KMeans(n_clusters=k, n_init=4, random_state=seed).fit_predict(flat)
    return np.split(lab.astype(np.int64), np.cumsum([len(f) for f in x])[:-1])


@_register("tw_kmeans", at_most_k_runs=False, summary="k-means on features + normalised time")
def _tw_kmeans(x: list[np.ndarray], k: int, seed: int) -> Labels:
    flat = np.concatenate(x)
    t = np.concatenate([np.linspace(-0.5, 0.5, len(f)) for f in x])[:, None]
    total = float(flat.var(axis=0).sum())
    # scale the time column so its variance is TIME_WEIGHT of the features' total variance
    t = t / max(t.std(), 1e-12) * np.sqrt(TIME_WEIGHT * total)
    lab = KMeans(n_clusters=k, n_init=4, random_state=seed).fit_predict(np.hstack([flat, t]))
    return np.split(lab.astype(np.int64), np.cumsum([len(f) for f in x])[:-1])


def _chain_ward(xi: np.ndarray, k: int) -> np.ndarray:
    n = len(xi)
    chain = sparse.diags([np.ones(n - 1), np.ones(n - 1)], [-1, 1], shape=(n, n), format="csr")
    lab = AgglomerativeClustering(n_clusters=k, connectivity=chain, linkage="ward").fit_predict(xi)
    # renumber segments by position so segment ids increase with time
    change = np.concatenate([[0], np.flatnonzero(lab[1:] != lab[:-1]) + 1])
    seg = np.zeros(n, dtype=np.int64)
    seg[change[1:]] = 1
    return np.cumsum(seg)


@_register("temporal", at_most_k_runs=True, summary="chain-constrained Ward per demo + segment clustering")
def _temporal(x: list[np.ndarray], k: int, seed: int) -> Labels:
    return _label_segments(x, [_chain_ward(xi, k) for xi in x], k, seed)


def optimal_partition(xi: np.ndarray, k: int, min_len: int = 1) -> np.ndarray:
    """Exact k-segment partition of one demo minimising the summed within-segment squared error.

    xi: (T, F). Returns (T,) int64 segment index 0..k-1 (non-decreasing). O(k T^2) time, O(T^2) memory.
    """
    n = len(xi)
    if k * min_len > n:
        raise UserError(f"k={k} segments of at least {min_len} steps do not fit in a demo of {n} steps")
    s1 = np.vstack([np.zeros((1, xi.shape[1])), np.cumsum(xi, axis=0)])  # (T+1, F)
    s2 = np.concatenate([[0.0], np.cumsum((xi**2).sum(axis=1))])  # (T+1,)
    sq = (s1**2).sum(axis=1)
    gram = s1 @ s1.T
    i = np.arange(n + 1)
    length = i[None, :] - i[:, None]  # length[a, b] = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = (s2[None, :] - s2[:, None]) - (sq[None, :] + sq[:, None] - 2 * gram) / length
    cost = np.where(length >= min_len, np.maximum(cost, 0.0), np.inf)  # cost[a, b]: segment a..b-1
    best = np.full(n + 1, np.inf)
    best[0] = 0.0
    back = np.zeros((k, n + 1), dtype=np.int64)
    for m in range(k):
        total = best[:, None] + cost  # start a, end b
        back[m] = np.argmin(total, axis=0)
        best = total[back[m], np.arange(n + 1)]
    seg = np.zeros(n, dtype=np.int64)
    end = n
    for m in range(k - 1, -1, -1):
        start = int(back[m, end])
        seg[start:end] = m
        end = start
    return seg


@_register("changepoint", at_most_k_runs=True, summary="optimal k-segment DP per demo + segment clustering")
def _changepoint(x: list[np.ndarray], k: int, seed: int) -> Labels:
    return _label_segments(x, [optimal_partition(xi, k) for xi in x], k, seed)


def _pad(x: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    lengths = np.array([len(f) for f in x])
    pad = np.zeros((len(x), int(lengths.max()), x[0].shape[1]))
    for i, f in enumerate(x):
        pad[i, : len(f)] = f
    return pad, lengths


def _monotone_viterbi(cost: np.ndarray, lengths: np.ndarray) -> tuple[Labels, float]:
    """Cheapest path through the left-to-right chain 0..k-1 (start in 0, end in k-1, each state
    >= 1 frame) for every demo at once. cost: (n, T_max, k) per-frame state costs (padding ignored)."""
    n, t_max, k = cost.shape
    acc = np.full((n, k), np.inf)
    acc[:, 0] = cost[:, 0, 0]
    advanced = np.zeros((t_max, n, k), dtype=bool)  # True: came from state j-1 at step t
    final = np.zeros(n)
    final[lengths == 1] = acc[lengths == 1, k - 1]
    for t in range(1, t_max):
        stay = acc
        move = np.concatenate([np.full((n, 1), np.inf), acc[:, :-1]], axis=1)
        advanced[t] = move < stay
        acc = np.minimum(stay, move) + cost[:, t]
        ends = lengths == t + 1
        final[ends] = acc[ends, k - 1]
    labels = np.zeros((n, t_max), dtype=np.int64)
    state = np.full(n, k - 1)
    rows = np.arange(n)
    for t in range(t_max - 1, -1, -1):
        active = t <= lengths - 1
        labels[active, t] = state[active]
        step_back = advanced[t, rows, state] & active
        state = state - step_back
    return [labels[i, : lengths[i]] for i in range(n)], float(final.sum())


def _ordered_viterbi(x: list[np.ndarray], means: np.ndarray) -> tuple[Labels, float]:
    """Align every demo to the chain minimising the squared distance to the state means."""
    pad, lengths = _pad(x)
    cost = (pad**2).sum(-1)[..., None] - 2 * pad @ means.T + (means**2).sum(-1)[None, None, :]  # (n, T, k)
    return _monotone_viterbi(cost, lengths)


def fit_ordered(x: list[np.ndarray], k: int, max_iter: int = 30) -> tuple[Labels, float]:
    """Segmental k-means with a shared left-to-right chain; returns (labels, final squared error)."""
    labels = [optimal_partition(xi, k) for xi in x]
    flat = np.concatenate(x)
    cost = np.inf
    for _ in range(max_iter):
        lab_flat = np.concatenate(labels)
        means = np.stack([flat[lab_flat == j].mean(axis=0) for j in range(k)])
        new, cost = _ordered_viterbi(x, means)
        if all(np.array_equal(a, b) for a, b in zip(new, labels, strict=True)):
            break
        labels = new
    return labels, cost


@_register("ordered", at_most_k_runs=True, summary="shared left-to-right skill chain (segmental k-means)")
def _ordered(x: list[np.ndarray], k: int, seed: int) -> Labels:
    return fit_ordered(x, k)[0]


# Variance floor of the hmm method, as a share of each dimension's variance over all frames: keeps a
# state whose frames are nearly constant in some dimension from claiming an infinite precision there.
HMM_VARIANCE_FLOOR = 0.05


def fit_hmm(x: list[np.ndarray], k: int, max_iter: int = 30) -> tuple[Labels, float]:
    """Left-to-right Gaussian HMM shared by all demos, trained by hard EM (Viterbi training):
    each state has its own mean and diagonal variance; frames cost their negative log-likelihood
    (up to constants). Per-state variances let a dimension that is steady within a skill (e.g. the
    gripper opening) weigh more than one that drifts (e.g. the arm's position). Initialised from
    the per-demo ``changepoint`` partitions. Returns (labels, final cost)."""
    labels = [optimal_partition(xi, k) for xi in x]
    flat = np.concatenate(x)
    floor = HMM_VARIANCE_FLOOR * flat.var(axis=0) + 1e-12
    pad, lengths = _pad(x)
    cost_total = np.inf
    for _ in range(max_iter):
        lab_flat = np.concatenate(labels)
        means = np.stack([flat[lab_flat == j].mean(axis=0) for j in range(k)])
        var = np.stack([flat[lab_flat == j].var(axis=0) for j in range(k)]) + floor
        # (n, T, k): sum_d (x - mu)^2 / var + log var, expanded to avoid an (n, T, k, d) array
        prec = 1.0 / var
        cost = (
            (pad**2) @ prec.T
            - 2 * pad @ (means * prec).T
            + ((means**2) * prec).sum(-1)[None, None, :]
            + np.log(var).sum(-1)[None, None, :]
        )
        new, cost_total = _monotone_viterbi(cost, lengths)
        if all(np.array_equal(a, b) for a, b in zip(new, labels, strict=True)):
            break
        labels = new
    return labels, cost_total


@_register("hmm", at_most_k_runs=True, summary="shared left-to-right Gaussian HMM, per-state variances")
def _hmm(x: list[np.ndarray], k: int, seed: int) -> Labels:
    return fit_hmm(x, k)[0]


# ---- entry point --------------------------------------------------------------------------------


def fit(
    name: str,
    features: Sequence[np.ndarray],
    k: int,
    seed: int = 0,
    pca_dim: int | None = DEFAULT_PCA_DIM,
    prepared: bool = False,
) -> Labels:
    """Segment demos with method ``name`` into (up to) k skills.

    features[i]: (T_i, F). Returns labels[i]: (T_i,) int64, ids consistent across demos and ordered
    by typical start time. ``prepared=True`` skips standardisation/PCA (features from ``prepare``).
    """
    method = check_method(name)
    check_k(features, k)
    with threadpool_limits(SKLEARN_THREADS):
        x = list(features) if prepared else prepare([features], pca_dim=pca_dim, seed=seed)
        return order_by_start(method.fn([np.asarray(f, dtype=np.float64) for f in x], k, seed))


def select_k(
    features: Sequence[np.ndarray], ks: Sequence[int], seed: int = 0, prepared: bool = True
) -> dict[str, object]:
    """Model selection for k on prepared features: per k the ordered model's squared error and
    BIC (isotropic Gaussian, shared variance; frames treated as independent, so it favours large k)
    and the k-means silhouette (on a subsample); best k by BIC, by the elbow of the error curve
    (largest distance below the chord between the first and last k), and by silhouette."""
    with threadpool_limits(SKLEARN_THREADS):
        return _select_k(list(features) if prepared else prepare([features], seed=seed), ks, seed)


def _select_k(x: list[np.ndarray], ks: Sequence[int], seed: int) -> dict[str, object]:
    from sklearn.metrics import silhouette_score  # slow to import: only model selection needs it

    flat = np.concatenate(x)
    n, d = flat.shape
    rng = np.random.default_rng(seed)
    sub = rng.choice(n, size=min(n, 4000), replace=False)
    rows = []
    for k in ks:
        _, sse = fit_ordered(x, k)
        var = max(sse / (n * d), 1e-12)
        n_params = k * d + (k - 1) * len(x) + 1
        bic = n * d * np.log(var) + n_params * np.log(n)
        lab = KMeans(n_clusters=k, n_init=2, random_state=seed).fit_predict(flat)
        sil = float(silhouette_score(flat[sub], lab[sub])) if len(np.unique(lab[sub])) > 1 else float("nan")
        rows.append({"k": int(k), "sse": float(sse), "bic": float(bic), "silhouette": sil})
    ks_arr = np.array([r["k"] for r in rows], dtype=np.float64)
    sse_arr = np.array([r["sse"] for r in rows])
    elbow = int(ks_arr[0])
    if len(rows) >= 3 and sse_arr[0] > sse_arr[-1]:
        kn = (ks_arr - ks_arr[0]) / (ks_arr[-1] - ks_arr[0])
        sn = (sse_arr - sse_arr[-1]) / (sse_arr[0] - sse_arr[-1])
        elbow = int(ks_arr[int(np.argmax((1 - kn) - sn))])
    return {
        "rows": rows,
        "best_bic": int(rows[int(np.argmin([r["bic"] for r in rows]))]["k"]),
        "best_elbow": elbow,
        "best_silhouette": int(rows[int(np.nanargmax([r["silhouette"] for r in rows]))]["k"]),
    }
