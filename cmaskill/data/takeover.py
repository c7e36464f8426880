"""Expert relabelling of the states a learned policy reaches itself (DAgger-style): `collect --takeover RUN`.

A policy trained on expert demos misses its first insertion in about a third of the episodes (the stud
comes down 3-10 mm off the sleeve axis onto the sleeve wall) and then never retries: the demos never
show a state off the axis low at the rim, let alone what to do there. Here the learned policy drives
each episode until its first insertion attempt (the stud tip within 3 mm of the rim height near a
sleeve, the moment the rollout runner's ``insertion`` record describes); if the tip was at least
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.data.episode import Episode
from cmaskill_sim import names
from cmaskill_sim.errors import UserError

NEAR_RIM_MM = 3.0  # the rollout runner's insertion moment (cmaskill.rollout._InsertionApproach)
KEY = "takeover"  # the expert_kwargs entry holding the TakeoverSettings (recorded in the file's settings)


@dataclass(frozen=True)
class TakeoverSettings:
    policy: str  # a `cmaskill train` run (flat) or a `cmaskill train-skills` run (hierarchical)
    min_offset_mm: float = 2.0  # a first insertion at least this far off the axis is a miss
    press_steps: int = 3  # policy steps after the miss before the expert takes over
    keep_before: int = 4  # policy steps kept before the takeover (observation history; never imitated)
    max_policy_steps: int = 400  # no insertion attempt by then: a failed attempt
    above_rim_mm: float | None = None  # None: take over at the miss; a height: before contact (above)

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

    @property
    def hierarchical(self) -> bool:
        return (Path(self.policy) / "skills.json").is_file()

    def spec(self) -> Any:
        from cmaskill.rollout import policy_spec_from_arg

        return policy_spec_from_arg(self.policy, hierarchical=self.hierarchical)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_takeover(expert_kwargs: dict[str, Any]) -> None:
    """The source's check: valid settings, a loadable policy, a valid expert (in the parent process)."""
    from cmaskill.data.collect import _check_expert

    _policy(TakeoverSettings(**expert_kwargs[KEY]))  # a bad run dir: one line now, not in every worker
    _check_expert({k: v for k, v in expert_kwargs.items() if k != KEY})


_POLICIES: dict[str, Any] = {}  # one loaded policy per worker process


def _policy(settings: TakeoverSettings) -> Any:
    from cmaskill.rollout import make_policy

    key = str(Path(settings.policy).resolve())
    if key not in _POLICIES:
        import torch

        torch.set_num_threads(1)  # the workers already use the cores
        _POLICIES[key] = make_policy(settings.spec())
    return _POLICIES[key]


