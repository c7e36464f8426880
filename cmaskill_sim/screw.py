"""The helical coupling between a leg's stud and a table-top sleeve (single start, right-handed).

Design (REFERENCE.md, "two point-to-point constraints whose pivots are moved each step"): once a leg's
stud tip is inside a sleeve (at least ``ENGAGE_DEPTH`` below the rim), its axis within ``ENGAGE_ANGLE``
of the sleeve axis and the tip within ``ENGAGE_OFFSET`` of it, two point-to-point constraints pin two
points of the leg's axis to the sleeve axis. The leg stays a free body that can only spin about the
axis; its height follows the thread: ``h = LEAD * phi / 2pi`` where ``h`` is the height of the leg
centre above the assembled pose and ``phi`` the unwrapped turn angle still to go. Every substep the
measured change of the leg's yaw (relative to the top) updates ``phi`` and the pivots move with it.

- Right-handed: turning clockwise seen from above (negative yaw about the top's +z) screws in.
- Single start: the final yaw is fixed (leg axes aligned with the top's), so at engagement the leg
  settles on the thread level at or just below its height (a drop of less than one lead).
- Turning the wrong way raises the leg up to the thread start, then it spins there without rising.
- No turning, no descent. At ``phi = 0`` the leg is seated: a fixed constraint holds it at the
  assembled pose (the thread jams), so it cannot be over-turned.
- Engagement is tested once per env step, after its physics substeps. A released leg falls through the
  whole catch window within one step (seen with learned policies: dropped 3 mm above the rim, the stud
  went 25 mm down the bore in 0.1 s); a real thread stops it at its start. So a leg whose stud was above
  the catch depth when the step began (``begin_step``) and is aligned in the bore below the window at its
  end is engaged at the thread start, where the coupling lifts it: it still needs the full turns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cmaskill_sim.assets_gen import HOLE_OFFSET, LEG_BODY_LEN, SLEEVE_HEIGHT, STUD_LEN, TOP_HEIGHT
from cmaskill_sim.bullet import BulletSim
from cmaskill_sim.geometry import quat_to_matrix, wrap_angle

# A base pose as PyBullet gives it: position (3,) and quaternion xyzw (4,), tuples or arrays.
Pose = tuple[tuple[float, ...] | np.ndarray, tuple[float, ...] | np.ndarray]
LEAD = 0.0094  # m of descent per turn
# Leg centre above the top's centre when assembled: stud fully in the sleeve, body on the sleeve rim.
ASSEMBLED_Z = TOP_HEIGHT / 2 + LEG_BODY_LEN / 2
HOLES = np.array(
    [
        [HOLE_OFFSET, HOLE_OFFSET],
        [HOLE_OFFSET, -HOLE_OFFSET],
        [-HOLE_OFFSET, HOLE_OFFSET],
        [-HOLE_OFFSET, -HOLE_OFFSET],
    ]
)
STUD_TIP_Z = -(LEG_BODY_LEN / 2 + STUD_LEN)  # in the leg frame
ENGAGE_DEPTH = 0.001  # stud tip this far below the rim
ENGAGE_ANGLE_DEG = 5.0
ENGAGE_OFFSET = 0.003  # stud tip to sleeve axis (bore clearance is 2.5 mm)
H_MAX = SLEEVE_HEIGHT - ENGAGE_DEPTH  # highest thread level (the thread start)
# The thread catches only at its start: the stud tip 1..7 mm below the rim. A stud that went deeper
# without engaging (tilted or off-axis on the way in) is cross-threaded and must be lifted out and
# re-inserted; otherwise a leg pushed straight down would engage near the floor and count as
# assembled with no turning (seen with a learned policy). The expert engages at 20 mm (tip 5 mm down).
ENGAGE_WINDOW = 0.006
PIVOT_DEPTH = 0.04  # second pivot this far down the axis from the first
MAX_FORCE = 200.0  # N per constraint: the thread holds against the arm pushing down
# Thread friction stand-in: each substep an engaged leg keeps only this fraction of its spin about the
# sleeve axis, so a released or knocked leg stops turning at once while the gripper's twist (a contact
# constraint, re-solved every substep) still drives it.
SPIN_KEEP = 0.3
STATE_PER_HOLE = 6
# No leg whose centre is farther than this from the top's centre can pass the engagement test (a stud
# tip within ENGAGE_OFFSET of a hole, the leg centre at most H_MAX above the assembled height; the tip
# is |STUD_TIP_Z| from the centre), plus 1 cm: ``check_engage`` skips such legs without the full test.
_ENGAGE_REACH = (
    math.hypot(math.hypot(HOLE_OFFSET, HOLE_OFFSET) + ENGAGE_OFFSET, ASSEMBLED_Z + H_MAX - STUD_TIP_Z)
    - STUD_TIP_Z
    + 0.01
)


def leg_in_top(
    top_pos: np.ndarray, top_quat: np.ndarray, leg_pos: np.ndarray, leg_quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Leg pose in the top's frame: position (3,) and rotation matrix (3, 3)."""
    r_top = quat_to_matrix(top_quat)
    rel_pos = r_top.T @ (np.asarray(leg_pos) - np.asarray(top_pos))
    return rel_pos, r_top.T @ quat_to_matrix(leg_quat)


