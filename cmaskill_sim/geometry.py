"""Rotation helpers, numpy only. Quaternions are (x, y, z, w) as in PyBullet.

rot6d is the first two ROWS of the rotation matrix, flattened: (R[0, :], R[1, :]) -> shape (..., 6)
(DPPO / FurnitureBench action convention). Rows of a proper rotation are a right-handed orthonormal
basis too, so Gram-Schmidt on the two rows plus a cross product recovers R.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4); a zero quaternion becomes the identity."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    ident = np.zeros_like(q)
    ident[..., 3] = 1.0
    return np.where(n > _EPS, q / np.maximum(n, _EPS), ident)


def _quat_to_matrix_1(q) -> np.ndarray:
    # Scalar fast path (called many times per env step): plain floats, no array broadcasting.
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if n < _EPS:
        return np.eye(3)
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw quaternion -> (..., 3, 3) rotation matrix."""
    if len(np.shape(q)) == 1:
        return _quat_to_matrix_1(q)
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(m.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) xyzw quaternion with w >= 0 (Shepperd's method, stable)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = quat_normalize(np.array(q))
    return -q if q[3] < 0 else q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of xyzw quaternions (rotation b first, then a)."""
    if len(np.shape(a)) == 1 and len(np.shape(b)) == 1:
        ax, ay, az, aw = (float(v) for v in a)
        bx, by, bz, bw = (float(v) for v in b)
        return np.array(
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ]
        )
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit xyzw quaternion."""
    q = np.array(q, dtype=np.float64)
    q[..., :3] *= -1.0
    return q


def quat_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation of ``angle`` radians about ``axis`` (need not be unit) as an xyzw quaternion."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / max(np.linalg.norm(axis), _EPS)
    s = np.sin(angle / 2.0)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, np.cos(angle / 2.0)])


def quat_from_euler(rpy: np.ndarray) -> np.ndarray:
    """Roll-pitch-yaw (extrinsic x, then y, then z; PyBullet's convention) -> xyzw quaternion."""
    r, p, y = (float(v) for v in rpy)
    qx = quat_from_axis_angle([1, 0, 0], r)
    qy = quat_from_axis_angle([0, 1, 0], p)
    qz = quat_from_axis_angle([0, 0, 1], y)
    return quat_multiply(qz, quat_multiply(qy, qx))


def matrix_to_rot6d(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two rows, flattened."""
    m = np.asarray(m, dtype=np.float64)
    return m[..., :2, :].reshape(m.shape[:-2] + (6,))


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two rows, third row = row0 x row1.

    A degenerate input (a zero row, or parallel rows) falls back to the nearest valid basis built
    from a fixed helper axis, so random actions never produce NaN.
    """
    r6 = np.asarray(r6, dtype=np.float64)
    a = r6[..., 0:3]
    b = r6[..., 3:6]
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    a = np.where(na > _EPS, a / np.maximum(na, _EPS), np.array([1.0, 0.0, 0.0]))
    b = b - np.sum(a * b, axis=-1, keepdims=True) * a
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    # Degenerate second row: pick any unit vector orthogonal to a.
    helper = np.where(np.abs(a[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    alt = np.cross(a, helper)
    alt = alt / np.maximum(np.linalg.norm(alt, axis=-1, keepdims=True), _EPS)
    b = np.where(nb > 1e-6, b / np.maximum(nb, _EPS), alt)
    c = np.cross(a, b)
    return np.stack([a, b, c], axis=-2)


def quat_to_rot6d(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw -> (..., 6) first two rows of the rotation matrix."""
    return matrix_to_rot6d(quat_to_matrix(q))


def rot6d_to_quat(r6: np.ndarray) -> np.ndarray:
    """(6,) -> (4,) xyzw."""
    return matrix_to_quat(rot6d_to_matrix(r6))


def rotation_error(m_target: np.ndarray, m_current: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) in the world frame that rotates ``m_current`` onto ``m_target``."""
    r = np.asarray(m_target) @ np.asarray(m_current).T
    # np.clip((np.trace(r) - 1) / 2, -1, 1) in scalar operations (it runs several times a step): the
    # trace summed left to right as numpy does, min/max for clip; bit-identical (checked by a test).
    cos = min(max((r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    angle = np.arccos(cos)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-6:
        return 0.5 * v
    if np.pi - angle < 1e-4:
        # Near 180 degrees the antisymmetric part vanishes: take the axis from the symmetric part.
        k = int(np.argmax(np.diag(r)))
        axis = (r[:, k] + np.eye(3)[:, k]) / np.sqrt(max(2.0 * (1.0 + r[k, k]), _EPS))
        return axis * angle
    return v * (angle / (2.0 * np.sin(angle)))


def transform_point(pos: np.ndarray, quat: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Map point(s) ``p`` (..., 3) from the frame (pos, quat) into the parent (world) frame."""
    return np.asarray(p) @ quat_to_matrix(quat).T + np.asarray(pos)


def inverse_transform_point(pos: np.ndarray, quat: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Map world point(s) ``p`` (..., 3) into the frame (pos, quat)."""
    return (np.asarray(p) - np.asarray(pos)) @ quat_to_matrix(quat)


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)
