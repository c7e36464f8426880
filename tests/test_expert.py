"""The scripted expert: it assembles the leg, labels steps with the six primitives in order, regrasps
during the screw, and varies between episodes."""

from __future__ import annotations

import numpy as np
import pytest

from cmaskill.episodes import InsertionApproach, PolicySpec
from cmaskill.rollout import evaluate, primitives_in_order
from cmaskill_sim import names
from cmaskill_sim.env import OneLegEnv
from cmaskill_sim.expert import ScriptedExpert


def _episode(seed: int, randomness: str = "low", noise: float = 0.0, recovery: float = 0.0) -> dict:
    env = OneLegEnv(randomness=randomness, cameras=(), tactile=False)
    try:
        obs, info = env.reset(seed=seed)
        expert = ScriptedExpert(seed=seed, noise=noise, recovery=recovery)
        expert.reset(obs)
        labels, actions, insert_errors, deliberate = [], [], [], []
        approach = InsertionApproach()
        for _ in range(env.config.max_steps):
            action = expert.act(obs)
            assert action.shape == (names.ACTION_DIM,) and action.dtype == np.float32
            labels.append(expert.primitive)
            deliberate.append(expert.deliberate)
            actions.append(action)
            if expert.primitive == "insert":  # stud tip to sleeve axis (m) in the state acted on
                insert_errors.append(info["stud"]["offset_mm"] / 1000.0)
            obs, _, terminated, truncated, info = env.step(action)
            approach.update(info.get("stud"), len(actions))
            if terminated or truncated:
                break
        return {
            "approaches": (approach.result or {}).get("approaches", 0),
            "deliberate": np.array(deliberate),
            "info": info,
            "labels": labels,
            "actions": np.array(actions),
            "stats": expert.episode_stats(),
            "insert_errors": insert_errors,
        }
    finally:
        env.close()


def _collapse(labels: list[str]) -> list[str]:
    out: list[str] = []
    for label in labels:
        if not out or out[-1] != label:
            out.append(label)
    return out


def _check_success(ep: dict) -> None:
    assert ep["info"]["success"], ep["info"]
    assert ep["info"]["stage"] == names.STAGES[-1]
    assert primitives_in_order(_collapse(ep["labels"])), _collapse(ep["labels"])
    assert ep["stats"]["screw_cycles"] >= 2
    assert len(ep["labels"]) < 400  # well inside the 700-step limit


def test_expert_assembles_one_seed_low() -> None:
    _check_success(_episode(3))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("seed", "randomness", "noise"), [(0, "low", 0.0), (7, "low", 0.0), (11, "med", 0.0), (42, "med", 0.005)]
)
def test_expert_assembles_fixed_seeds(seed: int, randomness: str, noise: float) -> None:
    _check_success(_episode(seed, randomness, noise))


def test_expert_is_deterministic_and_seeds_differ() -> None:
    # the first 40 steps cover reach_base and grip_move_base: cheap, and already seed-dependent
    def first_actions(seed: int, noise: float = 0.0) -> np.ndarray:
        env = OneLegEnv(randomness="low", cameras=(), tactile=False)
        obs, _ = env.reset(seed=0)  # same world for both expert seeds
        expert = ScriptedExpert(seed=seed, noise=noise)
        expert.reset(obs)
        out = []
        for _ in range(40):
            a = expert.act(obs)
            out.append(a)
            obs, *_ = env.step(a)
        env.close()
        return np.array(out)

    a0, a0_again, a1 = first_actions(5), first_actions(5), first_actions(6)
    np.testing.assert_array_equal(a0, a0_again)
    assert np.abs(a0 - a1).max() > 1e-3  # per-episode variation: different expert seeds, other demos
    noisy = first_actions(5, noise=0.003)
    # noise only on free-space moves: the first moves differ, positions only, by a few mm
    pos_diff = np.abs(noisy[:, :3] - a0[:, :3]).max(axis=1)
    assert pos_diff[:3].max() > 1e-3 and pos_diff.max() < 0.03


def test_expert_rejects_bad_noise() -> None:
    with pytest.raises(ValueError, match="noise"):
        ScriptedExpert(seed=0, noise=-1.0)
    with pytest.raises(ValueError, match="recovery"):
        ScriptedExpert(seed=0, recovery=1.5)


