"""Corrective snippets at the insertion (JUICER-style augmentation): `collect --snippets K`.

Learned policies fail mostly at the insertion: the stud comes down a few mm off the sleeve axis
(the thread catches within 3 mm) and the policy never corrects, because the expert's demos reach the
axis within a millimetre and show no correction from off it. A snippet shows one: the scripted expert
runs a clean episode from ``reset(seed)``; at a branch point on its path near the insertion (a stud
height over the rim drawn from ``height_mm``, from the carry's end ~29 mm above the rim down to just
above it) the hand is pushed off the axis: over ``perturb_steps`` steps its commanded pose moves
``lateral_mm`` sideways (random direction) and tilts ``tilt_deg`` about a random horizontal axis
through the stud tip, holding its height. Then the expert takes over from that state
(``ScriptedExpert.take_over``: a stud below ~9 mm over the rim is first lifted, then re-aligned, then
lowered into the sleeve) and the snippet ends ``after_steps`` steps after the thread catches the leg.

The demo written is the perturbation (labelled ``insert``, marked ``deliberate``: with
`train --deliberate skip` its actions are never imitated; its frames give the first windows their
observation history), the expert's correction and the first steps of its screwing (labelled by the
expert): about 20 steps (at most ``perturb_steps + max_steps + after_steps``), with ``source``
"snippet" and ``info["snippet"]`` saying where it branched and how far off the axis the correction
started. A snippet whose correction does not insert within ``max_steps``, whose thread catches during
the perturbation, or whose expert episode never reaches the insertion, is a failed attempt.

Attempt j makes snippet ``j % K`` of the expert episode at seed ``first_seed + j // K`` (the
collection's seed): with the seed of a demo file, the snippets branch off the very episodes of its
demos. Merge the snippet file into the demo file (`cmaskill merge demos.h5 snippets.h5 --out F`)
and train on F.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, EpisodeSource, render_from_states
from cmaskill.data.episode import Episode, EpisodeRecorder
from cmaskill.episodes import Recorder, Step, check_expert, episode_env, run_episode
from cmaskill.errors import UserError
from cmaskill.improve.runs import settings_from_dict
from cmaskill.options import helped
from cmaskill_sim import names
from cmaskill_sim.expert import ScriptedExpert
from cmaskill_sim.geometry import matrix_to_rot6d, quat_from_axis_angle, quat_to_matrix, rot6d_to_matrix
from cmaskill_sim.screw import STUD_TIP_Z

KEY = "snippets"  # the expert_kwargs entry holding the SnippetSettings (recorded in the file's settings)
LEG_INDEX = names.PART_NAMES.index("leg_0")
IN_SLEEVE = names.STAGES.index("leg_in_sleeve")
NEAR_AXIS_MM = 15.0  # the branch point lies where the carried stud is this close to the sleeve axis
MAX_PREFIX_STEPS = 400  # the expert reaches the insertion in ~70-100 steps


def _range(value: Any, name: str, lo: float, hi: float) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise UserError(f"snippet {name} must be a (low, high) pair, got {value!r}") from None
    if not lo <= a <= b <= hi:
        raise UserError(f"snippet {name} must satisfy {lo:g} <= low <= high <= {hi:g}, got ({a:g}, {b:g})")
    return (a, b)


@dataclass(frozen=True)
class SnippetSettings:
    """How snippets are made (see the module doc); lengths in mm, angles in degrees."""

    per_demo: int = helped(
        4,
        help="Make corrective snippets instead of full demos, this many per expert episode: the hand is "
        "pushed 2-8 mm off the sleeve axis (and tilted) near the insertion and the expert corrects and "
        "inserts; merge the file into the demos (`cmaskill merge`).",
    )
    first_seed: int = (
        0  # the collection's --seed: attempt j branches off the episode at seed first_seed + j // per_demo
    )
    lateral_mm: tuple[float, float] = (2.0, 8.0)  # sideways push, uniform in this range
    tilt_deg: tuple[float, float] = (0.0, 4.0)  # tilt about a horizontal axis through the stud tip
    height_mm: tuple[float, float] = (2.0, 30.0)  # stud tip over the rim at the branch point
    perturb_steps: int = 3
    max_steps: int = 30  # correction steps allowed until the thread catches the leg
    # steps kept after it caught: more than a chunk of executed actions (8 at the presets), so that the
    # windows of the correction itself survive `train --end-windows drop`
    after_steps: int = 12

    def __post_init__(self) -> None:
        if not isinstance(self.per_demo, int) or not 1 <= self.per_demo <= 100:
            raise UserError(f"--snippets must be an integer in [1, 100] per demo, got {self.per_demo!r}")
        if not isinstance(self.first_seed, int) or self.first_seed < 0:
            raise UserError(f"snippet first_seed must be a non-negative integer, got {self.first_seed!r}")
        object.__setattr__(self, "lateral_mm", _range(self.lateral_mm, "lateral_mm", 0.0, 20.0))
        object.__setattr__(self, "tilt_deg", _range(self.tilt_deg, "tilt_deg", 0.0, 15.0))
        object.__setattr__(self, "height_mm", _range(self.height_mm, "height_mm", 0.0, 40.0))
        for name, lo in (("perturb_steps", 1), ("max_steps", 1), ("after_steps", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or not lo <= value <= 200:
                raise UserError(f"snippet {name} must be an integer in [{lo}, 200], got {value!r}")

    @classmethod
    def from_dict(cls, settings: dict[str, Any]) -> SnippetSettings:
        return settings_from_dict(cls, settings, "snippet")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lateral_mm"], d["tilt_deg"], d["height_mm"] = (
            list(self.lateral_mm),
            list(self.tilt_deg),
            list(self.height_mm),
        )
        return d

    def branch(self, seed: int) -> tuple[int, int]:
        """(the expert episode's seed, the snippet's index in it) of the attempt at collect seed ``seed``."""
        j = seed - self.first_seed
        if j < 0:
            raise ValueError(f"seed {seed} lies below the collection's first seed {self.first_seed}")
        return self.first_seed + j // self.per_demo, j % self.per_demo


def snippet_source(settings: SnippetSettings) -> EpisodeSource:
    """The episode source of ``collect --snippets``: pass it to ``cmaskill.data.collect.collect``."""
    return EpisodeSource(
        name=schema.SOURCE_SNIPPET,
        run=run_snippet_episode,
        check=check_snippets,
        expert_kwargs={KEY: settings.to_dict()},
        attempts_per_demo=2,
    )


def check_snippets(cfg: CollectConfig, expert_kwargs: dict[str, Any]) -> None:
    """The source's check: the expert drives a clean path (no deliberate miss) and its settings are
    valid; the snippets' first seed is the collection's."""
    if cfg.recovery:
        raise UserError("--snippets branch off the expert's clean path: drop --recovery")
    settings = SnippetSettings.from_dict(expert_kwargs[KEY])
    if settings.first_seed != cfg.seed:
        raise UserError(
            f"snippet first_seed {settings.first_seed} must be the collection's --seed {cfg.seed}"
        )
    check_expert({k: v for k, v in expert_kwargs.items() if k != KEY})


def _stud_tip(obs: Any) -> np.ndarray:
    """World position (3,) of the task leg's stud tip from the observed part poses."""
    pose = np.asarray(obs[names.PARTS_POSES], dtype=np.float64).reshape(-1, 7)[LEG_INDEX]
    return pose[:3] + quat_to_matrix(pose[3:]) @ np.array([0.0, 0.0, STUD_TIP_Z])


