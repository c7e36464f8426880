"""Synthetic demos with known skill boundaries, for tests and the benchmark.

Every demo visits the same k skills in the same order (as the scripted expert does); each skill has
a fixed mean vector shared by all demos, segment lengths are random per demo, and frames are the
skill mean plus Gaussian noise (optionally a per-demo offset and a slow drift, the "temporal noise"
that frame-wise clustering cannot average out).
"""

from __future__ import annotations

import numpy as np

from cmaskill.segment.io import AttentionWriter
from cmaskill_sim import names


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


def write_attention_file(
    path: str,
    n_demos: int = 10,
    mean_len: int = 40,
    emb_dim: int = 256,
    modalities: tuple[str, ...] = ("front_rgb", "wrist_rgb", "proprio", "tactile"),
    obs_steps: int = 2,
    noise: float = 1.0,
    seed: int = 0,
    source: str = "synthetic.hdf5",
    source_fingerprint: str = "synthetic",
) -> str:
    """Write a synthetic attention file in the ``cmaskill attend`` layout: 6 ordered primitives per demo
    with random lengths; embeddings = primitive mean + noise (Screw frames also carry a gripper
    open/closed sub-state, as regrasping does); attention rows drawn around a per-primitive pattern;
    proprio with the gripper width closed during grasping phases and alternating within Screw.
    ``emb_dim`` is the flattened embedding size L*D. Returns ``path``."""
    rng = np.random.default_rng(seed)
    k = len(names.PRIMITIVES)
    n_tok = len(modalities) * obs_steps
    means = rng.normal(size=(k, emb_dim)) * 0.5
    regrasp_dir = rng.normal(size=emb_dim) * 0.6
    patterns = rng.dirichlet(np.ones(n_tok) * 0.7, size=k)  # key-token preference per primitive
    grasping = {names.PRIMITIVES.index(p) for p in ("grip_move_base", "grip_move_leg", "insert")}
    screw = names.PRIMITIVES.index("screw")
    writer = AttentionWriter(
        path,
        {
            "source": source,
            "source_fingerprint": source_fingerprint,
            "env_args": "{}",
            "policy": "synthetic",
            "modalities": list(modalities),
            "obs_steps": obs_steps,
            "token_modalities": [m for _ in range(obs_steps) for m in modalities],
            "token_steps": [s for s in range(obs_steps) for _ in modalities],
            "primitive_names": list(names.PRIMITIVES),
            "demos": [f"demo_{i}" for i in range(n_demos)],
        },
    )
    for i in range(n_demos):
        lengths = rng.integers(mean_len // 2, 3 * mean_len // 2 + 1, size=k)
        lengths[screw] *= 2  # screwing is the longest phase, as in the expert's demos
        prim = np.repeat(np.arange(k), lengths)
        t_len = len(prim)
        closed = np.array([p in grasping for p in prim])
        in_screw = prim == screw
        # within Screw: closed for ~8 steps (twist), open for ~6 (release, move up, regrasp)
        phase = np.cumsum(in_screw) % 14
        closed[in_screw] = phase[in_screw] < 8
        emb = means[prim] + noise * rng.normal(size=(t_len, emb_dim)) / 4
        emb[in_screw & ~closed] += regrasp_dir
        att = patterns[prim][:, None, :] * 20 + rng.gamma(1.0, 1.0, size=(t_len, n_tok, n_tok))
        att = att / att.sum(-1, keepdims=True)
        tok = att.mean(axis=1)
        proprio = rng.normal(size=(t_len, names.PROPRIO_DIM)) * 0.01
        proprio[:, :3] += np.cumsum(rng.normal(size=(t_len, 3)) * 0.005, axis=0)
        proprio[:, names.PROPRIO_SLICES["gripper_width"]] = np.where(closed, 0.03, 0.065)[:, None]
        mod_imp = np.stack(
            [
                tok[:, [j for j in range(n_tok) if j % len(modalities) == m]].sum(1)
                for m in range(len(modalities))
            ],
            1,
        )
        step_imp = tok.reshape(t_len, obs_steps, len(modalities)).sum(-1)
        writer.add(
            f"demo_{i}",
            {
                "attention": att.astype(np.float32),
                "token_importance": tok.astype(np.float32),
                "modality_importance": mod_imp.astype(np.float32),
                "step_importance": step_imp.astype(np.float32),
                "embedding": emb.astype(np.float32),
                "primitive": prim.astype(np.int64),
                "proprio": proprio.astype(np.float32),
            },
        )
    writer.close()
    return path
