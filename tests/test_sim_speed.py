"""Simulator speed work: the shortcuts give the same results as the plain code, and the physics profiles."""

from __future__ import annotations

import numpy as np
import pytest

from cmaskill_sim import names
from cmaskill_sim.env import PHYSICS_PROFILES, EnvConfig, OneLegEnv, _action_rot6d_to_matrix
from cmaskill_sim.errors import UserError
from cmaskill_sim.geometry import quat_to_matrix, rot6d_to_matrix, rotation_error
from cmaskill_sim.robot import ARM_JOINTS


def test_action_rot6d_fast_path_is_bit_identical() -> None:
    rng = np.random.default_rng(0)
    cases = [rng.normal(size=6) for _ in range(3000)]
    cases += [c.astype(np.float32).astype(np.float64) for c in cases[:1000]]
    cases += [
        np.zeros(6),
        np.r_[1.0, 0, 0, 2.0, 0, 0],
        np.r_[0, 0, 0, 0, 1.0, 0],
        np.r_[1e-12, 0, 0, 0, 1, 0],
    ]
    for c in cases:
        assert np.array_equal(_action_rot6d_to_matrix(c), rot6d_to_matrix(c)), c


def _rotation_error_numpy(m_target: np.ndarray, m_current: np.ndarray) -> np.ndarray:
    """geometry.rotation_error as first written (np.trace, np.clip): the reference for its scalar form."""
    r = m_target @ m_current.T
    angle = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-6:
        return 0.5 * v
    if np.pi - angle < 1e-4:
        k = int(np.argmax(np.diag(r)))
        return (r[:, k] + np.eye(3)[:, k]) / np.sqrt(max(2.0 * (1.0 + r[k, k]), 1e-9)) * angle
    return v * (angle / (2.0 * np.sin(angle)))


def test_rotation_error_scalar_form_is_bit_identical() -> None:
    rng = np.random.default_rng(0)
    for scale in (1e-8, 1e-4, 1e-2, 1.0, 10.0):  # near-identity, small, large and ~180 deg rotations
        for _ in range(2000):
            q1 = rng.normal(size=4)
            q2 = q1 + scale * rng.normal(size=4)
            a = quat_to_matrix(q1 / np.linalg.norm(q1))
            b = quat_to_matrix(q2 / np.linalg.norm(q2))
            assert np.array_equal(rotation_error(a, b), _rotation_error_numpy(a, b))
    flip = np.diag([1.0, -1.0, -1.0])  # exactly 180 deg
    assert np.array_equal(rotation_error(flip, np.eye(3)), _rotation_error_numpy(flip, np.eye(3)))


def test_frustum_culling_leaves_images_unchanged_and_restores_colours() -> None:
    env = OneLegEnv(image_size=48)
    try:
        env.reset(seed=1)
        rng = np.random.default_rng(0)
        body = env.robot.body
        colours = env.sim.link_colors(body)
        culled_any = 0
        for _ in range(6):
            # Random arm postures within the joint limits: links in and out of both views.
            q = rng.uniform(env.robot.lower, env.robot.upper)
            for j, qj in zip(ARM_JOINTS, q, strict=True):
                env.sim.reset_joint(body, j, float(qj))
            for cam in env.cameras.values():
                culled_any += len(cam._outside(cam.view()))
                with_cull = cam.render()
                links, cam._cull_links = cam._cull_links, []
                plain = cam.render()
                cam._cull_links = links
                assert np.array_equal(with_cull, plain)
                assert env.sim.link_colors(body) == colours  # nothing left hidden
        assert culled_any > 0  # the test exercised the culling
    finally:
        env.close()


def test_physics_profiles_fill_the_fields() -> None:
    fast = EnvConfig(physics="fast")
    for key in ("timestep", "substeps", "ik_every", "solver_iterations"):
        assert getattr(fast, key) == PHYSICS_PROFILES["fast"][key]
    assert EnvConfig.from_dict(fast.to_dict()) == fast
    assert EnvConfig().substeps == 24 and EnvConfig().physics == "default"
    with pytest.raises(UserError, match="substeps"):
        EnvConfig(physics="fast", substeps=12)
    custom = EnvConfig(timestep=1.0 / 120.0, substeps=12, ik_every=4)  # default profile: fields are free
    assert (custom.substeps, custom.physics) == (12, "default")
    with pytest.raises(UserError, match="unknown physics profile 'turbo'"):
        EnvConfig(physics="turbo")


