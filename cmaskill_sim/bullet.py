"""The one module that talks to PyBullet: a wrapper around one ``BulletClient`` in DIRECT mode.

Robot, sensors, screw coupling and task use this class and never import pybullet themselves. Each env
owns one ``BulletSim`` (one physics server), so many envs can live in one process.

Physics runs at a small fixed timestep with several ``stepSimulation`` calls per 10 Hz action instead of
``numSubSteps`` (which scales motor force limits and the contact forces PyBullet reports).
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import numpy as np
import pybullet as p
from pybullet_utils import bullet_client

from cmaskill_sim.paths import urdf_path


@contextmanager
def native_stdout_muted() -> Iterator[None]:
    """Send what C code prints on stdout inside the block to /dev/null.

    PyBullet prints ``argv[0]=`` at every connect, straight from C: one line per episode would run
    through a rollout's output and progress bar. Python's own prints before the block, and stderr
    (where PyBullet's warnings and errors go), are untouched.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)
    try:
        yield
    finally:
        try:  # C stdio buffers stdout when it is not a terminal: drain it while it still goes nowhere
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):
            pass
        os.dup2(saved, 1)
        os.close(saved)


class Contact:
    """One contact point, body A being the body queried (world frame, N).

    Wraps PyBullet's tuple; the vectors are built when read (the task checks only sum normal forces,
    and most steps read no vector at all).
    """

    __slots__ = ("_c",)

    def __init__(self, point: tuple) -> None:
        self._c = point

    @property
    def body_b(self) -> int:
        return self._c[2]

    @property
    def link_b(self) -> int:
        return self._c[4]

    @property
    def pos_on_a(self) -> np.ndarray:
        """(3,)"""
        return np.array(self._c[5])

    @property
    def normal_on_b(self) -> np.ndarray:
        """(3,) points from B toward A."""
        return np.array(self._c[7])

    @property
    def normal_force(self) -> float:
        return float(self._c[9])

    @property
    def friction(self) -> np.ndarray:
        """(3,) lateral friction force vector reported for this point."""
        c = self._c
        return c[10] * np.array(c[11]) + c[12] * np.array(c[13])


