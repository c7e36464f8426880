"""Per-skill modality selection: from CMA attention, or from the importance measured by masking.

Attention rule (stated in the README and saved in each skill's config): for each skill, average the per-step
per-modality importance over every frame labelled with that skill (importance per step sums to 1 over
the modalities, as ``cmaskill attend`` writes it), renormalise, and keep every modality whose mean
importance is at least the threshold ``T``.

Default ``T = 1 / (2 N)`` for N modalities: a modality is dropped only when the skill gives it less
than half of the uniform share ``1 / N``, i.e. the attention clearly ignores it. Because the mean
importances sum to 1, the largest is always >= 1/N > T, so the default can never leave a skill without a
modality; a larger user threshold that does is refused with a UserError naming the skill and the
largest value that would work (we do not silently fall back to the top modality, so what is saved is
exactly what the rule says).

Importance rule (``select_from_importance``, from a ``cmaskill importance`` file of a policy trained
with modality dropout): a skill keeps a modality unless masking it costs less than the tolerance
``eps`` of the skill's loss, ``(masked_loss[m] - loss_all) / loss_all < eps``. The cheapest
candidates are dropped first, and only while the modalities dropped together also cost less than
``eps`` (the file's loss of the coalition that is kept): costs measured one modality at a time need
not add up. At least one modality is always kept. Default ``eps = 0.02``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from cmaskill.errors import UserError
from cmaskill.importance import coalition_name
from cmaskill.skills.config import SelectionRule
from cmaskill_sim import names

DEFAULT_TOLERANCE = 0.02  # the importance rule's eps: masking a modality costs < 2 % of the skill's loss


@dataclass
class SkillSelection:
    """The outcome for one skill: mean importance per modality and the kept modalities (in
    names.MODALITIES order). ``measure`` "attention": importance = mean attention share, kept when >=
    ``threshold``; "importance": importance = the loss increase with the modality alone masked as a
    fraction of the skill's loss, dropped when < ``threshold`` (the tolerance) and ``dropped_cost``
    (the increase with every dropped modality masked together) stays below it too."""

    skill: int
    name: str
    frames: int
    mean_importance: dict[str, float]
    threshold: float
    modalities: list[str] = field(default_factory=list)
    measure: str = "attention"
    dropped_cost: float | None = None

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


def select_from_importance(
    doc: Mapping, skill_names: Sequence[str], tolerance: float | None = None
) -> list[SkillSelection]:
    """Select modalities per skill from a ``cmaskill importance`` document (the importance rule of
    the module docstring); ``skill_names`` are the run's skills, each of which the document must hold."""
    eps = DEFAULT_TOLERANCE if tolerance is None else float(tolerance)
    if not 0.0 < eps < 1.0:
        raise UserError(f"--tolerance {tolerance} must be in (0, 1): a fraction of the skill's loss")
    skills = doc["skills"]
    table = doc.get("coalition_loss", {}).get("policy", {})
    missing = [n for n in skill_names if n not in skills]
    if missing:
        raise UserError(
            f"the importance file has no entry for skills {missing} (it has {sorted(skills)}); run "
            "`cmaskill importance` with the same --labels as train-skills"
        )
    out = []
    for i, name in enumerate(skill_names):
        e = skills[name]
        mods = list(e["masked_loss"])  # the modalities of the policy that scored this skill
        base = float(e["loss_all"])
        if not base > 0:
            raise UserError(
                f"the importance file gives skill {name} a loss of {base}; cannot take shares of it"
            )
        cost = {m: (float(e["masked_loss"][m]) - base) / base for m in mods}
        coalition = table.get(name, {})  # mean loss per kept coalition
        dropped: list[str] = []
        dropped_cost = 0.0
        for m in sorted(mods, key=cost.__getitem__):
            if cost[m] >= eps or len(dropped) + 1 == len(mods):
                break
            key = coalition_name([x for x in mods if x not in (*dropped, m)])
            together = (float(coalition[key]) - base) / base if key in coalition else cost[m]
            if together >= eps:
                break
            dropped.append(m)
            dropped_cost = together
        out.append(
            SkillSelection(
                skill=i,
                name=str(name),
                frames=int(doc.get("windows", {}).get(name, 0)),
                mean_importance=cost,
                threshold=eps,
                modalities=[m for m in names.MODALITIES if m in mods and m not in dropped],
                measure="importance",
                dropped_cost=dropped_cost if dropped else None,
            )
        )
    return out