class _Snippet(Recorder):
    """The expert's clean path, the perturbation at the branch point, then the expert's correction: the
    episode's policy and the recorder that watches the stud (see the module doc)."""

    def __init__(self, settings: SnippetSettings, seed: int, index: int, expert_kwargs: dict[str, Any]):
        self.settings, self.seed, self.expert_kwargs = settings, seed, expert_kwargs
        rng = np.random.default_rng([seed, index, 0x5E1])  # the snippet's own draws
        self.height = float(rng.uniform(*settings.height_mm))
        angle = float(rng.uniform(0.0, 2 * math.pi))
        self.lateral = (
            float(rng.uniform(*settings.lateral_mm))
            / 1000.0
            * np.array([math.cos(angle), math.sin(angle), 0.0])
        )
        tilt_dir = float(rng.uniform(0.0, 2 * math.pi))
        self.tilt_axis = np.array([math.cos(tilt_dir), math.sin(tilt_dir), 0.0])
        self.tilt = math.radians(float(rng.uniform(*settings.tilt_deg)))
        self.expert = ScriptedExpert(seed=seed, **expert_kwargs)
        self.started = False
        self.corrector: ScriptedExpert | None = None
        self.branch_step: int | None = None  # steps taken when the perturbation began
        self.takeover_step: int | None = None
        self.caught_step: int | None = None
        self.branch_stud: dict[str, float] | None = None
        self.start_stud: dict[str, float] | None = None
        self.stud: dict[str, float] | None = None
        self.stage = 0
        self.last_action: np.ndarray | None = None
        self.primitive: str | None = None
        self.deliberate = False

    # -- the policy protocol
    def reset(self) -> None:
        return None

    def select_action(self, obs: Any) -> np.ndarray:
        if self.corrector is not None:
            action = self.corrector.act(obs)
            self.primitive, self.deliberate = str(self.corrector.primitive), False
        elif self.branch_step is not None:
            action = self._perturbed(obs)
            self.primitive, self.deliberate = "insert", True
        else:
            if not self.started:
                self.expert.reset(obs)
                self.started = True
            action = self.expert.act(obs)
            self.primitive, self.deliberate = str(self.expert.primitive), False
        self.last_action = np.asarray(action, dtype=np.float32)
        return self.last_action

    def _perturbed(self, obs: Any) -> np.ndarray:
        """Step i of the perturbation: the branch command moved i/P of the way sideways and tilted i/P of
        the tilt about the stud tip (the tip stays put under the tilt alone)."""
        i = self._t - self.branch_step + 1
        f = min(1.0, i / self.settings.perturb_steps)
        rot = quat_to_matrix(quat_from_axis_angle(self.tilt_axis, f * self.tilt))
        pos = self.tip + f * self.lateral + rot @ (self.branch_pos - self.tip)
        return np.concatenate([pos, matrix_to_rot6d(rot @ self.branch_rot), [self.branch_width]]).astype(
            np.float32
        )

    # -- the recorder hooks
    def before_action(self, obs: Any, info: Any, t: int) -> str | None:
        self._t = t
        stud = info.get("stud")
        if self.branch_step is None and self.started:
            if self.stage >= IN_SLEEVE or t >= MAX_PREFIX_STEPS:
                return "the expert's episode never reached the branch point"
            if (
                self.expert.primitive in ("grip_move_leg", "insert")
                and stud is not None
                and stud["offset_mm"] < NEAR_AXIS_MM
                and stud["above_rim_mm"] <= self.height
            ):
                assert self.last_action is not None
                self.branch_step, self.branch_stud = t, _rounded(stud)
                self.branch_pos = self.last_action[:3].astype(np.float64)
                self.branch_rot = rot6d_to_matrix(self.last_action[3:9].astype(np.float64))
                self.branch_width = float(self.last_action[9])
                self.tip = _stud_tip(obs)
        elif self.corrector is None and self.branch_step is not None:
            if t >= self.branch_step + self.settings.perturb_steps:
                if self.stage >= IN_SLEEVE:
                    return "the thread caught the leg during the perturbation"
                self.corrector = ScriptedExpert(seed=self.seed, **self.expert_kwargs)
                self.corrector.take_over(obs)
                self.takeover_step, self.start_stud = t, _rounded(stud) if stud is not None else None
        return None

    def after_step(self, step: Step) -> str | None:
        self.stage = max(self.stage, int(step.info.get("stage_index", 0)))
        if self.corrector is None:
            return None
        assert self.takeover_step is not None
        if self.caught_step is None and self.stage >= IN_SLEEVE:
            self.caught_step = step.t
        if self.caught_step is not None and step.t >= self.caught_step + self.settings.after_steps:
            return "inserted"
        if self.caught_step is None and step.t - self.takeover_step >= self.settings.max_steps:
            return f"the correction did not insert in {self.settings.max_steps} steps"
        return None


