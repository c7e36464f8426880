"""The switching rule that turns per-step skill predictions into an active skill without chattering.

Two mechanisms, both on by default:
- hysteresis: a new skill becomes active only after ``confirm_steps`` consecutive steps whose
  prediction agrees on it;
- monotone progress: skills are ordered (expert primitives by definition, segment labels by typical
  start time), so only a move forward is accepted after ``confirm_steps``; a move back needs a much
  longer run of agreeing predictions (``regress_after``), the timeout that lets the robot recover, e.g.
  re-reach a leg it dropped; and a forward move goes at most ``max_jump`` skills ahead (a prediction
  two skills ahead moves to the next one first: the skill in between cannot have been done by a
  policy that never ran), ``None`` = no limit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from cmaskill.errors import UserError


@dataclass
class SwitchRule:
    """confirm_steps: consecutive agreeing predictions needed to switch forward (1 = no hysteresis).
    monotone: forbid quick moves back in skill order. regress_after: consecutive agreeing predictions
    needed to move back when monotone (ignored otherwise). max_jump: largest forward move at once when
    monotone (None = unlimited)."""

    confirm_steps: int = 3
    monotone: bool = True
    regress_after: int = 30
    max_jump: int | None = 1

    def __post_init__(self) -> None:
        if int(self.confirm_steps) < 1:
            raise UserError(f"confirm_steps={self.confirm_steps} must be >= 1")
        if int(self.regress_after) < 1:
            raise UserError(f"regress_after={self.regress_after} must be >= 1")
        if self.max_jump is not None and int(self.max_jump) < 1:
            raise UserError(f"max_jump={self.max_jump} must be >= 1 or None")

    def to_dict(self) -> dict:
        return asdict(self)


class SkillSwitcher:
    """Stateful rule: ``update(predicted_skill) -> active_skill``; ``switched`` tells whether the last
    update changed the active skill. The first update after ``reset`` adopts the prediction at once."""

    def __init__(self, rule: SwitchRule | None = None) -> None:
        self.rule = rule or SwitchRule()
        self.reset()

    def reset(self) -> None:
        self.active: int | None = None
        self.candidate: int | None = None
        self.run = 0
        self.switched = False
        self.switches = 0

    def update(self, predicted: int) -> int:
        predicted = int(predicted)
        self.switched = False
        if self.active is None:
            self.active = predicted
            return self.active
        if predicted == self.active:
            self.candidate, self.run = None, 0
            return self.active
        # the raw predictions must agree (a mix of different forward skills does not confirm a move)
        if predicted == self.candidate:
            self.run += 1
        else:
            self.candidate, self.run = predicted, 1
        backward = predicted < self.active
        need = self.rule.regress_after if (self.rule.monotone and backward) else self.rule.confirm_steps
        if self.run >= need:
            target = predicted
            if self.rule.monotone and self.rule.max_jump is not None:
                target = min(target, self.active + int(self.rule.max_jump))
            self.active = target
            self.candidate, self.run = None, 0
            self.switched = True
            self.switches += 1
        return self.active


def apply_switching(predictions: list[int], rule: SwitchRule | None = None) -> list[int]:
    """The active skill at every step of a sequence of per-step predictions (offline simulation)."""
    sw = SkillSwitcher(rule)
    return [sw.update(p) for p in predictions]
