"""Franka Panda: end-effector tracking by differential IK on a joint position drive, coupled gripper.

The end-effector frame is ``panda_grasptarget`` (0.1034 m beyond ``panda_hand``; its z axis points out
of the palm between the fingers, its y axis along the finger travel). Targets are absolute poses in the
robot base frame (= world frame here); positions are clipped to FurnitureBench's workspace box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cmaskill_sim.bullet import BulletSim
from cmaskill_sim.geometry import rotation_error

_EYE6 = np.eye(6)
_EYE7 = np.eye(7)
RESET_JOINTS = np.array([-0.0263, 0.3759, 0.1249, -2.1383, -0.0943, 2.4965, 0.0192])
EE_LOW = np.array([0.3, -0.55, 0.005])
EE_HIGH = np.array([0.8, 0.55, 0.4])
GRIPPER_MAX = 0.065  # task's max opening (m), the URDF allows 0.08
ARM_JOINTS = [0, 1, 2, 3, 4, 5, 6]
FINGER_JOINTS = [9, 10]
LEFT_FINGER, RIGHT_FINGER = 9, 10
HAND_LINK = 8
EE_LINK = 11
ARM_FORCES = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
FINGER_FORCE = 20.0  # N per finger (URDF effort limit)
_ALL_JOINTS = ARM_JOINTS + FINGER_JOINTS
# Links whose visual shape is their collision mesh (same file, same origin in the URDF): their
# collision AABB bounds what the renderer draws (sensors.Camera culls them by it).
VISUAL_IS_COLLISION_LINKS = [-1, 0, 1, 2, 3, 4, 5, 6, HAND_LINK]


@dataclass(frozen=True)
class ControlConfig:
    """Gains of the end-effector tracker (see ``PandaRobot``)."""

    position_gain: float = 0.3  # PyBullet motor ERP-like gain per substep
    damping: float = 0.01  # damped least squares lambda
    max_step_pos: float = 0.04  # m of Cartesian error fed to one IK update (keeps it linear)
    max_step_rot: float = 0.4  # rad, same for rotation
    null_gain: float = 0.01  # pull of the redundant joint toward the reset posture
    finger_gain: float = 0.2


def _axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation of ``angle`` about the unit ``axis``."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return _EYE3 + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


_EYE3 = np.eye(3)


class PandaRobot:
    """The arm and gripper, driven through ``BulletSim``."""

    def __init__(self, sim: BulletSim, control: ControlConfig | None = None) -> None:
        self.sim = sim
        self.control = control or ControlConfig()
        self.body = sim.load(
            "panda", "panda/panda.urdf", (0.0, 0.0, 0.0), fixed=True, inertia_from_file=False
        )
        infos = [sim.joint_info(self.body, j) for j in ARM_JOINTS]
        self.lower = np.array([i["lower"] for i in infos])
        self.upper = np.array([i["upper"] for i in infos])
        # The URDF's <mimic> is ignored by PyBullet: a gear keeps the two fingers symmetric.
        self.gear = sim.create_gear(self.body, LEFT_FINGER, RIGHT_FINGER, ratio=-1.0, max_force=50.0, erp=0.1)
        for link in FINGER_JOINTS:
            # Low spinning friction would let a held leg slip in the jaws during the screw twist.
            sim.change_dynamics(self.body, link, lateralFriction=1.0, spinningFriction=0.1)
        self.q_des = RESET_JOINTS.copy()
        self.width_des = GRIPPER_MAX
        self._start_pos = np.zeros(3)
        self._start_rot = np.eye(3)
        self._goal_pos = np.zeros(3)
        self._goal_rot = np.eye(3)

    # ---- state ------------------------------------------------------------------------------------
    def reset(self) -> None:
        for j, q in zip(ARM_JOINTS, RESET_JOINTS, strict=True):
            self.sim.reset_joint(self.body, j, q)
        for j in FINGER_JOINTS:
            self.sim.reset_joint(self.body, j, GRIPPER_MAX / 2)
        self.q_des = RESET_JOINTS.copy()
        self.width_des = GRIPPER_MAX
        pos, rot = self.ee_pose()
        self._start_pos, self._start_rot = pos, rot
        self._goal_pos, self._goal_rot = pos, rot
        self._set_axis_angle()
        self.apply_motors()

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position (3,) and rotation matrix (3, 3), world frame."""
        return self.sim.link_pose(self.body, EE_LINK)

    def ee_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position (3,), quaternion xyzw (4,), linear (3,) and angular (3,) velocity, world frame."""
        return self.sim.link_state(self.body, EE_LINK)

    def joint_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Arm (7,) and finger (2,) joint positions."""
        q, _ = self.sim.joint_states(self.body, ARM_JOINTS + FINGER_JOINTS)
        return q[:7], q[7:]

    def gripper_width(self) -> float:
        qf = self.sim.joint_positions(self.body, FINGER_JOINTS)
        return float(qf.sum())

    def hand_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.sim.link_frame(self.body, HAND_LINK)

    def finger_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        return self.sim.link_frame(self.body, link)

    def get_state(self) -> np.ndarray:
        """Joint positions and velocities (9 + 9), commanded arm joints (7), gripper width target,
        the interpolation endpoints of the current action (3 + 9 + 3 + 9)."""
        q, qd = self.sim.joint_states(self.body, ARM_JOINTS + FINGER_JOINTS)
        return np.concatenate(
            [
                q,
                qd,
                self.q_des,
                [self.width_des],
                self._start_pos,
                self._start_rot.ravel(),
                self._goal_pos,
                self._goal_rot.ravel(),
            ]
        )

    STATE_DIM = 9 + 9 + 7 + 1 + 3 + 9 + 3 + 9

    def set_state(self, state: np.ndarray) -> None:
        q, qd = state[0:9], state[9:18]
        for j, qq, vv in zip(ARM_JOINTS + FINGER_JOINTS, q, qd, strict=True):
            self.sim.reset_joint(self.body, j, qq, vv)
        self.q_des = state[18:25].copy()
        self.width_des = float(state[25])
        self._start_pos = state[26:29].copy()
        self._start_rot = state[29:38].reshape(3, 3).copy()
        self._goal_pos = state[38:41].copy()
        self._goal_rot = state[41:50].reshape(3, 3).copy()
        self._set_axis_angle()
        self.apply_motors()  # resetJointState / restoreState do not restore motor targets

    # ---- control ----------------------------------------------------------------------------------
    def set_target(self, pos: np.ndarray, rot: np.ndarray, width: float) -> None:
        """New absolute target for this control step: ee position (3,), rotation (3, 3), width (m)."""
        self._start_pos, self._start_rot = self.ee_pose()
        self._goal_pos = np.clip(np.asarray(pos, dtype=np.float64), EE_LOW, EE_HIGH)
        self._goal_rot = np.asarray(rot, dtype=np.float64)
        self.width_des = float(np.clip(width, 0.0, GRIPPER_MAX))
        self._set_axis_angle()
        self.apply_fingers()

    def _set_axis_angle(self) -> None:
        # The step's rotation, start -> goal, as a world-frame axis and angle (interpolated per update).
        full = rotation_error(self._goal_rot, self._start_rot)
        self._rot_angle = float(np.linalg.norm(full))
        self._rot_axis = full / self._rot_angle if self._rot_angle > 1e-9 else np.zeros(3)

    def ik_update(self, frac: float) -> None:
        """One differential-IK update toward the target interpolated at ``frac`` in [0, 1] of the step."""
        cfg = self.control
        tgt_pos = self._start_pos + frac * (self._goal_pos - self._start_pos)
        if self._rot_angle > 1e-9:
            tgt_rot = _axis_angle_matrix(self._rot_axis, frac * self._rot_angle) @ self._start_rot
        else:
            tgt_rot = self._goal_rot
        q_all = self.sim.joint_positions(self.body, _ALL_JOINTS)
        q = q_all[:7]
        pos, rot = self.sim.link_pose(self.body, EE_LINK)
        e_pos = tgt_pos - pos
        e_rot = rotation_error(tgt_rot, rot)
        # np.linalg.norm of a vector is sqrt(x.dot(x)); called directly here (the same numbers, less overhead)
        n_pos, n_rot = math.sqrt(e_pos.dot(e_pos)), math.sqrt(e_rot.dot(e_rot))
        if n_pos > cfg.max_step_pos:
            e_pos *= cfg.max_step_pos / n_pos
        if n_rot > cfg.max_step_rot:
            e_rot *= cfg.max_step_rot / n_rot
        jac = self.sim.jacobian_6(self.body, EE_LINK, q_all, 7)  # (6, 7): arm columns only
        # Damped least squares: dq = J^T (J J^T + lambda^2 I)^-1 e.
        jpinv = jac.T @ np.linalg.inv(jac @ jac.T + (cfg.damping**2) * _EYE6)
        dq = jpinv @ np.concatenate([e_pos, e_rot])
        # Null-space pull toward the reset posture keeps the elbow from drifting over an episode.
        dq += (_EYE7 - jpinv @ jac) @ (cfg.null_gain * (RESET_JOINTS - q))
        self.q_des = np.clip(q + dq, self.lower, self.upper)
        self.apply_arm()

    def apply_motors(self) -> None:
        self.apply_arm()
        self.apply_fingers()

    def apply_arm(self) -> None:
        self.sim.position_control(self.body, ARM_JOINTS, self.q_des, ARM_FORCES, self.control.position_gain)

    def apply_fingers(self) -> None:
        cfg = self.control
        half = self.width_des / 2.0
        self.sim.position_control(
            self.body,
            FINGER_JOINTS,
            [half, half],
            [FINGER_FORCE, FINGER_FORCE],
            cfg.finger_gain,
            max_velocity=0.2,
        )
