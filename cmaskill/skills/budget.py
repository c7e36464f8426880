"""Split a total training-step budget across skills.

The paper trains one whole-trajectory policy for 1.2 M steps and six primitive policies for 200 k each,
so the default is an equal split of the baseline's budget. ``matched`` gives each skill the share of
updates the whole-trajectory run spends on its frames: that run samples windows with primitive
balancing (``train --primitive-balance B``: a primitive of frame share f gets draws ∝ f^(1−B)), so a
skill's share is the sum of those sampling weights over its frames. Then each skill policy sees its
frames as often as the whole-trajectory policy did, and a difference in loss comes from specialising,
not from more or fewer updates; with ``equal`` the skill of screwing (60 % of frames) gets a sixth of
the steps while the whole-trajectory run spends about a third on it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cmaskill.errors import UserError

BUDGET_MODES: tuple[str, ...] = ("equal", "matched")


def split_budget(total: int, frames: Sequence[int], mode: str = "equal") -> list[int]:
    """Steps per skill: sums exactly to ``total``, every skill gets at least 1 step.

    Args:
        total: total optimisation steps across all skills (e.g. the baseline's budget).
        frames: a weight per skill (its length is the number of skills; ``equal`` ignores the values):
            for ``matched`` the whole-trajectory run's sampling weight summed over its frames
            (``matched_exposure``).
        mode: ``equal`` or ``matched`` (split by ``frames``).
    Rounding uses the largest-remainder method, ties broken toward earlier skills, so the result is
    deterministic and the sum exact.
    """
    n = len(frames)
    if mode not in BUDGET_MODES:
        raise UserError(f"budget mode {mode!r} is not one of {', '.join(BUDGET_MODES)}")
    if n == 0:
        raise UserError("cannot split a step budget across zero skills")
    if int(total) != total or total < n:
        raise UserError(f"total_steps={total} must be an integer >= the number of skills ({n})")
    total = int(total)
    if mode == "equal":
        weights = np.ones(n, dtype=np.float64)
    else:
        weights = np.asarray(frames, dtype=np.float64)
        if not np.all(np.isfinite(weights) & (weights > 0)):
            bad = [i for i, w in enumerate(weights) if not (np.isfinite(w) and w > 0)]
            raise UserError(f"{mode} budget needs > 0 frames per skill; skills {bad} have none")
    # Reserve the guaranteed 1 step per skill, then share the rest by weight.
    rest = total - n
    exact = rest * weights / weights.sum()
    base = np.floor(exact).astype(np.int64)
    short = rest - int(base.sum())
    # Largest remainders first; a stable sort keeps earlier skills first among ties.
    order = np.argsort(-(exact - base), kind="stable")
    base[order[:short]] += 1
    out = [int(b) + 1 for b in base]
    assert sum(out) == total
    return out


def matched_exposure(
    primitives: Sequence[np.ndarray], labels: Sequence[np.ndarray], k: int, balance: float
) -> list[float]:
    """Share of a primitive-balanced whole-trajectory run's draws that land on each of ``k`` skills.

    ``primitives`` and ``labels``: per training demo, the expert primitive and the skill label of
    every frame. The run draws a frame of primitive p with weight f_p^(1-balance) / n_p (f_p its frame
    share, n_p its frame count; ``cmaskill.train.balanced_window_weights``), so a skill's share is the
    sum of those weights over its frames; balance 0 gives plain frame shares.
    """
    from cmaskill.train import balanced_window_weights  # torch: only the matched budget pays for it

    prim = np.concatenate([np.asarray(p, dtype=np.int64).reshape(-1) for p in primitives])
    lab = np.concatenate([np.asarray(x, dtype=np.int64).reshape(-1) for x in labels])
    if prim.shape != lab.shape:
        raise UserError(f"{prim.size} primitive frames but {lab.size} labelled frames; they must match")
    w = balanced_window_weights(prim, float(balance))
    if w is None:
        w = np.ones(prim.size, dtype=np.float64)
    share = np.bincount(lab, weights=w, minlength=k)[:k]
    return [float(x) for x in share / share.sum()]
