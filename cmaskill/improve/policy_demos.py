"""A learned policy's own successful episodes as demos: the episode source `cmaskill improve` rolls out.

Each attempt runs the policy (a `cmaskill train` run, or a `train-skills` run as a hierarchy) for one
episode in an env with the demo file's settings, the cameras rendered live (the policy looks at
them), and records every step as collect records the expert's: all observation keys the env gives
(the file's cameras, proprio, tactile, parts poses), the states, the actions. A successful episode is
a demo; a failed one a failed attempt (collect keeps it only with --keep-failures). The demo's
primitive labels come from the rule in ``cmaskill.improve.labels`` (not from the policy), its
``deliberate`` marks are all 0 (every step is the policy's own choice and may be imitated), and its
``source`` is "policy". Its ``info["policy"]`` records the run, the policy's episode stats (a
hierarchy's skill sequence) and, where the policy labels its actions, how often those labels agree
with the rule's.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, EpisodeSource
from cmaskill.data.episode import Episode, EpisodeRecorder
from cmaskill.episodes import Policy, PolicySpec, cached_policy, episode_env, run_episode
from cmaskill.errors import UserError
from cmaskill.improve.labels import agreement, primitive_labels
from cmaskill.improve.runs import run_spec, settings_from_dict
from cmaskill_sim import names

KEY = "policy"  # the expert_kwargs entry holding the PolicyDemoSettings (recorded in the file's settings)


@dataclass(frozen=True)
class PolicyDemoSettings:
    """Which policy makes the demos: a `cmaskill train` run dir, or a `train-skills` run dir (a
    hierarchy: its skills.json decides)."""

    policy: str

    def __post_init__(self) -> None:
        if not Path(self.policy).is_dir():
            raise UserError(
                f"policy {self.policy!r} is not a directory; give a `cmaskill train` or `train-skills` run dir"
            )

    @classmethod
    def from_dict(cls, settings: dict[str, Any]) -> PolicyDemoSettings:
        return settings_from_dict(cls, settings, "policy-demo")

    def spec(self) -> PolicySpec:
        return run_spec(self.policy)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def policy_source(settings: PolicyDemoSettings) -> EpisodeSource:
    """The episode source of a policy's own demos: pass it to ``cmaskill.data.collect.collect``."""
    return EpisodeSource(
        name=schema.SOURCE_POLICY,
        run=run_policy_episode,
        check=check_policy_source,
        expert_kwargs={KEY: settings.to_dict()},
        live_images=True,  # the policy looks at the cameras
        attempts_per_demo=1,  # every attempt is one rollout; its success decides whether it is a demo
    )


def check_policy_source(cfg: CollectConfig, expert_kwargs: dict[str, Any]) -> None:
    """The source's check (in the parent process): no expert options, and a loadable policy."""
    if cfg.recovery or cfg.noise:
        raise UserError("a policy's own demos take no expert options: drop --recovery and --noise")
    _policy(PolicyDemoSettings.from_dict(expert_kwargs[KEY]))  # a bad run: one line now, not per worker


def _policy(settings: PolicyDemoSettings) -> Policy:
    return cached_policy(settings.spec())  # one loaded policy per worker process


def run_policy_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "live"
) -> Episode:
    """One episode of the policy from ``env.reset(seed)``, recorded as a demo (see the module doc).
    Cameras are rendered live whatever ``images`` says: the policy looks at them."""
    cpu0 = time.process_time()
    settings = PolicyDemoSettings.from_dict(expert_kwargs[KEY])
    policy = _policy(settings)
    recorder = EpisodeRecorder()
    with episode_env(env_kwargs) as env:
        result = run_episode(env, policy, seed, [recorder])
    info: dict[str, Any] = {
        k: result.info[k] for k in ("stage", "stage_index", "screw_turns") if k in result.info
    }
    if not result.success:
        info["failure"] = f"the policy's episode ended at stage {result.stage}"
    episode = recorder.episode(result.success, seed, info, always_deliberate=True)
    own = episode.primitive  # the policy's own labels (-1 where it gives none)
    episode.primitive = primitive_labels(
        episode.actions, episode.obs[names.PARTS_POSES], episode.states[:, 1]
    )
    record: dict[str, Any] = {"run": str(settings.policy), "labels": "cmaskill.improve.labels rule"}
    if (own >= 0).any():
        record["label_agreement"] = round(agreement(episode.primitive[own >= 0], own[own >= 0]), 4)
    stats = getattr(policy, "episode_stats", None)
    if callable(stats):
        record["stats"] = stats()
    info[KEY] = record
    episode.deliberate = np.zeros(episode.num_samples, dtype=np.uint8)
    episode.source = schema.SOURCE_POLICY
    episode.cpu_s = time.process_time() - cpu0
    return episode
