"""OneLegEnv: Gymnasium contract, determinism, observations, tactile, bad input, state round trip."""

from __future__ import annotations

import ctypes

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cmaskill_sim  # noqa: F401  (registers the env id)
from cmaskill_sim import names
from cmaskill_sim.env import EnvConfig, OneLegEnv
from cmaskill_sim.errors import UserError

DOWN = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # ee z down, fingers travel along world y


def _action(pos, width: float, rot: np.ndarray = DOWN) -> np.ndarray:
    return np.concatenate([np.asarray(pos, dtype=np.float64), rot[:2].ravel(), [width]]).astype(np.float32)


@pytest.fixture(scope="module")
def env_nocam():
    env = OneLegEnv(cameras=(), tactile=True)
    yield env
    env.close()


def test_check_env_passes_through_gym_make() -> None:
    env = gym.make(names.ENV_ID, randomness="low", image_size=32)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_observation_shapes_and_dtypes() -> None:
    env = OneLegEnv(image_size=40)
    try:
        obs, info = env.reset(seed=3)
        assert set(obs) == {names.FRONT_RGB, names.WRIST_RGB, names.PROPRIO, names.TACTILE, names.PARTS_POSES}
        for cam in names.CAMERAS:
            assert obs[cam].shape == (40, 40, 3) and obs[cam].dtype == np.uint8
            assert obs[cam].std() > 5  # a real picture, not a blank frame
        assert obs[names.PROPRIO].shape == (names.PROPRIO_DIM,) and obs[names.PROPRIO].dtype == np.float32
        assert obs[names.TACTILE].shape == (names.TACTILE_DIM,) and obs[names.TACTILE].dtype == np.float32
        assert obs[names.PARTS_POSES].shape == (names.PARTS_POSES_DIM,)
        assert obs in env.observation_space
        assert info["stage"] == "start" and info["stage_index"] == 0 and info["success"] is False
        width = obs[names.PROPRIO][names.PROPRIO_SLICES["gripper_width"]]
        assert np.isclose(width, 0.065, atol=1e-3)
        assert env.render().shape == (40, 80, 3)
    finally:
        env.close()


def test_camera_free_mode_and_only_enabled_cameras() -> None:
    env = OneLegEnv(cameras=(names.WRIST_RGB,), tactile=False)
    try:
        obs, _ = env.reset(seed=0)
        assert names.WRIST_RGB in obs and names.FRONT_RGB not in obs and names.TACTILE not in obs
    finally:
        env.close()


def _rollout(env: OneLegEnv, seed: int, n: int) -> list[dict]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    out = [obs]
    start = obs[names.PROPRIO][:3].astype(np.float64)
    for _ in range(n):
        a = _action(start + rng.uniform(-0.05, 0.05, size=3), float(rng.uniform(0, 0.065)))
        obs, *_ = env.step(a)
        out.append(obs)
    return out


def test_same_seed_same_actions_bit_identical_across_envs_in_one_process() -> None:
    a, b = OneLegEnv(image_size=32), OneLegEnv(image_size=32)
    try:
        ra = _rollout(a, seed=7, n=4)
        rb = _rollout(b, seed=7, n=4)
        ra2 = _rollout(a, seed=7, n=4)  # the same env again after another episode
        for x, y, z in zip(ra, rb, ra2, strict=True):
            for k in x:
                assert np.array_equal(x[k], y[k]) and np.array_equal(x[k], z[k]), k
        other, _ = a.reset(seed=8)
        assert not np.array_equal(other[names.PARTS_POSES], ra[0][names.PARTS_POSES])
    finally:
        a.close()
        b.close()


def test_arm_tracks_absolute_targets(env_nocam: OneLegEnv) -> None:
    env_nocam.reset(seed=0)
    target = np.array([0.45, -0.1, 0.2])
    for _ in range(15):
        obs, *_ = env_nocam.step(_action(target, 0.065))
    assert np.linalg.norm(obs[names.PROPRIO][:3] - target) < 0.003
    assert np.allclose(obs[names.PROPRIO][3:9], DOWN[:2].ravel(), atol=0.02)
    # Targets outside the workspace box clip to it (z >= 0.005 is the floor of the box).
    for _ in range(10):
        obs, *_ = env_nocam.step(_action([0.45, -0.1, 0.6], 0.065))
    assert obs[names.PROPRIO][2] < 0.41


