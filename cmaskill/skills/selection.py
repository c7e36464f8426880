"""Per-skill modality selection from CMA attention.

Rule (stated in the README and saved in each skill's config): for each skill, average the per-step
per-modality importance over every frame labelled with that skill (importance per step sums to 1 over
the modalities, as ``cmaskill attend`` writes it), renormalise, and keep every modality whose mean
importance is at least the threshold ``T``.

Default ``T = 1 / (2 N)`` for N modalities: a modality is dropped only when the skill gives it less
than half of the uniform share ``1 / N``, i.e. the attention clearly ignores it. Because the mean
importances sum to 1, the largest is always >= 1/N > T, so the default can never leave a skill without a
modality; a larger user threshold that does is refused with a UserError naming the skill and the
largest value that would work (we do not silently fall back to the top modality, so what is saved is
exactly what the rule says).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from cmaskill.errors import UserError
from cmaskill_sim import names


def default_threshold(n_modalities: int) -> float:
    """Half the uniform share: ``1 / (2 N)``."""
    return 1.0 / (2.0 * n_modalities)


@dataclass
class SelectionRule:
    """How modalities are selected per skill (saved as JSON in each skill's config).

    threshold: keep modalities whose mean importance within the skill is >= threshold; ``None`` means
        ``1 / (2 N)`` for the N modalities in the attention file.
    """

    threshold: float | None = None

    def __post_init__(self) -> None:
        if self.threshold is not None and not (0.0 < float(self.threshold) <= 1.0):
            raise UserError(f"threshold={self.threshold} must be in (0, 1] (importances sum to 1)")

    def resolved(self, n_modalities: int) -> float:
        return default_threshold(n_modalities) if self.threshold is None else float(self.threshold)


@dataclass
class SkillSelection:
    """The outcome for one skill: mean importance per modality and the kept modalities (in
    names.MODALITIES order)."""

    skill: int
    name: str
    frames: int
    mean_importance: dict[str, float]
    threshold: float
    modalities: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def select_modalities(
    importance: Mapping[str, np.ndarray],
    labels: Mapping[str, np.ndarray],
    modalities: Sequence[str],
    skill_names: Sequence[str],
    rule: SelectionRule | None = None,
) -> list[SkillSelection]:
    """Select modalities per skill.

    Args:
        importance: demo name -> (T, M) per-step per-modality importance (rows sum to 1).
        labels: demo name -> (T,) int skill label per step (expert primitive or segment id).
        modalities: the M modality names of the importance columns.
        skill_names: name of each skill id 0..K-1.
        rule: the selection rule (default threshold 1/(2M)).
    Returns one SkillSelection per skill, in skill order.
    """
    rule = rule or SelectionRule()
    modalities = list(modalities)
    m = len(modalities)
    if m == 0:
        raise UserError("the attention file lists no modalities")
    unknown = [x for x in modalities if x not in names.MODALITIES]
    if unknown:
        raise UserError(f"attention file has unknown modalities {unknown}; valid: {list(names.MODALITIES)}")
    k = len(skill_names)
    sums = np.zeros((k, m), dtype=np.float64)
    counts = np.zeros(k, dtype=np.int64)
    common = [d for d in labels if d in importance]
    if not common:
        raise UserError(
            "the attention file shares no demo with the labels; run `cmaskill attend` on the same data"
        )
    for demo in common:
        imp = np.asarray(importance[demo], dtype=np.float64)
        lab = np.asarray(labels[demo]).astype(np.int64)
        if imp.ndim != 2 or imp.shape[1] != m:
            raise UserError(f"importance of {demo} has shape {imp.shape}, expected (T, {m})")
        if imp.shape[0] != lab.shape[0]:
            raise UserError(
                f"attention for {demo} has {imp.shape[0]} steps but its labels have {lab.shape[0]}; "
                "attention and labels must come from the same data file"
            )
        if lab.size and (lab.min() < 0 or lab.max() >= k):
            raise UserError(f"labels of {demo} hold ids outside 0..{k - 1}")
        np.add.at(sums, lab, imp)
        counts += np.bincount(lab, minlength=k)
    thr = rule.resolved(m)
    out: list[SkillSelection] = []
    for i in range(k):
        if counts[i] == 0:
            raise UserError(f"skill {i} ({skill_names[i]}) has no frame in the attention file; cannot select")
        mean = sums[i] / counts[i]
        mean = mean / mean.sum()  # renormalise: guards against importances that do not sum exactly to 1
        kept = [mod for mod, v in zip(modalities, mean, strict=True) if v >= thr]
        if not kept:
            raise UserError(
                f"threshold {thr:.4g} leaves skill {i} ({skill_names[i]}) with no modality "
                f"(its largest mean importance is {mean.max():.4g}); use --threshold <= {mean.max():.4g}"
            )
        kept = [mod for mod in names.MODALITIES if mod in kept]
        out.append(
            SkillSelection(
                skill=i,
                name=str(skill_names[i]),
                frames=int(counts[i]),
                mean_importance={mod: float(v) for mod, v in zip(modalities, mean, strict=True)},
                threshold=thr,
                modalities=kept,
            )
        )
    return out