def _rounded(stud: dict[str, float]) -> dict[str, float]:
    return {k: round(float(v), 2) for k, v in stud.items()}


def run_snippet_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "after_success"
) -> Episode:
    """One snippet (see the module doc): the episode runs camera-free, the kept steps' images are
    rendered afterwards from their states (the same images, ``render_from_states``)."""
    cpu0 = time.process_time()
    settings = SnippetSettings.from_dict(expert_kwargs[KEY])
    demo_seed, index = settings.branch(seed)
    snippet = _Snippet(settings, demo_seed, index, {k: v for k, v in expert_kwargs.items() if k != KEY})
    recorder = EpisodeRecorder()
    cameras = tuple(env_kwargs.get("cameras", names.CAMERAS))
    with episode_env(dict(env_kwargs, cameras=())) as env:
        result = run_episode(env, snippet, demo_seed, [snippet, recorder])
        success = result.stop == "inserted"
        start = snippet.branch_step if snippet.branch_step is not None else max(0, result.steps - 1)
        info: dict[str, Any] = {
            "snippet": {
                "demo_seed": demo_seed,
                "index": index,
                "branch_step": snippet.branch_step,
                "branch_stud": snippet.branch_stud,
                "lateral_mm": round(1000.0 * float(np.linalg.norm(snippet.lateral)), 2),
                "tilt_deg": round(math.degrees(snippet.tilt), 2),
                "start_stud": snippet.start_stud,  # where the correction started
                "perturb_steps": settings.perturb_steps,
                "correction_steps": None
                if snippet.takeover_step is None
                else result.steps - snippet.takeover_step,
                "caught_step": snippet.caught_step,
            },
            "stage_index": snippet.stage,
        }
        if not success:
            info["failure"] = result.stop or "the expert's episode ended before the branch point"
        episode = recorder.episode(success, demo_seed, info, start=start, always_deliberate=True)
        if cameras and (success or images == "after"):
            episode.obs = {**render_from_states(env, episode.states, cameras), **episode.obs}
    episode.source = schema.SOURCE_SNIPPET
    episode.cpu_s = time.process_time() - cpu0
    return episode
