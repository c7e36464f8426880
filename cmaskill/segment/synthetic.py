"""Synthetic demos with known skill boundaries, for tests and the benchmark.

Every demo visits the same k skills in the same order (as the scripted expert does); each skill has
a fixed mean vector shared by all demos, segment lengths are random per demo, and frames are the
skill mean plus Gaussian noise (optionally a per-demo offset and a slow drift, the "temporal noise"
that frame-wise clustering cannot average out).
"""

from __future__ import annotations

import numpy as np


def make_demos(
    n_demos: int = 20,
    k: int = 6,
    dim: int = 32,
    mean_len: int = 60,
    noise: float = 1.0,
    separation: float = 2.0,
    demo_offset: float = 0.0,
    seed: int = 0,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Return (features, labels): features[i] float32 (T_i, dim), labels[i] int64 (T_i,) in 0..k-1.

    Segment lengths are uniform in [mean_len/2, 3*mean_len/2]. ``separation`` is the norm of the
    difference between skill means relative to ``noise``-per-dimension Gaussian noise;
    ``demo_offset`` adds a random per-demo shift of that norm (nuisance shared within a demo).
    """
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(k, dim))
    means *= separation / np.sqrt(2 * dim)  # E||m_a - m_b|| ~= separation
    feats, labels = [], []
    for _ in range(n_demos):
        lengths = rng.integers(max(1, mean_len // 2), max(2, 3 * mean_len // 2) + 1, size=k)
        lab = np.repeat(np.arange(k), lengths)
        x = means[lab] + noise * rng.normal(size=(len(lab), dim))
        if demo_offset:
            x += demo_offset * rng.normal(size=dim) / np.sqrt(dim)
        feats.append(x.astype(np.float32))
        labels.append(lab.astype(np.int64))
    return feats, labels
