"""Split a total training-step budget across skills.

The paper trains one whole-trajectory policy for 1.2 M steps and six primitive policies for 200 k each,
so the default is an equal split of the baseline's budget. ``proportional`` gives each skill steps in
proportion to its number of training frames (skills with few frames then get few steps, which keeps the
number of passes over each skill's data roughly the same).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cmaskill.errors import UserError

BUDGET_MODES: tuple[str, ...] = ("equal", "proportional")


def split_budget(total: int, frames: Sequence[int], mode: str = "equal") -> list[int]:
    """Steps per skill: sums exactly to ``total``, every skill gets at least 1 step.

    Args:
        total: total optimisation steps across all skills (e.g. the baseline's budget).
        frames: number of training frames of each skill (its length is the number of skills; only
            ``proportional`` uses the values).
        mode: ``equal`` or ``proportional``.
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
        if np.any(weights <= 0):
            bad = [i for i, f in enumerate(frames) if f <= 0]
            raise UserError(f"proportional budget needs > 0 frames per skill; skills {bad} have none")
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