def run_takeover_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "live"
) -> Episode:
    """One episode: the policy until its missed insertion, then the expert (see the module doc).
    Cameras are rendered live whatever ``images`` says: the policy looks at them."""
    from cmaskill.rollout import _InsertionApproach, _reset_policy, _seed_global_rngs
    from cmaskill_sim import env as sim_env
    from cmaskill_sim.expert import ScriptedExpert

    cpu0 = time.process_time()
    settings = TakeoverSettings(**expert_kwargs[KEY])
    expert_kw = {k: v for k, v in expert_kwargs.items() if k != KEY}
    policy = _policy(settings)
    env = sim_env.OneLegEnv(**env_kwargs)
    insert, in_sleeve = names.PRIMITIVES.index("insert"), names.STAGES.index("leg_in_sleeve")
    prim_index = {p: i for i, p in enumerate(names.PRIMITIVES)}
    try:
        _seed_global_rngs(seed)
        obs, info = env.reset(seed=seed)
        _reset_policy(policy, seed)
        frames: dict[str, list[np.ndarray]] = {k: [] for k in obs}
        actions, rewards, dones, states, labels, deliberate = [], [], [], [], [], []
        approach = _InsertionApproach()
        expert, miss_step, takeover_step, why, trigger = None, None, None, None, None
        press = settings.press_steps if settings.above_rim_mm is None else 0
        done = False
        while not done:
            t = len(actions)
            if expert is None and miss_step is not None and t >= miss_step + press:
                if int(info.get("stage_index", 0)) >= in_sleeve:
                    why = "the thread caught the leg"  # not a miss after all
                    break
                expert = ScriptedExpert(seed=seed, **expert_kw)
                expert.take_over(obs)
                takeover_step = t
            for key, value in obs.items():
                frames[key].append(np.asarray(value))
            states.append(np.asarray(env.get_state(), dtype=np.float64))
            if expert is None:
                action = np.asarray(policy.select_action(obs), dtype=np.float32)
                labels.append(insert)
                deliberate.append(1)
            else:
                action = np.asarray(expert.act(obs), dtype=np.float32)
                labels.append(prim_index[str(expert.primitive)])
                deliberate.append(int(expert.deliberate))
            obs, reward, terminated, truncated, info = env.step(action)
            done = bool(terminated or truncated)
            actions.append(action)
            rewards.append(float(reward))
            dones.append(int(terminated))
            if expert is None:
                stud = info.get("stud")
                approach.update(stud, t + 1)
                first = approach.result
                if (
                    miss_step is None
                    and settings.above_rim_mm is not None
                    and _off_axis_above(stud, settings)
                ):
                    miss_step, trigger = t + 1, {k: round(float(v), 2) for k, v in stud.items()}
                if miss_step is None and first is not None:
                    if first["offset_mm"] < settings.min_offset_mm:
                        why = f"first insertion under {settings.min_offset_mm} mm off the axis: not a miss"
                        break
                    miss_step = t + 1
                if t + 1 >= settings.max_policy_steps:
                    why = f"no insertion attempt in {settings.max_policy_steps} policy steps"
                    break
        success = takeover_step is not None and bool(info.get("success", False))
        if why is None and not success:
            why = "the expert did not finish" if takeover_step is not None else "the policy's episode ended"
        start = max(0, (takeover_step or 0) - settings.keep_before)
        kept = {k: info[k] for k in ("stage", "stage_index", "screw_turns") if k in info}
        kept[KEY] = {
            "policy": str(settings.policy),
            "episode_steps": len(actions),
            "start_step": start,
            "takeover_step": takeover_step,
            "first_insertion": approach.result,
        }
        if settings.above_rim_mm is not None:
            kept[KEY]["trigger"] = trigger  # the stud where the expert was called in, before contact
        if why is not None:
            kept["failure"] = why  # counted in collect's summary
        if expert is not None:
            kept["expert"] = expert.episode_stats()
        cut = slice(start, None)
        return Episode(
            obs={k: np.stack(v)[cut] for k, v in frames.items()},
            actions=np.stack(actions)[cut].astype(np.float32),
            rewards=np.asarray(rewards, dtype=np.float32)[cut],
            dones=np.asarray(dones, dtype=np.uint8)[cut],
            states=np.stack(states)[cut],
            primitive=np.asarray(labels, dtype=np.int64)[cut],
            success=success,
            seed=seed,
            info=kept,
            deliberate=np.asarray(deliberate, dtype=np.uint8)[cut],
            cpu_s=time.process_time() - cpu0,
        )
    finally:
        env.close()


def _off_axis_above(stud: dict[str, float] | None, settings: TakeoverSettings) -> bool:
    """The early trigger: the stud tip near a sleeve, below ``above_rim_mm`` over the rim (and still
    above the insertion moment), and at least ``min_offset_mm`` off the axis."""
    if stud is None or stud["offset_mm"] >= 30.0:  # _InsertionApproach.NEAR_AXIS_MM
        return False
    assert settings.above_rim_mm is not None
    return (
        NEAR_RIM_MM <= stud["above_rim_mm"] < settings.above_rim_mm
        and stud["offset_mm"] >= settings.min_offset_mm
    )
