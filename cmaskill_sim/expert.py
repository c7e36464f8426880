"""Scripted expert for one_leg: a phase state machine over privileged state that labels every step.

The script follows FurnitureBench's own leg expert (REFERENCE.md) in six primitives:

1. ``reach_base``: above the table top's near rim, then down so the jaws straddle the rim wall.
2. ``grip_move_base``: close on the rim, slide the top into the fixture's front / +y corner (measured
   grasp offset, a few mm of overshoot into the walls), release, lift.
3. ``reach_leg``: above the lying leg with the hand tilted back ~36 deg about the finger axis, then in
   along the approach axis to its square body.
4. ``grip_move_leg``: close, lift, rotate 90 deg about the finger axis so the leg hangs vertical, stud
   down (the tilt leaves the hand pointing forward-down, well inside the Panda's wrist range), carry it
   over the chosen sleeve.
5. ``insert``: closed-loop alignment of the stud tip over the sleeve axis from the measured leg pose,
   lower until the stud is inside the sleeve (where the coupling engages), release, back out.
6. ``screw``: cycles of: hand down above the leg with the jaws square to its faces, close, yaw the hand
   ~95 deg clockwise (seen from above) while following the thread down, open, turn back. Repeats until
   the leg is seated.

Inputs are only ``obs[parts_poses]``, ``obs[proprio]`` (and the part geometry the task defines); the
actions are absolute end-effector targets (position 3 | rot6d 6 | gripper width 1, metres). Each
episode varies approach offsets, heights, speeds and the twist angle from the expert's own seeded RNG;
``noise`` adds Gaussian noise (std in m) to the commanded positions of free-space moves.
``recovery`` (probability per episode) makes the episode's first insertion a deliberate miss: the stud
comes down 4-8 mm off the sleeve axis until it stands on the sleeve's wall, then the expert lifts it
about a centimetre, re-aligns over the axis and inserts (all labelled ``insert``), so the demos show a recovery from a missed
insertion (learned policies miss by 3-10 mm and, trained on clean demos only, never retry).
``take_over(obs)`` finishes an episode a learned policy began, from its insertion (a missed one first
lifted off the sleeve wall): the expert relabelling of ``collect --takeover``.

The script is a Python generator: each ``yield`` is one action, and ``self.obs`` always holds the
latest observation when it resumes, so every phase re-measures the world: grasps are re-aimed just
before going down, a top that misses the corner is pushed again, a leg that drops out of the hand is
grasped again (``episode_stats`` counts these attempts and the screw cycles).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Generator, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.assets_gen import LEG_BODY_LEN, TOP_HEIGHT, TOP_RIM, TOP_SIZE
from cmaskill_sim.geometry import (
    matrix_to_rot6d,
    quat_from_axis_angle,
    quat_to_matrix,
    rot6d_to_matrix,
    rotation_error,
    wrap_angle,
)
from cmaskill_sim.paths import urdf_path
from cmaskill_sim.robot import EE_HIGH, EE_LOW
from cmaskill_sim.screw import ASSEMBLED_Z, H_MAX, HOLES, LEAD, STUD_TIP_Z
from cmaskill_sim.task import CORNER_XY

GRIPPER_OPEN = 0.065  # m, the task's maximum opening
GRIPPER_CLOSED = 0.0  # target width 0 = squeeze with the full finger force
# Hand yaws (rad, hand pointing down) at the start of a screw twist. Measured: the reset yaw is
# ~53 deg and about -110..240 deg are reachable before joint 7 hits its limit; a start in this window
# leaves room for the ~95 deg clockwise twist.
SCREW_YAW_MIN = math.radians(-5.0)
SCREW_YAW_MAX = math.radians(170.0)
SCREW_YAW_START = math.radians(100.0)
TOP_INDEX = names.PART_NAMES.index("table_top")
LEG_INDEX = names.PART_NAMES.index("leg_0")  # the leg to assemble
# The sleeve to use, in the top's frame: near the robot, on the +y side (closest to the leg's start).
HOLE_LOCAL = np.array([-HOLES[0][0], HOLES[0][1]])
RIM_LOCAL_X = -(TOP_SIZE - TOP_RIM) / 2  # centre line of the rim wall nearest the robot
# leg-centre height over the top's centre from which an insertion resumes after a lift: stud tip ~9 mm
# above the rim
RESUME_H = ASSEMBLED_Z + H_MAX + 0.008
# the leg-centre height an insertion starts from: the stud tip ~2 cm above the thread start
INSERT_START_H = ASSEMBLED_Z + H_MAX + 0.02

Action = np.ndarray
Script = Generator[Action, None, None]


def _inertial_offset(urdf: str) -> np.ndarray:
    """The base link's centre-of-mass offset (3,) in its frame, read from the part's URDF."""
    root = ET.parse(urdf_path(urdf)).getroot()
    origin = root.find("link/inertial/origin")
    xyz = origin.get("xyz", "0 0 0") if origin is not None else "0 0 0"
    return np.array([float(v) for v in xyz.split()])


# PyBullet's getBasePositionAndOrientation gives a base's centre-of-mass pose, not its URDF link
# frame, and the parts' COMs sit below their frames (table top 4 mm, leg 6 mm toward the stud). The
# env reports link frames, but the expert does not rely on it: ``reset`` detects COM poses (see
# _detect_com) and then converts back to link frames, where the part geometry is defined.
_COM_OFFSETS = {
    TOP_INDEX: _inertial_offset("table_top.urdf"),
    LEG_INDEX: _inertial_offset("leg_0.urdf"),
}


@dataclass(frozen=True)
class ExpertConfig:
    """Nominal parameters of the script (lengths in m, angles in rad, speeds per 0.1 s step)."""

    speed: float = 0.03  # max commanded translation per step (free space)
    slow_speed: float = 0.012  # max translation per step near parts
    ang_speed: float = 0.22  # max commanded rotation per step
    hover: float = 0.06  # height of pre-grasp poses above the grasp
    leg_tilt: float = math.radians(36.0)  # hand tilt about the finger axis when grasping the leg
    lift: float = 0.09  # lift of the leg before turning it vertical
    twist: float = math.radians(95.0)  # hand yaw per screw cycle
    twist_steps: int = 5
    return_speed: float = 0.45  # rad per step when turning back with open jaws
    max_screw_cycles: int = 16
    corner_overshoot: float = 0.003  # push this far into the fixture walls
    pos_tol: float = 0.004
    rot_tol: float = math.radians(4.0)

    def __post_init__(self) -> None:
        for name in (
            "speed",
            "slow_speed",
            "ang_speed",
            "hover",
            "lift",
            "twist",
            "return_speed",
            "pos_tol",
            "rot_tol",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ExpertConfig.{name} must be a positive number, got {value!r}")
        for name in ("twist_steps", "max_screw_cycles"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"ExpertConfig.{name} must be a positive int, got {value!r}")
        if not 0.0 <= self.leg_tilt < math.pi / 2:
            raise ValueError(f"ExpertConfig.leg_tilt must lie in [0, pi/2), got {self.leg_tilt!r}")

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def _rot_z(angle: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle([0.0, 0.0, 1.0], angle))


def hand_down(yaw: float) -> np.ndarray:
    """Rotation of the hand pointing straight down with its x axis at ``yaw`` (finger travel = y axis)."""
    return _rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])


def _axis_rot(axis: np.ndarray, angle: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle(axis, angle))


def _yaw_of(r: np.ndarray) -> float:
    return math.atan2(r[1, 0], r[0, 0])


class ScriptedExpert:
    """The scripted one_leg expert (see the module docstring).

    ``reset(obs)`` plans a new episode from the first observation; ``act(obs)`` returns the next
    action (float32 (10,)) and sets ``primitive`` (a name from ``names.PRIMITIVES``).
    """

    def __init__(
        self,
        seed: int = 0,
        noise: float = 0.0,
        config: ExpertConfig | None = None,
        recovery: float = 0.0,
    ) -> None:
        if not (isinstance(noise, (int, float)) and 0.0 <= noise <= 0.01):
            raise ValueError(f"noise must be a float in [0, 0.01] m, got {noise!r}")
        if not (isinstance(recovery, (int, float)) and 0.0 <= recovery <= 1.0):
            raise ValueError(f"recovery must be a probability in [0, 1], got {recovery!r}")
        self.seed = int(seed)
        self.recovery = float(recovery)
        self.noise = float(noise)
        self.base_config = config or ExpertConfig()
        self.rng = np.random.default_rng(self.seed)
        self.primitive: str | None = None
        self.deliberate = False  # True on the steps of a deliberate miss (``recovery``): not to imitate
        self.obs: Mapping[str, np.ndarray] = {}
        self._script: Script | None = None
        self._last: Action | None = None
        self._com_poses = False
        self.stats: dict[str, int] = {}

    # ---- public API -------------------------------------------------------------------------------
    def reset(self, obs: Mapping[str, np.ndarray]) -> None:
        """Start a new episode from its first observation (re-seeds the per-episode variation)."""
        self.rng = np.random.default_rng(self.seed)
        self.obs = obs
        self._com_poses = self._detect_com()
        self.primitive = names.PRIMITIVES[0]
        self.deliberate = False
        self.stats = {
            "screw_cycles": 0,
            "base_attempts": 0,
            "leg_attempts": 0,
            "insert_attempts": 0,
            "insert_misses": 0,
        }
        self.cfg = self._vary(self.base_config)
        self.hold_yaw = self.rng.uniform(-math.radians(8), math.radians(8))
        # the deliberate miss has a stream of its own too (drawn even when off, so it never shifts)
        miss_rng = np.random.default_rng([self.seed, 2])
        miss_on, angle, radius = (
            miss_rng.uniform(),
            miss_rng.uniform(0.0, 2 * math.pi),
            miss_rng.uniform(0.004, 0.008),
        )
        self.miss_offset = None
        if miss_on < self.recovery:
            self.miss_offset = radius * np.array([math.cos(angle), math.sin(angle)])
        pos, rot = self._ee()
        self.cmd_pos, self.cmd_rot, self.cmd_width = pos.copy(), rot.copy(), GRIPPER_OPEN
        self._script = self._run()
        self._last = None

    def act(self, obs: Mapping[str, np.ndarray]) -> Action:
        """The next action for ``obs``: float32 (10,) = ee position, rot6d, gripper width."""
        if self._script is None:
            self.reset(obs)
        self.obs = obs
        try:
            action = next(self._script)
        except StopIteration:
            action = self._action()  # script finished: hold the last target
        self._last = action
        return action

    def take_over(self, obs: Mapping[str, np.ndarray]) -> None:
        """Finish an episode another controller (a learned policy) began, from the insert phase in the
        state ``obs`` shows: the leg in the hand near its sleeve. A stud below ~9 mm above the rim (a
        missed insertion standing on the sleeve wall, or one about to be) is first lifted straight up to
        there, as after the deliberate miss; one higher up is re-aligned from where it is (no lift back
        to the usual start height); then the usual aligned insertion and the screwing.
        Used for expert relabelling of the states a policy reaches (``collect --takeover``)."""
        self.reset(obs)  # re-plans the episode's variation; the commanded pose starts at the measured one
        self.miss_offset = None
        self.cmd_width = GRIPPER_CLOSED
        self._script = self._run_from_insert()

    def episode_stats(self) -> dict[str, int]:
        """Counts for the episode record: screw cycles done, corner and insertion attempts."""
        return dict(self.stats)

    # ---- measurements -----------------------------------------------------------------------------
    def _ee(self) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(self.obs[names.PROPRIO], dtype=np.float64)
        return p[names.PROPRIO_SLICES["ee_pos"]].copy(), rot6d_to_matrix(p[names.PROPRIO_SLICES["ee_rot6d"]])

    def _width(self) -> float:
        return float(self.obs[names.PROPRIO][names.PROPRIO_SLICES["gripper_width"]][0])

    def _part(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Link-frame pose of part ``index``: position (3,), rotation (3, 3)."""
        pp = np.asarray(self.obs[names.PARTS_POSES], dtype=np.float64).reshape(-1, 7)[index]
        pos, rot = pp[:3].copy(), quat_to_matrix(pp[3:])
        if self._com_poses and index in _COM_OFFSETS:
            pos = pos - rot @ _COM_OFFSETS[index]
        return pos, rot

    def _detect_com(self) -> bool:
        """True when parts_poses are centre-of-mass poses: the top lies flat at reset, so its link
        frame is at TOP_HEIGHT / 2 and its reported height tells the convention."""
        pp = np.asarray(self.obs[names.PARTS_POSES], dtype=np.float64).reshape(-1, 7)[TOP_INDEX]
        z_com = TOP_HEIGHT / 2 + float((quat_to_matrix(pp[3:]) @ _COM_OFFSETS[TOP_INDEX])[2])
        return abs(pp[2] - z_com) < abs(pp[2] - TOP_HEIGHT / 2)

    def _hole_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Sleeve axis point at the top's centre height (3,) and the top's rotation."""
        tp, tr = self._part(TOP_INDEX)
        return tp + tr @ np.array([HOLE_LOCAL[0], HOLE_LOCAL[1], 0.0]), tr

    # ---- action helpers ---------------------------------------------------------------------------
    def _vary(self, c: ExpertConfig) -> ExpertConfig:
        """Per-episode variation of speeds, heights and angles (uniform, from the episode's RNG)."""
        u = self.rng.uniform
        return ExpertConfig(
            speed=c.speed * u(0.8, 1.15),
            slow_speed=c.slow_speed * u(0.8, 1.15),
            ang_speed=c.ang_speed * u(0.85, 1.1),
            hover=c.hover + u(-0.01, 0.015),
            leg_tilt=c.leg_tilt + u(-math.radians(4), math.radians(4)),
            lift=c.lift + u(-0.015, 0.015),
            twist=c.twist + u(-math.radians(4), math.radians(4)),
            twist_steps=c.twist_steps,
            return_speed=c.return_speed * u(0.85, 1.1),
            max_screw_cycles=c.max_screw_cycles,
            corner_overshoot=c.corner_overshoot + u(0.0, 0.002),
            pos_tol=c.pos_tol,
            rot_tol=c.rot_tol,
        )

    def _action(self, noisy: bool = False) -> Action:
        """The commanded pose as an action; ``noisy`` adds the position noise (free-space moves only:
        near parts the script is precise, so noise varies the demos without breaking grasps)."""
        # stay inside the env's end-effector box so closed-loop increments never wind up outside it
        self.cmd_pos = np.clip(self.cmd_pos, EE_LOW, EE_HIGH)
        pos = self.cmd_pos
        if noisy and self.noise > 0.0:
            pos = pos + self.rng.normal(0.0, self.noise, size=3)
        return np.concatenate([pos, matrix_to_rot6d(self.cmd_rot), [self.cmd_width]]).astype(np.float32)

    def _goto(
        self,
        pos: np.ndarray,
        rot: np.ndarray | None = None,
        speed: float | None = None,
        settle: int = 6,
        tol: float | None = None,
        ang_speed: float | None = None,
        noisy: bool = False,
    ) -> Script:
        """Move the commanded pose to (pos, rot) at bounded speed, then wait (at most ``settle`` steps)
        until the measured pose is within tolerance. ``noisy``: a free-space move (gets action noise)."""
        cfg = self.cfg
        speed = cfg.speed if speed is None else speed
        tol = cfg.pos_tol if tol is None else tol
        ang_speed = cfg.ang_speed if ang_speed is None else ang_speed
        goal_rot = self.cmd_rot if rot is None else rot
        goal_pos = np.asarray(pos, dtype=np.float64)
        while True:
            d = goal_pos - self.cmd_pos
            e = rotation_error(goal_rot, self.cmd_rot)
            dist, ang = float(np.linalg.norm(d)), float(np.linalg.norm(e))
            # one shared fraction so position and rotation arrive together (straight, smooth paths)
            frac = min(1.0, speed / max(dist, 1e-9), ang_speed / max(ang, 1e-9))
            if dist < 1e-6 and ang < 1e-6:
                break
            self.cmd_pos = self.cmd_pos + frac * d
            self.cmd_rot = _axis_rot(e, frac * ang) @ self.cmd_rot if ang > 1e-9 else goal_rot
            if frac >= 1.0:
                self.cmd_pos, self.cmd_rot = goal_pos.copy(), goal_rot.copy()
            yield self._action(noisy)
            if frac >= 1.0:
                break
        for _ in range(settle):
            p, r = self._ee()
            if (
                np.linalg.norm(p - goal_pos) <= tol
                and np.linalg.norm(rotation_error(goal_rot, r)) <= cfg.rot_tol
            ):
                break
            yield self._action()

    def _grip(self, width: float, min_steps: int = 2, max_steps: int = 8) -> Script:
        """Set the gripper target and hold the pose until the fingers stop moving."""
        self.cmd_width = width
        prev = self._width()
        for k in range(max_steps):
            yield self._action()
            w = self._width()
            if k + 1 >= min_steps and abs(w - prev) < 5e-4:
                break
            prev = w

    def _hold(self, steps: int) -> Script:
        for _ in range(steps):
            yield self._action()

    # ---- the script -------------------------------------------------------------------------------
    def _run(self) -> Script:
        yield from self._base()
        yield from self._leg()
        yield from self._insert()
        yield from self._screw()
        yield from self._open_forever()

    def _run_from_insert(self) -> Script:
        self.primitive = "insert"
        cur_h = self._stud_error()[2]
        if cur_h < RESUME_H:
            resume_h = yield from self._lift_to_resume()
        else:  # still above the rim: lower from here, only once aligned (the first cm: regardless)
            resume_h = min(cur_h, INSERT_START_H)
        yield from self._insert(resume_h)
        yield from self._screw()
        yield from self._open_forever()

    def _open_forever(self) -> Script:
        # assembled (the env terminates on success); keep the hand open above the leg
        self.cmd_width = GRIPPER_OPEN
        while True:
            yield self._action()

    def _rim_grasp(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grasp pose on the top's rim wall nearest the robot, at ``local`` (x, y) in the top's frame."""
        tp, tr = self._part(TOP_INDEX)
        # the top is square: use the rim whose outward normal points most toward the robot
        yaw = _yaw_of(tr)
        yaw90 = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
        grasp_xy = tp[:2] + _rot_z(yaw90)[:2, :2] @ local
        rim_top = tp[2] + TOP_HEIGHT / 2
        grasp = np.array([grasp_xy[0], grasp_xy[1], rim_top - 0.011])
        return grasp, hand_down(yaw90 + math.pi / 2)  # finger travel across the rim wall

    def _base(self) -> Script:
        """reach_base + grip_move_base: grip the near rim, slide the top into the fixture corner."""
        cfg = self.cfg
        for attempt in range(3):
            self.stats["base_attempts"] = attempt + 1
            self.primitive = "reach_base"
            local = np.array(
                [RIM_LOCAL_X + self.rng.uniform(-0.0015, 0.0015), 0.010 + self.rng.uniform(-0.004, 0.004)]
            )
            self.cmd_width = GRIPPER_OPEN
            grasp, rot = self._rim_grasp(local)
            yield from self._goto(grasp + [0, 0, cfg.hover], rot, noisy=True)
            # re-aim from a fresh measurement before going down (the top may have been knocked)
            grasp, rot = self._rim_grasp(local)
            yield from self._goto(grasp + [0, 0, cfg.hover], rot, settle=0)
            yield from self._goto(grasp, rot, speed=cfg.slow_speed, settle=8, tol=0.003)

            self.primitive = "grip_move_base"
            yield from self._grip(GRIPPER_CLOSED, min_steps=3)
            # measured top pose in the ee frame, then the ee goal that puts the top in the corner
            ep, er = self._ee()
            tp, tr = self._part(TOP_INDEX)
            d_local = er.T @ (tp - ep)
            m_local = er.T @ tr
            yaw_now = _yaw_of(tr)
            # target top yaw: the multiple of 90 deg nearest to its current yaw
            target_yaw = yaw_now - ((yaw_now + math.pi / 4) % (math.pi / 2) - math.pi / 4)
            r_goal_top = _rot_z(target_yaw) @ _rot_z(-yaw_now) @ tr
            r_goal_ee = r_goal_top @ m_local.T
            top_goal = np.array(
                [CORNER_XY[0] + cfg.corner_overshoot, CORNER_XY[1] + cfg.corner_overshoot, tp[2] + 0.001]
            )
            ee_goal = top_goal - r_goal_ee @ d_local
            # square the top up short of the corner (a turning top sweeps its corners into the
            # walls), then push it straight in
            stand_off = np.array([0.025, 0.025, 0.0])
            yield from self._goto(ee_goal - stand_off, r_goal_ee, speed=cfg.speed * 0.6, settle=0)
            yield from self._goto(ee_goal, r_goal_ee, speed=cfg.slow_speed, settle=4)
            yield from self._grip(GRIPPER_OPEN, min_steps=2, max_steps=5)
            yield from self._goto(self.cmd_pos + [0, 0, cfg.hover * 0.7], settle=0, noisy=True)
            tp, tr = self._part(TOP_INDEX)
            yaw = _yaw_of(tr)
            yaw90 = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
            if (
                abs(tp[0] - CORNER_XY[0]) < 0.006
                and abs(tp[1] - CORNER_XY[1]) < 0.006
                and abs(yaw90) < math.radians(4)
            ):
                return

    def _leg(self) -> Script:
        """reach_leg + grip_move_leg: grasp the lying leg tilted, lift, turn it vertical over the sleeve.
        A leg that drops out of the hand and lies flat again is grasped anew (at most 3 attempts)."""
        for attempt in range(3):
            self.stats["leg_attempts"] = attempt + 1
            yield from self._reach_leg()
            self.primitive = "grip_move_leg"
            yield from self._grip(GRIPPER_CLOSED, min_steps=3)
            yield from self._goto(
                self.cmd_pos + [0, 0, self.cfg.lift], speed=self.cfg.slow_speed * 1.5, settle=0
            )
            if self._leg_held():
                yield from self._carry_leg()
                if self._leg_held():
                    return
            yield from self._grip(GRIPPER_OPEN, min_steps=2, max_steps=5)
            yield from self._goto(self.cmd_pos + [0, 0, 0.05], settle=0, noisy=True)
            lp, lr = self._part(LEG_INDEX)
            if abs(lr[2, 2]) > 0.3 or lp[2] > 0.03:
                return  # not lying flat on the table: no regrasp strategy, let the episode fail

    def _leg_held(self) -> bool:
        """The leg is between the jaws: its centre near the end-effector and off the table."""
        ep, _ = self._ee()
        lp, _ = self._part(LEG_INDEX)
        return float(np.linalg.norm(lp - ep)) < 0.035 and lp[2] > 0.04

    def _reach_leg(self) -> Script:
        cfg = self.cfg
        self.primitive = "reach_leg"
        lp, lr = self._part(LEG_INDEX)
        u = lr[:, 2].copy()  # leg axis, toward the body's end (the stud is at -u)
        u[2] = 0.0
        u /= max(np.linalg.norm(u), 1e-9)
        travel = np.array([-u[1], u[0], 0.0])
        a = cfg.leg_tilt
        approach = np.array([-math.sin(a) * u[0], -math.sin(a) * u[1], -math.cos(a)])
        rot = np.stack([np.cross(travel, approach), travel, approach], axis=1)
        along = self.rng.uniform(0.0, 0.008)  # grasp a little toward the body end, off the stud
        grasp = lp + along * u + np.array([0.0, 0.0, 0.004])
        yield from self._goto(grasp - cfg.hover * approach + [0, 0, 0.02], rot, noisy=True)
        # re-aim at the leg's current position (it may have been knocked) before going in
        lp, _ = self._part(LEG_INDEX)
        grasp = lp + along * u + np.array([0.0, 0.0, 0.004])
        yield from self._goto(grasp - cfg.hover * approach + [0, 0, 0.02], rot, settle=0)
        yield from self._goto(grasp, rot, speed=cfg.slow_speed, settle=8, tol=0.003)

    def _carry_leg(self) -> Script:
        """Turn the lifted leg vertical, stud down, and carry it over the sleeve."""
        # 1) turn about the vertical until the leg's axis points forward (+x): whatever the leg's
        #    initial yaw, the hand then ends pointing forward and down, far from the joint limits
        #    (joint 6 reaches its limit if a leg lying at +-45 deg is turned up sideways or along
        #    one combined rotation)
        _, lr = self._part(LEG_INDEX)
        u_yaw = math.atan2(lr[1, 2], lr[0, 2])
        rot_flat = _rot_z(self.hold_yaw - u_yaw) @ self.cmd_rot
        yield from self._goto(self.cmd_pos, rot_flat, settle=0)
        # 2) tip it up about the finger axis: the rotation that takes the measured leg axis to +z
        ep, er = self._ee()
        lp, lr = self._part(LEG_INDEX)
        rot_hold = _min_rotation(lr[:, 2], np.array([0.0, 0.0, 1.0])) @ self.cmd_rot
        d_local = er.T @ (lp - ep)
        hole, _ = self._hole_world()
        leg_goal = np.array([hole[0], hole[1], hole[2] + ASSEMBLED_Z + H_MAX + 0.03])
        mid = 0.5 * (self.cmd_pos + (leg_goal - rot_hold @ d_local))
        mid[2] = max(mid[2], self.cmd_pos[2])
        # tip up at ~60 % of the usual turn rate: faster, the leg can squeeze out of the jaws
        # (seen with the env's "fast" physics profile)
        yield from self._goto(mid, rot_hold, settle=0, noisy=True, ang_speed=0.6 * self.cfg.ang_speed)
        yield from self._goto(leg_goal - rot_hold @ d_local, rot_hold, settle=6)

    def _insert(self, resume_h: float | None = None) -> Script:
        """insert: align the stud over the sleeve from the measured leg pose, lower, release, back out.
        ``resume_h``: the leg height to start from (lowering only once back over the axis)."""
        cfg = self.cfg
        self.primitive = "insert"
        self.stats["insert_attempts"] += 1
        # leg-centre height above the top's centre: start ~2 cm above the thread start, end with the
        # stud ~5 mm inside the sleeve (the coupling engages once the tip is 1 mm in)
        start_h = INSERT_START_H
        end_h = ASSEMBLED_Z + H_MAX - 0.004
        h = start_h
        if self.miss_offset is not None:
            h = yield from self._insert_miss(start_h, end_h)
        elif resume_h is not None:
            h = resume_h
        for _ in range(40):
            if not self._leg_held():
                break  # the leg slipped out: nothing to insert (the episode will fail)
            err_xy, tilt, cur_h = self._stud_error()
            aligned = np.linalg.norm(err_xy) < 0.0015 and np.linalg.norm(tilt) < math.radians(2.0)
            # lower only while aligned, except for the first centimetre (still well above the rim)
            if aligned or h > start_h - 0.01:
                h = max(end_h, h - 0.004)
            self._tilt_onto_axis(tilt)
            self.cmd_pos = self.cmd_pos + np.array([0.8 * err_xy[0], 0.8 * err_xy[1], h - cur_h])
            yield self._action()
            if h <= end_h and cur_h <= end_h + 0.002:
                break
        yield from self._grip(GRIPPER_OPEN, min_steps=2, max_steps=5)
        back = -self.cmd_rot[:, 2]  # out along the approach axis
        yield from self._goto(
            self.cmd_pos + 0.06 * back + [0, 0, 0.02], speed=cfg.slow_speed * 1.5, settle=0, noisy=True
        )

    def _stud_error(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The stud tip's offset to the sleeve axis (2,), the small-angle rotation (3,) that tips the
        leg's axis onto the sleeve's, and the leg centre's height over the top's centre along its axis."""
        hole, tr = self._hole_world()
        lp, lr = self._part(LEG_INDEX)
        tip = lp + lr @ np.array([0.0, 0.0, STUD_TIP_Z])
        return hole[:2] - tip[:2], np.cross(lr[:, 2], tr[:, 2]), float(tr[:, 2] @ (lp - hole))

    def _tilt_onto_axis(self, tilt: np.ndarray) -> None:
        if np.linalg.norm(tilt) > 1e-6:
            self.cmd_rot = _axis_rot(tilt, 0.8 * float(np.linalg.norm(tilt))) @ self.cmd_rot

    def _insert_miss(self, start_h: float, end_h: float) -> Generator[Action, None, float]:
        """A deliberate miss (``recovery``): come down ``miss_offset`` off the sleeve axis until the
        stud stands on the sleeve's wall, press briefly, lift straight up ~1 cm. Returns the leg height
        the aligned insertion resumes from (low enough that it lowers only once back over the axis)."""
        self.stats["insert_misses"] += 1
        self.stats["insert_attempts"] += 1
        h, prev_h, stalled = start_h, None, 0
        self.deliberate = True
        for _ in range(25):
            if not self._leg_held():
                break
            err_xy, tilt, cur_h = self._stud_error()
            # the leg stops following the commanded descent: the stud is standing on the wall
            stalled = stalled + 1 if prev_h is not None and prev_h - cur_h < 0.0008 else 0
            if stalled >= 2 or cur_h <= end_h:
                break
            prev_h = cur_h
            h = max(end_h, h - 0.004)
            err_xy = err_xy + self.miss_offset
            self._tilt_onto_axis(tilt)
            # lower by at most the step: a stud standing on the wall is not pushed down ever harder
            dz = max(-0.006, min(0.0, h - cur_h))
            self.cmd_pos = self.cmd_pos + np.array([0.8 * err_xy[0], 0.8 * err_xy[1], dz])
            yield self._action()
        # stay down a moment (the touch shows in the tactile and the proprio), then lift straight up
        yield from self._hold(2)
        self.deliberate = False  # from here on the demo shows the recovery
        return (yield from self._lift_to_resume())

    def _lift_to_resume(self) -> Generator[Action, None, float]:
        """Lift the leg straight up until the stud tip is ~9 mm above the rim; returns that height."""
        _, _, cur_h = self._stud_error()
        lift = max(0.0, RESUME_H - cur_h)
        yield from self._goto(self.cmd_pos + np.array([0.0, 0.0, lift]), speed=0.005, settle=2)
        return RESUME_H

    def _screw(self) -> Script:
        """screw: grasp from above, twist clockwise, release, turn back; repeat until seated."""
        cfg = self.cfg
        self.primitive = "screw"
        lp, lr = self._part(LEG_INDEX)
        top = lp[2] + LEG_BODY_LEN / 2
        yaw = self._square_yaw(_yaw_of(lr), SCREW_YAW_START)
        yield from self._goto(np.array([lp[0], lp[1], top + 0.03]), hand_down(yaw), settle=2, noisy=True)
        stalls = 0
        for cycle in range(cfg.max_screw_cycles):
            lp, lr = self._part(LEG_INDEX)
            top = lp[2] + LEG_BODY_LEN / 2
            grasp = np.array([lp[0], lp[1], top - 0.016])
            # turn back counter-clockwise by about one twist, square to the leg's faces (open jaws
            # clear the leg's diagonal), and come down to the grasp height
            prev = yaw
            yaw = self._square_yaw(_yaw_of(lr), prev + cfg.twist if cycle > 0 else prev)
            yield from self._yaw_move(grasp, prev, yaw, cfg.return_speed)
            yield from self._goto(grasp, hand_down(yaw), speed=cfg.slow_speed * 2, settle=3)
            yield from self._grip(GRIPPER_CLOSED, min_steps=2, max_steps=6)
            self.stats["screw_cycles"] = cycle + 1
            leg_yaw = _yaw_of(self._part(LEG_INDEX)[1])
            # twist clockwise (negative yaw) and follow the thread down
            drop = LEAD * cfg.twist / (2 * math.pi) + 0.002
            yield from self._yaw_move(
                grasp - np.array([0.0, 0.0, drop]), yaw, yaw - cfg.twist, cfg.twist / cfg.twist_steps
            )
            yaw -= cfg.twist
            yield from self._hold(1)
            turned = -wrap_angle(_yaw_of(self._part(LEG_INDEX)[1]) - leg_yaw)
            yield from self._grip(GRIPPER_OPEN, min_steps=2, max_steps=5)
            self.cmd_pos = self.cmd_pos + np.array([0.0, 0.0, 0.003])
            # a seated leg no longer turns (the thread jams): two stalled twists end the phase
            stalls = stalls + 1 if turned < math.radians(20.0) else 0
            if stalls >= 2:
                break

    def _yaw_move(self, pos: np.ndarray, yaw_from: float, yaw_to: float, rate: float) -> Script:
        """Hand pointing down: turn its yaw from ``yaw_from`` to ``yaw_to`` (the given way round, at
        ``rate`` rad per step) while moving the target linearly to ``pos``."""
        n = max(1, math.ceil(abs(yaw_to - yaw_from) / rate))
        start = self.cmd_pos.copy()
        for k in range(1, n + 1):
            f = k / n
            self.cmd_rot = hand_down(yaw_from + f * (yaw_to - yaw_from))
            self.cmd_pos = start + f * (np.asarray(pos) - start)
            yield self._action()

    @staticmethod
    def _square_yaw(leg_yaw: float, near: float) -> float:
        """The hand yaw square to the leg's faces (leg_yaw + k * 90 deg) nearest to ``near``, kept in
        the window where a full clockwise twist stays inside the wrist's range."""
        k = round((near - leg_yaw) / (math.pi / 2))
        yaw = leg_yaw + k * math.pi / 2
        while yaw > SCREW_YAW_MAX:
            yaw -= math.pi / 2
        while yaw < SCREW_YAW_MIN:
            yaw += math.pi / 2
        return yaw


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``a`` onto unit vector ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < 1e-9:
        return np.eye(3)  # parallel (antiparallel never happens here: the leg lies flat)
    return _axis_rot(axis, math.atan2(s, c))
