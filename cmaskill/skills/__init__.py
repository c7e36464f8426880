"""Skills and hierarchy: per-skill step budgets, attention-based modality selection, the skill
selector, per-skill policy training (`train-skills`) and the hierarchical policy (`rollout --hierarchical`).

Heavy modules (torch, training) are imported lazily by their users; importing this package is cheap.
"""

from cmaskill.skills.budget import split_budget
from cmaskill.skills.selection import SelectionRule, select_modalities

__all__ = ["SelectionRule", "select_modalities", "split_budget"]
