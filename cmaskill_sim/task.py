"""The one_leg task: initial part poses (with randomness), success test and stages from world state.

Frames: robot base frame = world frame, x forward, z up, the workspace table surface at z = 0.
"""

from __future__ import annotations

import math

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.assets_gen import (
    FIXTURE_FRONT,
    FIXTURE_SIDE,
    FIXTURE_THICK,
    LEG_BODY,
    LEG_BODY_LEN,
    STUD_LEN,
    TOP_HEIGHT,
    TOP_SIZE,
)
from cmaskill_sim.errors import UserError
from cmaskill_sim.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix
from cmaskill_sim.screw import ASSEMBLED_Z, HOLES, leg_in_top

# Per-part uniform noise: (position half-range m, yaw half-range rad) (FurnitureBench low / med).
RANDOMNESS: dict[str, tuple[float, float]] = {
    "low": (0.015, math.radians(15.0)),
    "med": (0.05, math.radians(45.0)),
}
DROP_CLEARANCE = 0.0005  # parts start this far above their resting height (no initial overlap)
TOP_XY = (0.5415, 0.0)
LEG_XY: dict[str, tuple[float, float]] = {
    "leg_0": (0.3715, 0.20),  # the leg to assemble
    "leg_1": (0.3715, -0.20),
    "leg_2": (0.3715, -0.12),
    "leg_3": (0.3715, 0.12),
}
LEG_NAMES = names.PART_NAMES[1:]
# A leg lying flat, its axis along +x (stud toward the robot, -x): rotate the leg's +z onto +x.
LEG_LYING = quat_from_axis_angle([0.0, 1.0, 0.0], math.pi / 2)
# Top pushed into the fixture's front / +y corner: centre one half-size away from both walls.
CORNER_XY = (
    FIXTURE_FRONT[0] - FIXTURE_THICK / 2 - TOP_SIZE / 2,
    FIXTURE_SIDE[1] - FIXTURE_THICK / 2 - TOP_SIZE / 2,
)
CORNER_TOL = 0.012  # m per axis
CORNER_YAW_TOL = math.radians(10.0)
SUCCESS_POS_TOL = 0.005  # m per axis (FurnitureBench)
SUCCESS_COS = 0.94  # per rotation column (FurnitureBench)
GRASP_FORCE = 0.5  # N on each pad
LIFT_Z = 0.03  # leg centre above the table (lying: 0.015)

Pose = tuple[np.ndarray, np.ndarray]


def check_randomness(level: str) -> None:
    if level not in RANDOMNESS:
        raise UserError(f"unknown randomness level {level!r}: use one of {', '.join(RANDOMNESS)}")


