"""Rotation helpers: round trips and the rot6d convention (first two rows)."""

from __future__ import annotations

import numpy as np

from cmaskill_sim import geometry as g


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quat_matrix_round_trip() -> None:
    for q in _random_quats(50):
        m = g.quat_to_matrix(q)
        assert np.allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(m), 1.0)
        q2 = g.matrix_to_quat(m)
        assert np.allclose(q2, q * np.sign(q[3]), atol=1e-9)


def test_rot6d_is_first_two_rows_and_round_trips() -> None:
    for q in _random_quats(50, seed=1):
        m = g.quat_to_matrix(q)
        r6 = g.quat_to_rot6d(q)
        assert np.allclose(r6, np.concatenate([m[0], m[1]]))
        assert np.allclose(g.rot6d_to_matrix(r6), m, atol=1e-12)


def test_rot6d_gram_schmidt_and_degenerate_input() -> None:
    m = g.quat_to_matrix(_random_quats(1, seed=2)[0])
    noisy = g.matrix_to_rot6d(m) * 3.0 + np.r_[0, 0, 0, 0.1 * m[0]]  # scaled, second row tilted
    assert np.allclose(g.rot6d_to_matrix(noisy), m, atol=1e-9)
    for bad in (np.zeros(6), np.r_[1.0, 0, 0, 2.0, 0, 0]):
        r = g.rot6d_to_matrix(bad)
        assert np.all(np.isfinite(r)) and np.allclose(r @ r.T, np.eye(3), atol=1e-9)


def test_quaternion_product_matches_matrices_and_pybullet_convention() -> None:
    a, b = _random_quats(2, seed=3)
    assert np.allclose(g.quat_to_matrix(g.quat_multiply(a, b)), g.quat_to_matrix(a) @ g.quat_to_matrix(b))
    qz = g.quat_from_axis_angle([0, 0, 1], np.pi / 2)
    assert np.allclose(g.quat_to_matrix(qz) @ [1, 0, 0], [0, 1, 0])
    import pybullet as p

    rpy = (0.3, -0.4, 1.1)
    assert np.allclose(g.quat_from_euler(rpy), p.getQuaternionFromEuler(rpy), atol=1e-12)


def test_rotation_error_recovers_axis_angle() -> None:
    base = g.quat_to_matrix(_random_quats(1, seed=4)[0])
    for angle in (0.0, 0.3, 2.0, np.pi - 1e-6):
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        target = g.quat_to_matrix(g.quat_from_axis_angle(axis, angle)) @ base
        err = g.rotation_error(target, base)
        assert np.isclose(np.linalg.norm(err), angle, atol=1e-5)
        if angle > 0:
            assert np.allclose(err / np.linalg.norm(err), axis, atol=1e-4)
