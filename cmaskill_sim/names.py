"""Names defined once and imported everywhere: observation keys, action layout, primitives, stages.

Writer, dataset, policy, rollout and CLI all import from here; never spell these strings elsewhere.
"""

from __future__ import annotations

# ---- observations -------------------------------------------------------------------------------
FRONT_RGB = "front_rgb"
WRIST_RGB = "wrist_rgb"
PROPRIO = "proprio"
TACTILE = "tactile"
PARTS_POSES = "parts_poses"  # privileged: for experts and ablations, never a policy modality

CAMERAS: tuple[str, ...] = (FRONT_RGB, WRIST_RGB)
# The modalities a policy may use, in the canonical order of CMA tokens.
MODALITIES: tuple[str, ...] = (FRONT_RGB, WRIST_RGB, PROPRIO, TACTILE)
IMAGE_MODALITIES: tuple[str, ...] = CAMERAS
LOW_DIM_MODALITIES: tuple[str, ...] = (PROPRIO, TACTILE)

# proprio layout (16-D): ee_pos 3 | ee_rot6d 6 | ee_lin_vel 3 | ee_ang_vel 3 | gripper_width 1
PROPRIO_DIM = 16
PROPRIO_SLICES: dict[str, slice] = {
    "ee_pos": slice(0, 3),
    "ee_rot6d": slice(3, 9),
    "ee_lin_vel": slice(9, 12),
    "ee_ang_vel": slice(12, 15),
    "gripper_width": slice(15, 16),
}

# tactile layout per finger pad (left pad first, then right): TAXEL_ROWS x TAXEL_COLS normal forces
# (N, row-major), then net normal force (N) and the two shear components (N) in the pad's frame.
TAXEL_ROWS = 4
TAXEL_COLS = 4
TACTILE_PER_PAD = TAXEL_ROWS * TAXEL_COLS + 3
TACTILE_DIM = 2 * TACTILE_PER_PAD

# parts_poses: (x, y, z, qx, qy, qz, qw) per part, in PART_NAMES order, robot base frame.
PART_NAMES: tuple[str, ...] = ("table_top", "leg_0", "leg_1", "leg_2", "leg_3")
PARTS_POSES_DIM = 7 * len(PART_NAMES)

# ---- actions ------------------------------------------------------------------------------------
# absolute end-effector target: position 3 | rotation 6D (first two rows of R) 6 | gripper 1
ACTION_DIM = 10
ACTION_SLICES: dict[str, slice] = {"pos": slice(0, 3), "rot6d": slice(3, 9), "gripper": slice(9, 10)}

# ---- labels -------------------------------------------------------------------------------------
PRIMITIVES: tuple[str, ...] = (
    "reach_base",
    "grip_move_base",
    "reach_leg",
    "grip_move_leg",
    "insert",
    "screw",
)

# Furthest task stage reached, measured from world state (so any policy's progress can be scored).
STAGES: tuple[str, ...] = (
    "start",
    "top_in_fixture",
    "leg_grasped",
    "leg_in_sleeve",
    "screwing",
    "assembled",
)

ENV_ID = "cmaskill_sim/OneLeg-v0"
RANDOMNESS_LEVELS: tuple[str, ...] = ("low", "med")
MAX_EPISODE_STEPS = 700
CONTROL_HZ = 10