def _footprint(xy: np.ndarray, yaw: float, half: tuple[float, float]) -> np.ndarray:
    """Corners (4, 2) of a rectangle with half sizes ``half`` (along its own x, y) at (xy, yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    r = np.array([[c, -s], [s, c]])
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.array(half)
    return corners @ r.T + xy


def _overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two convex quads (4, 2), grown by ``margin``."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            n = np.array([-edge[1], edge[0]]) / max(np.linalg.norm(edge), 1e-12)
            pa, pb = a @ n, b @ n
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


# Footprints (4, 2) of the fixture's three walls (front, +y side, -y side), for the spawn test.
_FIXTURE_PRINTS = (
    _footprint(np.array(FIXTURE_FRONT[:2]), 0.0, (FIXTURE_THICK / 2, FIXTURE_FRONT[2] / 2)),
    _footprint(np.array([FIXTURE_SIDE[0], FIXTURE_SIDE[1]]), 0.0, (FIXTURE_SIDE[2] / 2, FIXTURE_THICK / 2)),
    _footprint(np.array([FIXTURE_SIDE[0], -FIXTURE_SIDE[1]]), 0.0, (FIXTURE_SIDE[2] / 2, FIXTURE_THICK / 2)),
)


def sample_initial_poses(rng: np.random.Generator, level: str) -> dict[str, Pose]:
    """Part poses (position (3,), quaternion xyzw (4,)) at reset, by part name.

    Each part's x, y and yaw get independent uniform noise of the level's half-ranges; samples with
    overlapping footprints (1 cm margin), or a footprint within 5 mm of a fixture wall, are redrawn
    (a few redraws at ``med``).
    """
    check_randomness(level)
    dpos, dyaw = RANDOMNESS[level]
    leg_half = ((LEG_BODY_LEN + STUD_LEN) / 2, LEG_BODY / 2)
    top_half = (TOP_SIZE / 2, TOP_SIZE / 2)
    for _ in range(100):
        poses: dict[str, Pose] = {}
        prints = []
        for name in names.PART_NAMES:
            base = TOP_XY if name == "table_top" else LEG_XY[name]
            xy = np.array(base) + rng.uniform(-dpos, dpos, size=2)
            yaw = float(rng.uniform(-dyaw, dyaw))
            qyaw = quat_from_axis_angle([0.0, 0.0, 1.0], yaw)
            if name == "table_top":
                pos = np.array([xy[0], xy[1], TOP_HEIGHT / 2 + DROP_CLEARANCE])
                quat = qyaw
                prints.append(_footprint(xy, yaw, top_half))
            else:
                pos = np.array([xy[0], xy[1], LEG_BODY / 2 + DROP_CLEARANCE])
                quat = quat_multiply(qyaw, LEG_LYING)
                # The leg's centre is its body's centre; its footprint centre is shifted toward the stud.
                shift = -(STUD_LEN / 2) * np.array([math.cos(yaw), math.sin(yaw)])
                prints.append(_footprint(xy + shift, yaw, leg_half))
            poses[name] = (pos, quat)
        # (expert engineer) parts must not start inside the fixture walls either: at "med" about a
        # quarter of the tops did, and the solver then kicked them out of the wall at the first step
        if not any(
            _overlap(prints[i], prints[j], 0.01)
            for i in range(len(prints))
            for j in range(i + 1, len(prints))
        ) and not any(_overlap(fp, wall, 0.005) for fp in prints for wall in _FIXTURE_PRINTS):
            return poses
    raise RuntimeError("could not place the parts without overlap")  # pragma: no cover


def assembled_pose(top_pos: np.ndarray, top_quat: np.ndarray, hole: int) -> Pose:
    """World pose of a leg assembled into ``hole`` (0..3) of a top at (top_pos, top_quat)."""
    r = quat_to_matrix(top_quat)
    local = np.array([HOLES[hole][0], HOLES[hole][1], ASSEMBLED_Z])
    return np.asarray(top_pos) + r @ local, np.asarray(top_quat, dtype=np.float64)


def is_assembled(
    top_pos: np.ndarray, top_quat: np.ndarray, leg_pos: np.ndarray, leg_quat: np.ndarray
) -> bool:
    """FurnitureBench's test: leg-top relative pose within 5 mm per axis of an assembled pose at any
    of the 4 holes, and every rotation column within cosine 0.94 of the assembled one (identity)."""
    if np.linalg.norm(np.asarray(leg_pos) - np.asarray(top_pos)) > 0.15:  # cheap early out
        return False
    rel_pos, rel_rot = leg_in_top(top_pos, top_quat, leg_pos, leg_quat)
    if np.any(np.diag(rel_rot) < SUCCESS_COS):  # column i of R dotted with column i of identity
        return False
    for hx, hy in HOLES:
        target = np.array([hx, hy, ASSEMBLED_Z])
        if np.all(np.abs(rel_pos - target) <= SUCCESS_POS_TOL):
            return True
    return False


def top_in_corner(top_pos: np.ndarray, top_quat: np.ndarray) -> bool:
    """The top is flat and pushed into the fixture's front / +y corner (square: yaw modulo 90 deg)."""
    r = quat_to_matrix(top_quat)
    if r[2, 2] < 0.98:
        return False
    yaw = math.atan2(r[1, 0], r[0, 0])
    yaw90 = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
    return (
        abs(top_pos[0] - CORNER_XY[0]) <= CORNER_TOL
        and abs(top_pos[1] - CORNER_XY[1]) <= CORNER_TOL
        and abs(yaw90) <= CORNER_YAW_TOL
    )


def leg_held(pad_forces: tuple[float, float], touches_table: bool, leg_z: float) -> bool:
    """A leg is grasped: both finger pads press on it, it is off the table and lifted."""
    return min(pad_forces) >= GRASP_FORCE and not touches_table and leg_z >= LIFT_Z