def test_fast_profile_env_steps() -> None:
    env = OneLegEnv(physics="fast", cameras=(), tactile=True)
    try:
        obs, _ = env.reset(seed=0)
        assert env.robot.control.position_gain == PHYSICS_PROFILES["fast"]["position_gain"]
        assert env.screw.spin_keep == PHYSICS_PROFILES["fast"]["spin_keep"]
        z0 = float(obs[names.PROPRIO][2])
        a = np.concatenate([obs[names.PROPRIO][:9], [0.065]]).astype(np.float32)
        a[2] += 0.03
        for _ in range(10):
            obs, *_ = env.step(a)
        # The retuned gains still track a 3 cm lift within a few mm after 1 s.
        assert abs(float(obs[names.PROPRIO][2]) - (z0 + 0.03)) < 0.005
    finally:
        env.close()


@pytest.mark.slow
def test_fast_profile_expert_succeeds() -> None:
    from cmaskill_sim.expert import ScriptedExpert

    env = OneLegEnv(physics="fast", cameras=(), tactile=False, randomness="med")
    try:
        for seed in (500, 501):
            obs, _ = env.reset(seed=seed)
            expert = ScriptedExpert(seed=seed)
            expert.reset(obs)
            for _ in range(names.MAX_EPISODE_STEPS):
                obs, _, terminated, truncated, info = env.step(expert.act(obs))
                if terminated or truncated:
                    break
            assert info["success"], (seed, info)
    finally:
        env.close()


@pytest.mark.parametrize("profile", list(PHYSICS_PROFILES))
def test_every_profile_holds_a_grasped_leg_through_expert_speed_moves(profile: str) -> None:
    """Close across a lying leg's square body, lift it 15 cm, then jump the hand up to 3 cm per step
    (the expert's free-space speed) for 2 s: the leg moves less than 1 mm / 1 deg in the hand."""
    env = OneLegEnv(physics=profile, cameras=(), tactile=False)
    try:
        for seed in (0, 4):
            obs, _ = env.reset(seed=seed)
            parts = obs[names.PARTS_POSES].astype(np.float64)
            leg, axis = parts[7:10], quat_to_matrix(parts[10:14])[:, 2]
            x = np.array([axis[0], axis[1], 0.0]) / np.hypot(axis[0], axis[1])  # hand x along the leg
            rot = np.stack([x, np.cross([0.0, 0.0, -1.0], x), [0.0, 0.0, -1.0]], axis=1)
            for pos, width, n in ((leg + [0, 0, 0.1], 0.065, 10), (leg, 0.065, 10), (leg, 0.0, 8)):
                for _ in range(n):
                    env.step(_hand_action(pos, rot, width))
            for _ in range(10):
                env.step(_hand_action(leg + [0, 0, 0.15], rot, 0.0))
            start = _leg_in_hand(env)
            rng = np.random.default_rng(seed)
            for _ in range(20):
                env.step(_hand_action(leg + [0, 0, 0.15] + rng.uniform(-0.03, 0.03, size=3), rot, 0.0))
                pos, rel = _leg_in_hand(env)
                assert np.linalg.norm(pos - start[0]) < 1e-3, (seed, pos - start[0])
                assert np.trace(start[1].T @ rel) > 1.0 + 2.0 * np.cos(np.radians(1.0)), seed
    finally:
        env.close()


def _hand_action(pos: np.ndarray, rot: np.ndarray, width: float) -> np.ndarray:
    return np.concatenate([pos, rot[:2].ravel(), [width]]).astype(np.float32)


def _leg_in_hand(env: OneLegEnv) -> tuple[np.ndarray, np.ndarray]:
    hand_pos, hand_quat = env.robot.hand_pose()
    leg_pos, leg_quat = env.sim.base_pose(env.legs[0])
    r = quat_to_matrix(hand_quat)
    return r.T @ (leg_pos - hand_pos), r.T @ quat_to_matrix(leg_quat)