def test_recovery_demo_misses_lifts_and_retries() -> None:
    plain, rec = _episode(4), _episode(4, recovery=1.0)
    _check_success(rec)
    assert plain["stats"]["insert_misses"] == 0 and plain["stats"]["insert_attempts"] == 1
    assert rec["stats"]["insert_misses"] == 1 and rec["stats"]["insert_attempts"] == 2
    # the first descent stays 4-8 mm off the axis (the stud lands on the sleeve wall), the retry
    # brings the stud back over the axis, and all of it is labelled insert
    errors = np.array(rec["insert_errors"])
    assert 0.0035 < np.median(errors[2:8]) < 0.0085
    assert errors[-1] < 0.001
    assert rec["labels"].count("insert") > plain["labels"].count("insert") + 6
    # the miss's descent (not the lift and the retry) is marked deliberate: one run of steps inside insert
    marked = np.flatnonzero(rec["deliberate"])
    assert not plain["deliberate"].any() and 3 <= marked.size <= 27
    assert np.all(np.diff(marked) == 1) and {rec["labels"][t] for t in marked} == {"insert"}
    assert rec["labels"][marked[-1] + 1] == "insert"  # the recovery follows, still labelled insert
    # the runner's insertion record sees the miss and the retry
    assert rec["approaches"] == 2 and plain["approaches"] == 1
    # the miss comes from its own stream: everything before the insertion is the same
    n = plain["labels"].index("insert")
    np.testing.assert_array_equal(plain["actions"][:n], rec["actions"][:n])


def test_runner_with_real_env_same_for_1_and_2_workers() -> None:
    # 120 steps from seed 40: an env reused after another episode diverges here (checked with a
    # caching env factory: the digests then differ), so this also checks the fresh env per episode
    kwargs = dict(
        episodes=3,
        seed=40,
        randomness="low",
        env_overrides={"cameras": (), "tactile": False, "max_steps": 120},
        progress=False,
    )
    one = evaluate(PolicySpec(kind="expert"), workers=1, **kwargs)
    two = evaluate(PolicySpec(kind="expert"), workers=2, **kwargs)
    assert one["seeds"] == two["seeds"] == [40, 41, 42]
    strip = ("wall_s", "policy_ms_per_step")
    recs1 = [{k: v for k, v in r.items() if k not in strip} for r in one["per_episode"]]
    recs2 = [{k: v for k, v in r.items() if k not in strip} for r in two["per_episode"]]
    assert recs1 == recs2
    assert all(r["steps"] == 120 and r["primitives_visited"][0] == names.PRIMITIVES[0] for r in recs1)
    assert len({r["final_obs_digest"] for r in recs1}) == 3  # different seeds, different end states
    # the expert brings the stud down onto the sleeve axis (the env's info["stud"], seen by the runner)
    assert all(r["insertion"] is not None and r["insertion"]["offset_mm"] < 1.0 for r in recs1), recs1


@pytest.mark.slow
def test_expert_stills_and_video(tmp_path) -> None:
    import imageio.v2 as imageio

    from cmaskill.video import save_expert_stills

    paths = save_expert_stills(tmp_path / "frames", seed=0)
    assert [p.stem for p in paths] == ["1_reset", "2_leg_grasp", "3_insertion", "4_success"]
    images = [imageio.imread(p) for p in paths]
    assert all(img.shape == images[0].shape for img in images)
    assert not np.array_equal(images[0], images[-1])  # the scene changed between reset and success
    res = evaluate(
        PolicySpec(kind="expert"),
        episodes=1,
        seed=0,
        env_overrides={"max_steps": 30},
        video_dir=tmp_path / "video",
        progress=False,
    )
    frames = imageio.mimread(tmp_path / "video" / "episode_000_seed0.mp4")
    assert len(frames) == res["per_episode"][0]["steps"] + 1 == 31


def test_expert_config_is_validated() -> None:
    from cmaskill_sim.expert import ExpertConfig

    with pytest.raises(ValueError, match="speed"):
        ExpertConfig(speed=0.0)
    with pytest.raises(ValueError, match="twist_steps"):
        ExpertConfig(twist_steps=0)
    assert ExpertConfig().to_dict()["twist_steps"] == 5
