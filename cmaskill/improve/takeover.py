"""Expert relabelling of the states a learned policy reaches itself (DAgger-style): `collect --takeover RUN`.

A policy trained on expert demos misses some first insertions (the stud comes down a few mm off the
sleeve axis onto the sleeve wall) and then never retries: the demos never show a state off the axis
low at the rim, let alone what to do there. Here the learned policy drives
each episode until its first insertion attempt (the stud tip within 3 mm of the rim height near a
sleeve, the moment ``cmaskill.episodes.InsertionApproach`` records); if the tip was at least
``min_offset_mm`` off the axis there and the thread did not catch it, the policy keeps pushing for
``press_steps`` more steps, and then the scripted expert takes over from that state
(``ScriptedExpert.take_over``): it lifts the stud to ~9 mm above the rim, re-aligns, inserts and screws.

With ``above_rim_mm`` set the expert takes over earlier, before any contact: at the first step the stud
tip is below that height over the rim (near a sleeve) while at least ``min_offset_mm`` off the axis; the
expert then re-aligns from there and inserts. The relabelled states are then approach states, where the
right action is a lateral correction, rather than states on the sleeve wall, where it is a lift (which
clean demos never show from a nearby state).

The demo written is the end of the episode: ``keep_before`` policy steps before the takeover (labelled
``insert`` and marked ``deliberate``, so `train --deliberate skip` never imitates them; they give the
first windows their observation history) and every expert step after it, labelled by the expert. A
demo therefore starts mid-episode at the policy's miss; its ``info["takeover"]`` records where. An
episode whose policy insertion was not a miss, never happened within ``max_policy_steps``, or that the
expert did not finish, counts as a failed attempt (nothing is written).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.data.collect import CollectConfig, EpisodeSource
from cmaskill.data.episode import Episode, EpisodeRecorder
from cmaskill.episodes import (
    InsertionApproach,
    Policy,
    PolicySpec,
    Recorder,
    Step,
    cached_policy,
    check_expert,
    episode_env,
    reset_policy,
    run_episode,
)
from cmaskill.errors import UserError
from cmaskill.improve.runs import is_hierarchy, run_spec, settings_from_dict
from cmaskill_sim import names
from cmaskill_sim.expert import ScriptedExpert

NEAR_RIM_MM = InsertionApproach.NEAR_RIM_MM  # the insertion moment
KEY = "takeover"  # the expert_kwargs entry holding the TakeoverSettings (recorded in the file's settings)


@dataclass(frozen=True)
class TakeoverSettings:
    """How a learned policy's episode is handed to the expert (``collect --takeover RUN``)."""

    policy: str = field(
        metadata={
            "help": "Expert relabelling of a learned policy's own misses: the run (a `cmaskill train` or "
            "`train-skills` run) drives each episode until its first insertion; when that misses the "
            "sleeve axis, the expert takes over from there (lift, re-align, insert, screw) and the demo "
            "is the policy's last steps (marked, never imitated with `train --deliberate skip`) plus the "
            "expert's."
        }
    )
    min_offset_mm: float = field(
        default=2.0,
        metadata={
            "help": "With --takeover: a first insertion at least this far off the axis (mm) is a miss."
        },
    )
    press_steps: int = 3  # policy steps after the miss before the expert takes over
    keep_before: int = 4  # policy steps kept before the takeover (observation history; never imitated)
    max_policy_steps: int = 400  # no insertion attempt by then: a failed attempt
    above_rim_mm: float | None = field(
        default=None,
        metadata={
            "help": "With --takeover: take over before contact, as soon as the stud tip is below this "
            "height over the rim (mm, e.g. 15) while at least --takeover-min-offset off the axis; the "
            "expert re-aligns from there (default: at the miss on the sleeve wall, then lift)."
        },
    )

    def __post_init__(self) -> None:
        if not Path(self.policy).exists():
            raise UserError(f"--takeover {self.policy!r}: no such run (give a `cmaskill train` run dir)")
        if not 0.0 <= self.min_offset_mm <= 30.0:
            raise UserError(f"takeover min_offset_mm must be in [0, 30], got {self.min_offset_mm!r}")
        if self.above_rim_mm is not None and not (
            isinstance(self.above_rim_mm, (int, float)) and NEAR_RIM_MM < self.above_rim_mm <= 50.0
        ):
            raise UserError(
                f"takeover above_rim_mm must be in ({NEAR_RIM_MM:g}, 50] mm (or unset: take over at the "
                f"miss), got {self.above_rim_mm!r}"
            )
        for name in ("press_steps", "keep_before", "max_policy_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (1 if name == "max_policy_steps" else 0):
                raise UserError(f"takeover {name} must be a non-negative integer, got {value!r}")

    @classmethod
    def from_dict(cls, settings: dict[str, Any]) -> TakeoverSettings:
        """Settings from a dict (e.g. a file's recorded ones); UserError for an unknown field."""
        return settings_from_dict(cls, settings, "takeover")

    @property
    def hierarchical(self) -> bool:
        return is_hierarchy(self.policy)

    def spec(self) -> PolicySpec:
        return run_spec(self.policy)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def takeover_source(settings: TakeoverSettings) -> EpisodeSource:
    """The episode source of ``collect --takeover``: pass it to ``cmaskill.data.collect.collect``."""
    return EpisodeSource(
        name="takeover",
        run=run_takeover_episode,
        check=check_takeover,
        expert_kwargs={KEY: settings.to_dict()},
        live_images=True,  # the policy looks at the cameras
        # an attempt yields a demo only when the policy misses (some of its insertions)
        attempts_per_demo=5,
    )


def check_takeover(cfg: CollectConfig, expert_kwargs: dict[str, Any]) -> None:
    """The source's check (in the parent process): no expert-mistake options, valid settings, a
    loadable policy, a valid expert."""
    if cfg.recovery or cfg.keep_failures:
        raise UserError(
            "--takeover demos start at the policy's own miss: drop --recovery and --keep-failures"
        )
    _policy(
        TakeoverSettings.from_dict(expert_kwargs[KEY])
    )  # a bad run dir: one line now, not in every worker
    check_expert({k: v for k, v in expert_kwargs.items() if k != KEY})


def _policy(settings: TakeoverSettings) -> Policy:
    return cached_policy(settings.spec())  # one loaded policy per worker process


class _Takeover(Recorder):
    """The learned policy until its missed insertion, then the scripted expert: the episode's policy
    and the recorder that watches the stud for the miss (see the module doc).

    ``primitive`` and ``deliberate`` label each action: the policy's steps are "insert" and marked
    deliberate (never imitated), the expert's carry its own labels.
    """

    def __init__(self, policy: Policy, settings: TakeoverSettings, seed: int, expert_kwargs: dict[str, Any]):
        self.policy, self.settings, self.seed, self.expert_kwargs = policy, settings, seed, expert_kwargs
        self.press = settings.press_steps if settings.above_rim_mm is None else 0
        self.approach = InsertionApproach()
        self.expert: ScriptedExpert | None = None
        self.miss_step: int | None = None
        self.takeover_step: int | None = None
        self.trigger: dict[str, float] | None = None
        self.primitive: str | None = None
        self.deliberate = True

    # -- the policy protocol
    def reset(self, seed: int | None = None) -> None:
        reset_policy(self.policy, seed)

    def select_action(self, obs: Any) -> np.ndarray:
        if self.expert is None:
            self.primitive, self.deliberate = "insert", True
            return np.asarray(self.policy.select_action(obs), dtype=np.float32)
        action = np.asarray(self.expert.act(obs), dtype=np.float32)
        self.primitive, self.deliberate = str(self.expert.primitive), bool(self.expert.deliberate)
        return action

    # -- the recorder hooks
    def before_action(self, obs: Any, info: Any, t: int) -> str | None:
        if self.expert is None and self.miss_step is not None and t >= self.miss_step + self.press:
            if int(info.get("stage_index", 0)) >= names.STAGES.index("leg_in_sleeve"):
                return "the thread caught the leg"  # not a miss after all
            self.expert = ScriptedExpert(seed=self.seed, **self.expert_kwargs)
            self.expert.take_over(obs)
            self.takeover_step = t
        return None

    def after_step(self, step: Step) -> str | None:
        if self.takeover_step is not None and step.t > self.takeover_step:
            return None  # the expert drives
        settings = self.settings
        stud = step.info.get("stud")
        self.approach.update(stud, step.t)
        first = self.approach.result
        if self.miss_step is None and settings.above_rim_mm is not None and _off_axis_above(stud, settings):
            self.miss_step, self.trigger = step.t, {k: round(float(v), 2) for k, v in stud.items()}
        if self.miss_step is None and first is not None:
            if first["offset_mm"] < settings.min_offset_mm:
                return f"first insertion under {settings.min_offset_mm} mm off the axis: not a miss"
            self.miss_step = step.t
        if step.t >= settings.max_policy_steps:
            return f"no insertion attempt in {settings.max_policy_steps} policy steps"
        return None


def run_takeover_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "live"
) -> Episode:
    """One episode: the policy until its missed insertion, then the expert (see the module doc).
    Cameras are rendered live whatever ``images`` says: the policy looks at them."""
    cpu0 = time.process_time()
    settings = TakeoverSettings.from_dict(expert_kwargs[KEY])
    takeover = _Takeover(
        _policy(settings), settings, seed, {k: v for k, v in expert_kwargs.items() if k != KEY}
    )
    recorder = EpisodeRecorder()
    with episode_env(env_kwargs) as env:
        result = run_episode(env, takeover, seed, [takeover, recorder])
    info = result.info
    success = takeover.takeover_step is not None and bool(info.get("success", False))
    why = result.stop
    if why is None and not success:
        why = (
            "the expert did not finish"
            if takeover.takeover_step is not None
            else "the policy's episode ended"
        )
    start = max(0, (takeover.takeover_step or 0) - settings.keep_before)
    kept: dict[str, Any] = {k: info[k] for k in ("stage", "stage_index", "screw_turns") if k in info}
    kept[KEY] = {
        "policy": str(settings.policy),
        "episode_steps": result.steps,
        "start_step": start,
        "takeover_step": takeover.takeover_step,
        "first_insertion": takeover.approach.result,
    }
    if settings.above_rim_mm is not None:
        kept[KEY]["trigger"] = takeover.trigger  # the stud where the expert was called in, before contact
    if why is not None:
        kept["failure"] = why  # counted in collect's summary
    if takeover.expert is not None:
        kept["expert"] = takeover.expert.episode_stats()
    episode = recorder.episode(success, seed, kept, start=start, always_deliberate=True)
    episode.cpu_s = time.process_time() - cpu0
    return episode


def _off_axis_above(stud: dict[str, float] | None, settings: TakeoverSettings) -> bool:
    """The early trigger: the stud tip near a sleeve, below ``above_rim_mm`` over the rim (and still
    above the insertion moment), and at least ``min_offset_mm`` off the axis."""
    if stud is None or stud["offset_mm"] >= InsertionApproach.NEAR_AXIS_MM:
        return False
    assert settings.above_rim_mm is not None
    return (
        NEAR_RIM_MM <= stud["above_rim_mm"] < settings.above_rim_mm
        and stud["offset_mm"] >= settings.min_offset_mm
    )
