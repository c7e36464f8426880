"""Determinism that every machine checks: a seed gives the same episode on a fresh env and on a used one
(also inside ``gymnasium.vector.AsyncVectorEnv``), two runs of one episode agree bit for bit, and the
scripted expert's fixed-seed episodes succeed.

The golden recording (test_sim_golden.py) compares against stored digests and so runs only on the CPU
kinds it was recorded on; these tests compare runs made here with each other, so they hold everywhere.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cmaskill_sim  # noqa: F401  (registers the env id)
from cmaskill_sim import names
from cmaskill_sim.env import EnvConfig, OneLegEnv
from cmaskill_sim.expert import ScriptedExpert

# Small cameras keep the images in every comparison at little cost; tactile is on.
CONFIG = {"randomness": "low", "image_size": 24, "tactile": True}
SEEDS = (7, 11, 13)
WARMUP_SEED = 5  # the episode a used env ran before the compared ones


def _make_env() -> OneLegEnv:
    return OneLegEnv(config=EnvConfig(**CONFIG))


def _expert_episode(env: OneLegEnv, seed: int) -> dict[str, Any]:
    """The expert's episode ``seed`` on ``env``: actions, and per step (0 = reset) obs, reward, flags, info."""
    obs, info = env.reset(seed=seed)
    expert = ScriptedExpert(seed=seed)
    expert.reset(obs)
    run: dict[str, Any] = {"actions": [], "steps": [(obs, 0.0, False, False, info)]}
    for _ in range(env.config.max_steps):
        action = expert.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        run["actions"].append(action)
        run["steps"].append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return run


def _replay(env: OneLegEnv, seed: int, actions: list[np.ndarray]) -> list[tuple]:
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, False, False, info)]
    for action in actions:
        out.append(env.step(action))
    return out


def _assert_same_steps(expected: list[tuple], got: list[tuple], what: str) -> None:
    assert len(got) == len(expected), what
    for t, (e, g) in enumerate(zip(expected, got, strict=True)):
        obs_e, obs_g = e[0], g[0]
        assert obs_g.keys() == obs_e.keys(), (what, t)
        for key in obs_e:
            assert np.array_equal(obs_g[key], obs_e[key]), f"{what}: {key} differs at step {t} (0 = reset)"
        assert g[1:4] == e[1:4], f"{what}: reward or flags differ at step {t}"
        assert g[4] == e[4], f"{what}: info differs at step {t}"


@pytest.fixture(scope="module")
def fresh_runs() -> dict[int, dict[str, Any]]:
    """Each seed's expert episode on its own fresh env."""
    runs = {}
    for seed in SEEDS:
        env = _make_env()
        try:
            runs[seed] = _expert_episode(env, seed)
        finally:
            env.close()
    return runs


def test_fixed_seed_expert_episodes_succeed(fresh_runs) -> None:
    for seed, run in fresh_runs.items():
        info = run["steps"][-1][4]
        assert info["success"] and info["stage"] == names.STAGES[-1], (seed, info)
        assert len(run["actions"]) < 400, seed  # well inside the 700-step limit
        stages = [step[4]["stage_index"] for step in run["steps"]]
        assert stages == sorted(stages) and set(stages) == set(range(len(names.STAGES))), seed


def test_reset_with_a_seed_reproduces_the_fresh_env_episode_after_other_episodes(fresh_runs) -> None:
    env = _make_env()
    try:
        # A contact-rich episode first (push, grasp, insert, screw), then each seed in turn: every
        # compared episode follows a full assembly of another seed in the same env.
        warmup = _expert_episode(env, WARMUP_SEED)
        assert warmup["steps"][-1][4]["success"]
        for seed in SEEDS:
            fresh = fresh_runs[seed]
            _assert_same_steps(fresh["steps"], _replay(env, seed, fresh["actions"]), f"used env, seed {seed}")
    finally:
        env.close()


def _make_gym_env() -> gym.Env:
    return gym.make(names.ENV_ID, **CONFIG)


def test_async_vector_env_reset_with_seeds_reproduces_fresh_episodes(fresh_runs) -> None:
    first, second = SEEDS[0], SEEDS[1]
    # Both workers step together: compare the common length, stopping before either episode ends (the
    # vector env's autoreset differs between Gymnasium versions).
    n = min(len(fresh_runs[s]["actions"]) for s in (first, second)) - 1
    vec = gym.vector.AsyncVectorEnv([_make_gym_env, _make_gym_env])
    try:
        for seeds in ((first, second), (second, first)):  # the second round runs on used envs
            obs, _ = vec.reset(seed=list(seeds))
            for i, seed in enumerate(seeds):
                for key, value in fresh_runs[seed]["steps"][0][0].items():
                    assert np.array_equal(obs[key][i], value), (seeds, seed, key)
            for t in range(n):
                actions = np.stack([fresh_runs[s]["actions"][t] for s in seeds])
                obs, rewards, terminated, truncated, infos = vec.step(actions)
                for i, seed in enumerate(seeds):
                    e_obs, e_reward, e_term, e_trunc, e_info = fresh_runs[seed]["steps"][t + 1]
                    for key, value in e_obs.items():
                        assert np.array_equal(obs[key][i], value), f"seeds {seeds}: {key}, step {t + 1}"
                    assert (rewards[i], terminated[i], truncated[i]) == (e_reward, e_term, e_trunc)
                    assert infos["stage_index"][i] == e_info["stage_index"]
                    assert infos["screw_turns"][i] == e_info["screw_turns"]
    finally:
        vec.close(terminate=True)


def _digests(randomness: str, seed: int) -> tuple[list[str], bool]:
    """Per-step SHA-256 of every observation, the full state, reward, flags and info of the expert's
    episode ``seed`` on a fresh env; and whether it succeeded."""
    env = OneLegEnv(config=EnvConfig(**{**CONFIG, "randomness": randomness}))
    try:
        run = _expert_episode(env, seed)
    finally:
        env.close()
    out = []
    for obs, reward, terminated, truncated, info in run["steps"]:
        h = hashlib.sha256()
        for key in sorted(obs):
            h.update(key.encode() + np.ascontiguousarray(obs[key]).tobytes())
        h.update(repr((reward, terminated, truncated, sorted(info.items()))).encode())
        out.append(h.hexdigest())
    return out, bool(run["steps"][-1][4]["success"])


# The child imports this module by its folder (tests/ is not a package).
_CHILD = (
    "import json, sys; sys.path.insert(0, sys.argv[1]); from test_sim_determinism import _digests; "
    "print(json.dumps(_digests(sys.argv[2], int(sys.argv[3]))))"
)


def test_an_episode_is_bit_identical_in_another_process() -> None:
    here, success = _digests("med", 42)
    assert success  # a fixed-seed expert episode at med randomness succeeds
    child = subprocess.run(
        [sys.executable, "-c", _CHILD, str(Path(__file__).parent), "med", "42"],
        capture_output=True,
        text=True,
        check=True,
    )
    there = json.loads(child.stdout.strip().splitlines()[-1])
    assert there[1] is True
    first_bad = next((t for t, (a, b) in enumerate(zip(here, there[0], strict=False)) if a != b), None)
    assert first_bad is None and len(here) == len(there[0]), f"runs differ from step {first_bad}"