UPRIGHT_COS = math.cos(math.radians(30.0))  # legs tilted more than this are not being inserted


def stud_near_sleeve(rel_pos: np.ndarray, rel_rot: np.ndarray) -> tuple[float, float, float] | None:
    """Where a leg's stud tip is against the nearest sleeve, from the leg pose in the top's frame:
    (horizontal distance from the sleeve axis, height above the sleeve rim, tilt from the axis in rad),
    lengths in m; None for a leg tilted more than 30 deg (lying, not being inserted)."""
    if rel_rot[2, 2] < UPRIGHT_COS:
        return None
    tip = rel_pos + rel_rot @ np.array([0.0, 0.0, STUD_TIP_Z])
    offset = min(math.hypot(tip[0] - hx, tip[1] - hy) for hx, hy in HOLES)
    # the leg centre's height over its height with the tip at the rim (= tip height over the rim)
    above = float(rel_pos[2]) - ASSEMBLED_Z - SLEEVE_HEIGHT
    return offset, above, math.acos(min(1.0, float(rel_rot[2, 2])))


def _z_axis(q: tuple[float, ...] | np.ndarray) -> tuple[float, float, float]:
    """Third column of a unit quaternion's rotation matrix (the body's z axis in the world), plain floats."""
    x, y, z, w = (float(v) for v in q)
    return 2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)


def _relative_yaw(top_quat: tuple[float, ...], leg_quat: tuple[float, ...]) -> float:
    """Yaw (rad) of the leg about the top's z axis, from R_rel = R_top^T R_leg (pure floats: per substep)."""
    tx, ty, tz, tw = top_quat
    lx, ly, lz, lw = leg_quat
    # q_rel = conj(q_top) * q_leg
    x = tw * lx - tx * lw - ty * lz + tz * ly
    y = tw * ly + tx * lz - ty * lw - tz * lx
    z = tw * lz - tx * ly + ty * lx - tz * lw
    w = tw * lw + tx * lx + ty * ly + tz * lz
    return math.atan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))


@dataclass
class _Coupling:
    leg: int  # index into the leg body list
    phi: float  # turn angle still to go (rad); h = LEAD * phi / 2pi
    phi0: float  # phi at engagement (for the turns screwed so far)
    yaw_prev: float
    seated: bool
    cids: list[int]


