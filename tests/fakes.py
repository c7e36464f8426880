"""Test doubles shared by several test files: ``FAKE_SOURCE``, an episode source that needs no simulator
(its episodes and their knobs: ``fake_episodes``)."""

from __future__ import annotations

from typing import Any

from fake_episodes import fake_episode

from cmaskill.data.collect import CollectConfig, EpisodeSource

__all__ = ["FAKE_SOURCE", "fake_episode"]


def _fake_code_version() -> str:
    return "fake-1"


def _no_check(cfg: CollectConfig, expert_kwargs: dict[str, Any]) -> None:
    return None


# the env settings recorded for a fake file are the env kwargs as given (no simulator to complete them)
FAKE_SOURCE = EpisodeSource(
    name="fake", run=fake_episode, env_settings=dict, code_version=_fake_code_version, check=_no_check
)
