"""Skills and hierarchy: per-skill step budgets, modality selection (from attention or from measured
importance), the skill selector, per-skill policy training (`train-skills`) and the hierarchical policy
(`rollout --hierarchical`).

Modules: ``config`` (TrainSkillsConfig, SelectorConfig, SelectionRule: light, so the CLI builds its
options from them), ``budget`` (split_budget), ``selection`` (select_modalities,
select_from_importance), ``switching`` (SwitchRule, SkillSwitcher), ``selector`` (SkillSelector,
train_selector), ``hierarchical`` (HierarchicalPolicy, the runner's "hierarchical" kind), ``labels``
(expert or segment labels checked against a demo file), ``train_skills`` (train_skills, plan_skills),
``compare`` (per-primitive validation loss against the whole-trajectory policy).

Heavy modules (torch, training) are imported by their users; importing this package is cheap.
"""

from cmaskill.skills.budget import split_budget
from cmaskill.skills.config import SelectionRule
from cmaskill.skills.selection import select_modalities

__all__ = ["SelectionRule", "select_modalities", "split_budget"]