def test_tactile_zero_in_free_air_and_positive_when_squeezing(env_nocam: OneLegEnv) -> None:
    obs, _ = env_nocam.reset(seed=1)
    leg = obs[names.PARTS_POSES][7:10].astype(np.float64)
    for _ in range(12):
        obs, *_ = env_nocam.step(_action(leg + [0, 0, 0.1], 0.0))  # fingers close on nothing
    assert np.all(obs[names.TACTILE] == 0.0)
    for _ in range(12):
        obs, *_ = env_nocam.step(_action(leg + [0, 0, 0.1], 0.065))
    for _ in range(12):
        obs, *_ = env_nocam.step(_action(leg, 0.065))
    for _ in range(8):
        obs, *_ = env_nocam.step(_action(leg, 0.0))
    t = obs[names.TACTILE]
    per = names.TACTILE_PER_PAD
    nt = names.TAXEL_ROWS * names.TAXEL_COLS
    for pad in (t[:per], t[per:]):
        assert pad[nt] > 5.0  # net normal force (N)
        assert np.isclose(pad[:nt].sum(), pad[nt], rtol=1e-4)
        assert (pad[:nt] > 0).sum() >= 4  # spread over the pad, not one point
    width = obs[names.PROPRIO][15]
    assert 0.027 < width < 0.031  # closed on the 30 mm leg
    for _ in range(15):
        obs, _, _, _, info = env_nocam.step(_action(leg + [0, 0, 0.12], 0.0))
    assert obs[names.PARTS_POSES][9] > 0.1  # the leg came up with the gripper
    assert info["stage"] == "leg_grasped"


def test_truncation_at_max_steps() -> None:
    env = OneLegEnv(cameras=(), max_steps=3)
    try:
        obs, _ = env.reset(seed=0)
        hold = _action(obs[names.PROPRIO][:3], 0.065, rot=np.eye(3))
        flags = [env.step(hold)[3] for _ in range(3)]
        assert flags == [False, False, True]
    finally:
        env.close()


def test_state_round_trip(env_nocam: OneLegEnv) -> None:
    obs, _ = env_nocam.reset(seed=2)
    for _ in range(3):
        env_nocam.step(_action(obs[names.PROPRIO][:3] + [0, 0.02, -0.02], 0.03))
    state = env_nocam.get_state()
    assert state.dtype == np.float64 and state.shape == (env_nocam.state_dim,)
    after = [env_nocam.step(_action([0.5, 0.0, 0.15], 0.065))[0] for _ in range(3)]
    env_nocam.set_state(state)
    assert np.allclose(env_nocam.get_state(), state)
    again = [env_nocam.step(_action([0.5, 0.0, 0.15], 0.065))[0] for _ in range(3)]
    for x, y in zip(after, again, strict=True):
        assert np.allclose(x[names.PROPRIO][:3], y[names.PROPRIO][:3], atol=1e-3)
        assert np.allclose(x[names.PARTS_POSES], y[names.PARTS_POSES], atol=1e-3)


@pytest.mark.parametrize(
    "bad",
    [np.zeros(9), np.zeros((2, 10)), np.r_[np.zeros(9), np.nan], np.r_[np.inf, np.zeros(9)], "abc"],
)
def test_bad_actions_raise_user_error(env_nocam: OneLegEnv, bad) -> None:
    env_nocam.reset(seed=0)
    with pytest.raises(UserError, match="action"):
        env_nocam.step(bad)


def test_bad_config_values_name_the_value_and_the_choices() -> None:
    with pytest.raises(UserError, match=r"'high'.*low, med"):
        EnvConfig(randomness="high")
    with pytest.raises(UserError, match=r"'rear_rgb'.*front_rgb, wrist_rgb"):
        OneLegEnv(cameras=("rear_rgb",))
    with pytest.raises(UserError, match="image_size"):
        EnvConfig(image_size=4)
    with pytest.raises(UserError, match="timestep"):
        EnvConfig(substeps=10)
    with pytest.raises(UserError, match="solver_iterations"):
        EnvConfig(solver_iterations=0)


def test_config_json_round_trip() -> None:
    import json

    cfg = EnvConfig(randomness="med", image_size=64, cameras=(names.FRONT_RGB,), tactile=False)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert EnvConfig.from_dict(d) == cfg
    with pytest.raises(UserError, match="unknown env config keys"):
        EnvConfig.from_dict({**d, "bogus": 1})


def test_creating_envs_prints_nothing_on_stdout(capfd) -> None:
    # pybullet's C code prints "argv[0]=" at every connect; a rollout makes one env per episode
    for _ in range(2):
        env = OneLegEnv(EnvConfig(cameras=()))
        env.close()
    ctypes.CDLL(None).fflush(None)  # what C buffered must show up now, not at exit
    assert capfd.readouterr().out == ""