class BulletSim:
    """A PyBullet physics server plus a registry of bodies by name."""

    def __init__(self, timestep: float, gravity: float = -9.81, solver_iterations: int = 50) -> None:
        with native_stdout_muted():
            self.client = bullet_client.BulletClient(connection_mode=p.DIRECT)
        # Hot paths call pybullet directly with this id: BulletClient's per-call attribute wrapping
        # costs ~7 us a call, about a third of a control step's Python time.
        self.cid: int = self.client._client
        self.timestep = float(timestep)
        self.gravity = float(gravity)
        self.solver_iterations = int(solver_iterations)
        self.bodies: dict[str, int] = {}
        self.configure()

    # ---- engine -----------------------------------------------------------------------------------
    def configure(self) -> None:
        """(Re-)issue the engine parameters (restoreState does not restore them)."""
        c = self.client
        c.setTimeStep(self.timestep)
        c.setGravity(0.0, 0.0, self.gravity)
        # Deterministic pair ordering: bit-identical runs for the same seed and actions. Pyramid
        # friction instead of the implicit cone: ~20% cheaper contacts; the scripted expert's
        # success was unchanged on the seeds checked (12/12 low+med).
        c.setPhysicsEngineParameter(
            deterministicOverlappingPairs=1, enableConeFriction=0, numSolverIterations=self.solver_iterations
        )

    def reset_world(self) -> None:
        """Remove every body, constraint and saved state: the world is as after connecting (the engine
        parameters re-issued). Bodies loaded next get the ids they got the first time."""
        self.client.resetSimulation()
        self.bodies.clear()
        self.configure()

    def save_state(self) -> int:
        """In-memory snapshot of the world (bodies, velocities, contact caches)."""
        return self.client.saveState()

    def restore_state(self, state_id: int) -> None:
        """Back to a ``save_state`` snapshot, then re-issue the engine parameters it does not keep."""
        self.client.restoreState(stateId=state_id)
        self.configure()

    def step(self) -> None:
        p.stepSimulation(physicsClientId=self.cid)

    def close(self) -> None:
        try:
            self.client.disconnect()
        except p.error:  # already disconnected
            pass

    # ---- bodies -----------------------------------------------------------------------------------
    def load(
        self,
        name: str,
        urdf: str,
        pos: np.ndarray,
        quat: np.ndarray = (0.0, 0.0, 0.0, 1.0),
        fixed: bool = False,
        self_collision: bool = False,
        inertia_from_file: bool = True,
    ) -> int:
        """Load ``assets/urdf/<urdf>`` as body ``name``; returns the body id.

        ``inertia_from_file=False`` lets PyBullet compute inertia from the collision shapes (the Panda
        URDF's placeholder 0.1 kg m^2 per link makes the 12 N m wrist overshoot).
        """
        flags = p.URDF_ENABLE_CACHED_GRAPHICS_SHAPES
        if inertia_from_file:
            flags |= p.URDF_USE_INERTIA_FROM_FILE
        if self_collision:
            flags |= p.URDF_USE_SELF_COLLISION
        body = self.client.loadURDF(
            urdf_path(urdf),
            list(map(float, pos)),
            list(map(float, quat)),
            useFixedBase=fixed,
            flags=flags,
        )
        self.bodies[name] = body
        return body

    def body(self, name: str) -> int:
        return self.bodies[name]

    def num_joints(self, body: int) -> int:
        return self.client.getNumJoints(body)

    def joint_info(self, body: int, joint: int) -> dict:
        info = self.client.getJointInfo(body, joint)
        return {
            "name": info[1].decode(),
            "type": info[2],
            "lower": info[8],
            "upper": info[9],
            "max_force": info[10],
            "max_velocity": info[11],
            "link_name": info[12].decode(),
            "movable": info[2] != p.JOINT_FIXED,
        }

    def base_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.cid)
        return np.array(pos), np.array(quat)

    def base_pose_tuple(self, body: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Like ``base_pose`` but plain tuples (for per-substep code)."""
        return p.getBasePositionAndOrientation(body, physicsClientId=self.cid)

    def base_velocity_tuple(self, body: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return p.getBaseVelocity(body, physicsClientId=self.cid)

    def base_velocity(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lin, ang = p.getBaseVelocity(body, physicsClientId=self.cid)
        return np.array(lin), np.array(ang)

    def reset_base(
        self,
        body: int,
        pos: np.ndarray,
        quat: np.ndarray,
        lin: np.ndarray = (0.0, 0.0, 0.0),
        ang: np.ndarray = (0.0, 0.0, 0.0),
    ) -> None:
        self.client.resetBasePositionAndOrientation(body, list(map(float, pos)), list(map(float, quat)))
        self.client.resetBaseVelocity(body, list(map(float, lin)), list(map(float, ang)))

    def set_base_velocity(self, body: int, lin: np.ndarray, ang: np.ndarray) -> None:
        p.resetBaseVelocity(body, list(map(float, lin)), list(map(float, ang)), physicsClientId=self.cid)

    def change_dynamics(self, body: int, link: int, **kwargs: float) -> None:
        self.client.changeDynamics(body, link, **kwargs)

    # ---- joints -----------------------------------------------------------------------------------
    def joint_states(self, body: int, joints: list[int]) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(body, joints, physicsClientId=self.cid)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def joint_positions(self, body: int, joints: list[int]) -> np.ndarray:
        """Positions only (cheaper than ``joint_states``)."""
        return np.array([s[0] for s in p.getJointStates(body, joints, physicsClientId=self.cid)])

    def reset_joint(self, body: int, joint: int, q: float, qd: float = 0.0) -> None:
        self.client.resetJointState(body, joint, float(q), float(qd))

    def position_control(
        self,
        body: int,
        joints: list[int],
        targets: np.ndarray,
        forces: np.ndarray,
        position_gain: float,
        velocity_gain: float = 1.0,
        max_velocity: float | None = None,
    ) -> None:
        n = len(joints)
        if max_velocity is None:
            p.setJointMotorControlArray(
                body,
                joints,
                p.POSITION_CONTROL,
                targetPositions=[float(v) for v in targets],
                forces=[float(v) for v in forces],
                positionGains=[position_gain] * n,
                velocityGains=[velocity_gain] * n,
                physicsClientId=self.cid,
            )
            return
        for j, q, f in zip(joints, targets, forces, strict=True):
            p.setJointMotorControl2(
                body,
                j,
                p.POSITION_CONTROL,
                targetPosition=float(q),
                force=float(f),
                positionGain=position_gain,
                velocityGain=velocity_gain,
                maxVelocity=float(max_velocity),
                physicsClientId=self.cid,
            )

    def link_state(self, body: int, link: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World pose (link frame) and world linear/angular velocity of ``link``."""
        s = p.getLinkState(
            body, link, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=self.cid
        )
        return np.array(s[4]), np.array(s[5]), np.array(s[6]), np.array(s[7])

    def link_frame(self, body: int, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and quaternion xyzw (4,) of ``link``'s frame (no velocities: cheaper)."""
        s = p.getLinkState(body, link, computeForwardKinematics=1, physicsClientId=self.cid)
        return np.array(s[4]), np.array(s[5])

    def link_pose(self, body: int, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation matrix (3, 3) of ``link``'s frame (no velocities: cheaper)."""
        s = p.getLinkState(body, link, computeForwardKinematics=1, physicsClientId=self.cid)
        return np.array(s[4]), np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)

    def jacobian(self, body: int, link: int, q_movable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3, n) linear and (3, n) angular Jacobians of ``link``'s frame origin (n movable joints).

        The link must have its inertial frame at its link frame (true for the grasp-target link):
        PyBullet reads ``localPosition`` relative to the centre of mass.
        """
        q = [float(v) for v in q_movable]
        zeros = [0.0] * len(q)
        jl, ja = p.calculateJacobian(body, link, [0.0, 0.0, 0.0], q, zeros, zeros, physicsClientId=self.cid)
        return np.array(jl), np.array(ja)

    def jacobian_6(self, body: int, link: int, q_movable: np.ndarray, columns: int) -> np.ndarray:
        """(6, columns) stacked linear and angular Jacobian of ``link``'s frame origin, first ``columns``
        movable joints only (one array built straight from PyBullet's rows; see ``jacobian``)."""
        q = [float(v) for v in q_movable]
        zeros = [0.0] * len(q)
        jl, ja = p.calculateJacobian(body, link, [0.0, 0.0, 0.0], q, zeros, zeros, physicsClientId=self.cid)
        return np.array([row[:columns] for row in jl] + [row[:columns] for row in ja])

    # ---- contacts and constraints -----------------------------------------------------------------
    def contacts(self, body_a: int, link_a: int | None = None, body_b: int | None = None) -> list[Contact]:
        kwargs: dict[str, int] = {"bodyA": body_a}
        if link_a is not None:
            kwargs["linkIndexA"] = link_a
        if body_b is not None:
            kwargs["bodyB"] = body_b
        return [Contact(c) for c in p.getContactPoints(**kwargs, physicsClientId=self.cid)]

    def has_contact(self, body_a: int, body_b: int) -> bool:
        return len(p.getContactPoints(bodyA=body_a, bodyB=body_b, physicsClientId=self.cid)) > 0

    def create_gear(
        self, body: int, link_a: int, link_b: int, ratio: float, max_force: float, erp: float
    ) -> int:
        c = self.client
        cid = c.createConstraint(body, link_a, body, link_b, p.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0])
        c.changeConstraint(cid, gearRatio=ratio, maxForce=max_force, erp=erp)
        return cid

    def create_point_constraint(
        self, parent: int, child: int, parent_pivot: np.ndarray, child_pivot: np.ndarray, max_force: float
    ) -> int:
        """Point-to-point: ``parent_pivot`` (parent base frame) coincides with ``child_pivot`` (child frame)."""
        c = self.client
        cid = c.createConstraint(
            parent,
            -1,
            child,
            -1,
            p.JOINT_POINT2POINT,
            [0, 0, 0],
            list(map(float, parent_pivot)),
            list(map(float, child_pivot)),
        )
        c.changeConstraint(cid, maxForce=max_force)
        return cid

    def create_fixed_constraint(
        self,
        parent: int,
        child: int,
        parent_pos: np.ndarray,
        parent_quat: np.ndarray,
        max_force: float,
    ) -> int:
        """Fixed: the child's base frame held at (parent_pos, parent_quat) in the parent's base frame."""
        c = self.client
        cid = c.createConstraint(
            parent,
            -1,
            child,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            list(map(float, parent_pos)),
            [0, 0, 0],
            list(map(float, parent_quat)),
            [0, 0, 0, 1],
        )
        c.changeConstraint(cid, maxForce=max_force)
        return cid

    def move_child_pivot(self, cid: int, child_pivot: np.ndarray, max_force: float) -> None:
        p.changeConstraint(
            cid, jointChildPivot=list(map(float, child_pivot)), maxForce=max_force, physicsClientId=self.cid
        )

    def set_collision(self, body_a: int, body_b: int, enabled: bool) -> None:
        """Enable or disable collisions between two bodies' base links."""
        p.setCollisionFilterPair(body_a, body_b, -1, -1, int(enabled), physicsClientId=self.cid)

    def remove_constraint(self, cid: int) -> None:
        self.client.removeConstraint(cid)

    # ---- rendering --------------------------------------------------------------------------------
    def link_colors(self, body: int) -> dict[int, tuple[float, float, float, float]]:
        """RGBA of each link's (first) visual shape, by link index (-1 = base)."""
        out: dict[int, tuple[float, float, float, float]] = {}
        for v in p.getVisualShapeData(body, physicsClientId=self.cid):
            out.setdefault(v[1], tuple(v[7]))
        return out

    def set_link_color(self, body: int, link: int, rgba: tuple[float, float, float, float]) -> None:
        """Colour of all of a link's visual shapes (alpha 0: TinyRenderer skips them)."""
        p.changeVisualShape(body, link, rgbaColor=rgba, physicsClientId=self.cid)

    def link_aabbs(self, body: int, links: list[int]) -> np.ndarray:
        """(n, 2, 3) world AABB (min, max corners) of each link's collision shape."""
        return np.array([p.getAABB(body, link, physicsClientId=self.cid) for link in links])

    def view_matrix(self, eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> list[float]:
        return self.client.computeViewMatrix(
            list(map(float, eye)), list(map(float, target)), list(map(float, up))
        )

    def projection_matrix(self, fov_deg: float, aspect: float, near: float, far: float) -> list[float]:
        return self.client.computeProjectionMatrixFOV(fov_deg, aspect, near, far)

    def render(
        self,
        width: int,
        height: int,
        view: list[float],
        proj: list[float],
        background: np.ndarray | None = None,
    ) -> np.ndarray:
        """(height, width, 3) uint8 RGB through TinyRenderer (CPU, no display), no shadows.

        ``background`` (3,) uint8 fills the pixels where no body was drawn (read from the segmentation
        mask): the workspace table has no visual shape and is painted this way, because TinyRenderer's
        cost grows with covered pixels and the table would cover most of every image.
        """
        flags = p.ER_NO_SEGMENTATION_MASK if background is None else 0
        _, _, rgba, _, seg = p.getCameraImage(
            width,
            height,
            view,
            proj,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=flags,
            physicsClientId=self.cid,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        if not (rgba.flags.writeable and rgba.flags.c_contiguous and rgba.base is None):
            rgba = rgba.copy()  # a buffer we may paint into
        if background is not None:
            # Paint whole RGBA pixels as one uint32 each (the same bytes as writing r, g, b, 255): ~10x
            # faster than a masked (H, W, 3) assignment; the result is identical.
            fill = np.frombuffer(bytes([*(int(c) for c in background[:3]), 255]), dtype=np.uint32)[0]
            rgba.view(np.uint32).reshape(height, width)[np.asarray(seg).reshape(height, width) < 0] = fill
        return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)  # drops alpha; ~10x faster than a strided copy
