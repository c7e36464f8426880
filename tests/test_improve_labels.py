"""The primitive labels of demos the expert did not drive (cmaskill.improve.labels) agree with the
expert's own labels on expert episodes, where those are known."""

from __future__ import annotations

import numpy as np
import pytest

from cmaskill.data.collect import record_episode
from cmaskill.episodes import ExpertPolicy, episode_env
from cmaskill.improve.labels import agreement, primitive_labels
from cmaskill_sim import names


@pytest.mark.parametrize(
    ("seed", "expert"),
    [(3, {}), (5, {"recovery": 1.0}), (8, {"noise": 0.003})],
    ids=["clean", "deliberate-miss", "action-noise"],
)
def test_the_rule_agrees_with_the_experts_labels(seed: int, expert: dict) -> None:
    with episode_env({"cameras": (), "randomness": "low"}) as env:
        episode = record_episode(env, ExpertPolicy(**expert), seed)
    assert episode.success
    rule = primitive_labels(episode.actions, episode.obs[names.PARTS_POSES], episode.states[:, 1])
    # the transitions are the expert's, off by a step or two after a release
    assert agreement(rule, episode.primitive) >= 0.98
    runs = [int(p) for i, p in enumerate(rule) if i == 0 or rule[i - 1] != p]
    assert runs == list(range(len(names.PRIMITIVES)))  # each primitive once, in order


def test_a_base_retry_goes_back_to_reach_base() -> None:
    """A release before the top reached the corner is followed by reach_base once the hand heads back
    for the top (synthetic commands: close, open, lift, then move toward the top)."""
    n = 8
    actions = np.zeros((n, names.ACTION_DIM))
    actions[:, 9] = [0.065, 0.0, 0.0, 0.065, 0.065, 0.065, 0.065, 0.065]  # close at 1, open at 3
    actions[:, :2] = [[0.5, 0.1]] * 5 + [[0.5, 0.09], [0.5, 0.05], [0.5, 0.02]]  # lift, then toward the top
    poses = np.zeros((n, len(names.PART_NAMES), 7))
    poses[:, :, 6] = 1.0  # identity quaternions (everything lying as built: no stud near a sleeve)
    poses[:, 0, :2] = [0.5, 0.0]  # the top
    poses[:, 1, :2] = [0.3, 0.3]  # the leg
    labels = primitive_labels(actions, poses.reshape(n, -1), np.zeros(n))
    p = [names.PRIMITIVES[i] for i in labels]
    assert p[:5] == ["reach_base"] + ["grip_move_base"] * 4 and p[6:] == ["reach_base"] * 2
