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

The move back can also be a vote (``regress_window``): a missed grasp makes the selector name the
earlier skill most of the time, not every time (its predictions flicker between the re-reach and the
skills after it), so a run of ``regress_after`` agreeing predictions may never come; with a window, the
rule moves back when at least ``regress_after`` of the last ``regress_window`` predictions name earlier
skills, to the one of them named most often (a tie: the later skill, the smaller step back).
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import asdict, dataclass

from cmaskill.errors import UserError
from cmaskill.options import helped


@dataclass
class SwitchRule:
    """confirm_steps: consecutive agreeing predictions needed to switch forward (1 = no hysteresis).
    monotone: forbid quick moves back in skill order. regress_after: consecutive agreeing predictions
    needed to move back when monotone (ignored otherwise). max_jump: largest forward move at once when
    monotone (None = unlimited). regress_window: when set, the move back is a vote: ``regress_after``
    of the last ``regress_window`` predictions naming earlier skills (None = consecutive agreeing ones)."""

    confirm_steps: int = helped(3, help="Selector hysteresis: agreeing predictions needed to switch.")
    monotone: bool = True
    regress_after: int = helped(30, help="Agreeing predictions needed to move back a skill.")
    max_jump: int | None = helped(1, help="Most skills the selector may move ahead at once (0 = no limit).")
    regress_window: int | None = helped(
        None,
        help="Move back by a vote: REGRESS_AFTER of the last REGRESS_WINDOW predictions (0 = consecutive).",
    )

    def __post_init__(self) -> None:
        if int(self.confirm_steps) < 1:
            raise UserError(f"confirm_steps={self.confirm_steps} must be >= 1")
        if int(self.regress_after) < 1:
            raise UserError(f"regress_after={self.regress_after} must be >= 1")
        if self.max_jump is not None and int(self.max_jump) < 1:
            raise UserError(f"max_jump={self.max_jump} must be >= 1 or None")
        if self.regress_window is not None and int(self.regress_window) < int(self.regress_after):
            raise UserError(
                f"regress_window={self.regress_window} must be >= regress_after={self.regress_after} "
                "(a vote needs at least as many predictions as it counts), or None"
            )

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
        self.recent: deque[int] = deque(maxlen=self.rule.regress_window or 1)

    def _move(self, target: int) -> int:
        self.active = target
        self.candidate, self.run = None, 0
        self.recent.clear()
        self.switched = True
        self.switches += 1
        return self.active

    def update(self, predicted: int) -> int:
        predicted = int(predicted)
        self.switched = False
        if self.active is None:
            self.active = predicted
            return self.active
        voting = self.rule.monotone and self.rule.regress_window is not None
        if voting:
            self.recent.append(predicted)
            earlier = Counter(p for p in self.recent if p < self.active)
            if sum(earlier.values()) >= self.rule.regress_after:
                return self._move(max(earlier, key=lambda s: (earlier[s], s)))
        if predicted == self.active:
            self.candidate, self.run = None, 0
            return self.active
        # the raw predictions must agree (a mix of different forward skills does not confirm a move)
        if predicted == self.candidate:
            self.run += 1
        else:
            self.candidate, self.run = predicted, 1
        backward = self.rule.monotone and predicted < self.active
        if backward and voting:  # moves back only by the vote above
            return self.active
        if self.run >= (self.rule.regress_after if backward else self.rule.confirm_steps):
            target = predicted
            if self.rule.monotone and self.rule.max_jump is not None:
                target = min(target, self.active + int(self.rule.max_jump))
            return self._move(target)
        return self.active


def apply_switching(predictions: list[int], rule: SwitchRule | None = None) -> list[int]:
    """The active skill at every step of a sequence of per-step predictions (offline simulation)."""
    sw = SkillSwitcher(rule)
    return [sw.update(p) for p in predictions]