class ScrewCoupling:
    """Engages, drives and releases the helical couplings of all four sleeves."""

    def __init__(self, sim: BulletSim, top: int, legs: list[int], spin_keep: float = SPIN_KEEP) -> None:
        """``spin_keep``: fraction of an engaged leg's spin kept per substep (SPIN_KEEP is tuned for
        1/240 s substeps; a physics profile with longer substeps passes its own)."""
        self.sim, self.top, self.legs = sim, top, legs
        self.spin_keep = float(spin_keep)
        self.couplings: dict[int, _Coupling] = {}
        self._cos_tol = math.cos(math.radians(ENGAGE_ANGLE_DEG))
        # per leg: was its stud above the catch depth when this env step began (see begin_step)
        self._above_at_start: list[bool] = [False] * len(legs)

    # ---- queries ----------------------------------------------------------------------------------
    def rel_pose(self, leg_index: int) -> tuple[np.ndarray, np.ndarray]:
        tp, tq = self.sim.base_pose(self.top)
        lp, lq = self.sim.base_pose(self.legs[leg_index])
        return leg_in_top(tp, tq, lp, lq)

    def upright_rel_poses(self, poses: list[Pose]) -> list[tuple[np.ndarray, np.ndarray]]:
        """``rel_pose`` (the same numbers) of the legs that may be upright (``stud_near_sleeve`` not
        None), from the parts' base poses ``poses`` (top first, then the legs); the top's rotation is
        computed once. Legs whose axis is more than 30 deg off the top's by a margin far above rounding
        (the axes' dot product in plain floats) are left out: they are lying."""
        (tp, tq), legs = poses[0], poses[1:]
        zx, zy, zz = _z_axis(tq)
        r_t = quat_to_matrix(tq).T
        tp = np.asarray(tp)
        out = []
        for lp, lq in legs:
            lzx, lzy, lzz = _z_axis(lq)
            if zx * lzx + zy * lzy + zz * lzz < UPRIGHT_COS - 1e-6:
                continue
            out.append((r_t @ (np.asarray(lp) - tp), r_t @ quat_to_matrix(lq)))
        return out

    def engaged_leg(self, leg_index: int) -> bool:
        return any(c.leg == leg_index for c in self.couplings.values())

    def turns(self) -> float:
        """Turns screwed since engagement, the largest over engaged couplings (0 if none)."""
        return (
            max((c.phi0 - c.phi) / (2 * math.pi) for c in self.couplings.values()) if self.couplings else 0.0
        )

    def thread_height(self, leg_index: int) -> float | None:
        """Height (m) above the assembled pose that the thread allows the leg, None if not engaged."""
        for c in self.couplings.values():
            if c.leg == leg_index:
                return LEAD * c.phi / (2 * math.pi)
        return None

    def height(self, hole: int) -> float:
        c = self.couplings[hole]
        return LEAD * c.phi / (2 * math.pi)

    # ---- engagement -------------------------------------------------------------------------------
    def begin_step(self) -> None:
        """Note which legs start this env step with the stud tip above the catch depth (call before the
        substeps; within one step only, so snapshots need no extra state)."""
        tp, tq = self.sim.base_pose_tuple(self.top)
        zx, zy, zz = _z_axis(tq)
        above = []
        for leg in self.legs:
            lp = self.sim.base_pose_tuple(leg)[0]
            # The leg's height in the top's frame in plain floats; within a margin far above rounding
            # of the threshold, as rel_pose computes it (so the answer is rel_pose's either way).
            h = zx * (lp[0] - tp[0]) + zy * (lp[1] - tp[1]) + zz * (lp[2] - tp[2]) - ASSEMBLED_Z
            if abs(h - H_MAX) < 1e-9:
                h = float(self.rel_pose(self.legs.index(leg))[0][2]) - ASSEMBLED_Z
            above.append(h > H_MAX)
        self._above_at_start = above

    def check_engage(self, poses: list[Pose] | None = None) -> None:
        """Engage any aligned leg whose stud is in a free sleeve (call after the physics substeps).
        ``poses``: the parts' base poses (top first, then the legs) if already read after them."""
        if poses is None:
            poses = [self.sim.base_pose_tuple(b) for b in (self.top, *self.legs)]
        (tx, ty, tz), tq = poses[0]
        zx, zy, zz = _z_axis(tq)  # the top's z axis, for the cheap pre-tests below
        reach2 = _ENGAGE_REACH * _ENGAGE_REACH
        for li in range(len(self.legs)):
            if self.engaged_leg(li):
                continue
            (lx, ly, lz), lq = poses[1 + li]
            dx, dy, dz = lx - tx, ly - ty, lz - tz
            if dx * dx + dy * dy + dz * dz > reach2:
                continue
            # Pre-tests with margins far above rounding (1e-6, 1 mm) so they only skip legs that the
            # full test below would reject too: tilted legs (lying ones) and legs below the thread.
            lzx, lzy, lzz = _z_axis(lq)
            if zx * lzx + zy * lzy + zz * lzz < self._cos_tol - 1e-6:
                continue
            if zx * dx + zy * dy + zz * dz < ASSEMBLED_Z - 0.003 - 0.001:
                continue
            rel_pos, rel_rot = leg_in_top(*poses[0], *poses[1 + li])
            if rel_rot[2, 2] < self._cos_tol:
                continue
            tip = rel_pos + rel_rot @ np.array([0.0, 0.0, STUD_TIP_Z])
            h0 = rel_pos[2] - ASSEMBLED_Z
            if h0 < H_MAX - ENGAGE_WINDOW and self._above_at_start[li]:
                h0 = H_MAX  # fell through the window within this step: caught at the thread start
            if not (H_MAX - ENGAGE_WINDOW <= h0 <= H_MAX):
                continue
            for hole, (hx, hy) in enumerate(HOLES):
                if hole in self.couplings:
                    continue
                if math.hypot(tip[0] - hx, tip[1] - hy) > ENGAGE_OFFSET:
                    continue
                yaw = math.atan2(rel_rot[1, 0], rel_rot[0, 0])
                # Thread levels at this yaw: phi = yaw + 2 pi k; take the highest one not above h0.
                k = math.floor(max(h0, 0.0) / LEAD - yaw / (2 * math.pi))
                phi = yaw + 2 * math.pi * k
                if phi < 0.0:
                    phi += 2 * math.pi
                phi = min(phi, 2 * math.pi * H_MAX / LEAD)
                self._attach(hole, _Coupling(li, phi, phi, yaw, False, []))
                break
        self._above_at_start = [False] * len(self.legs)  # used by this step's check only

    def _attach(self, hole: int, c: _Coupling) -> None:
        hx, hy = HOLES[hole]
        if c.seated:
            c.cids = [
                self.sim.create_fixed_constraint(
                    self.top, self.legs[c.leg], (hx, hy, ASSEMBLED_Z), (0.0, 0.0, 0.0, 1.0), MAX_FORCE
                )
            ]
        else:
            h = LEAD * c.phi / (2 * math.pi)
            c.cids = [
                self.sim.create_point_constraint(
                    self.top, self.legs[c.leg], (hx, hy, ASSEMBLED_Z), (0, 0, -h), MAX_FORCE
                ),
                self.sim.create_point_constraint(
                    self.top,
                    self.legs[c.leg],
                    (hx, hy, ASSEMBLED_Z - PIVOT_DEPTH),
                    (0, 0, -PIVOT_DEPTH - h),
                    MAX_FORCE,
                ),
            ]
        # The coupling alone places an engaged leg in its sleeve (the stud cannot touch the bore, the
        # body rests on the rim only when seated): dropping leg-top contacts saves most of the
        # physics cost of the screw phase.
        self.sim.set_collision(self.top, self.legs[c.leg], False)
        self.couplings[hole] = c

    def _detach_all(self) -> None:
        for c in self.couplings.values():
            for cid in c.cids:
                self.sim.remove_constraint(cid)
            self.sim.set_collision(self.top, self.legs[c.leg], True)
        self.couplings = {}

    # ---- per substep ------------------------------------------------------------------------------
    def substep(self) -> None:
        """Advance each engaged coupling by the leg's measured turn (call after each stepSimulation)."""
        if not self.couplings:
            return
        _, tq = self.sim.base_pose_tuple(self.top)
        for hole, c in self.couplings.items():
            if c.seated:
                continue
            _, lq = self.sim.base_pose_tuple(self.legs[c.leg])
            yaw = _relative_yaw(tq, lq)
            # Screwing in = negative yaw (right-handed thread, axis up), so phi follows yaw.
            c.phi = min(c.phi + wrap_angle(yaw - c.yaw_prev), 2 * math.pi * H_MAX / LEAD)
            c.yaw_prev = yaw
            if c.phi <= 0.0:
                c.phi = 0.0
                for cid in c.cids:
                    self.sim.remove_constraint(cid)
                c.seated = True
                self._attach(hole, c)
                continue
            h = LEAD * c.phi / (2 * math.pi)
            self._brake_spin(c.leg, tq)
            self.sim.move_child_pivot(c.cids[0], (0.0, 0.0, -h), MAX_FORCE)
            self.sim.move_child_pivot(c.cids[1], (0.0, 0.0, -PIVOT_DEPTH - h), MAX_FORCE)

    def _brake_spin(self, leg_index: int, top_quat: tuple[float, ...]) -> None:
        leg = self.legs[leg_index]
        lin, ang = self.sim.base_velocity_tuple(leg)
        x, y, z, w = top_quat
        axis = (2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y))  # top's z axis
        spin = (1.0 - self.spin_keep) * (ang[0] * axis[0] + ang[1] * axis[1] + ang[2] * axis[2])
        self.sim.set_base_velocity(leg, lin, [ang[i] - spin * axis[i] for i in range(3)])

    # ---- state ------------------------------------------------------------------------------------
    def reset(self) -> None:
        self._detach_all()

    STATE_DIM = 4 * STATE_PER_HOLE

    def get_state(self) -> np.ndarray:
        """Per hole: engaged, seated, leg index, phi, phi0, previous yaw."""
        out = np.zeros(self.STATE_DIM)
        for hole, c in self.couplings.items():
            out[hole * STATE_PER_HOLE : (hole + 1) * STATE_PER_HOLE] = [
                1.0,
                float(c.seated),
                c.leg,
                c.phi,
                c.phi0,
                c.yaw_prev,
            ]
        return out

    def set_state(self, state: np.ndarray) -> None:
        """Re-create the constraints (restoring body poses does not restore user constraints)."""
        self._detach_all()
        for hole in range(4):
            e, seated, leg, phi, phi0, yaw = state[hole * STATE_PER_HOLE : (hole + 1) * STATE_PER_HOLE]
            if e > 0.5:
                self._attach(
                    hole,
                    _Coupling(int(round(leg)), float(phi), float(phi0), float(yaw), bool(seated > 0.5), []),
                )
