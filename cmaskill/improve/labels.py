"""Primitive labels for episodes the expert did not drive (a learned policy's own rollouts), from what
every demo file stores: the commanded gripper width and position (``actions``), the part poses
(``obs/parts_poses``) and the task stage reached (``states[:, 1]``).

The rule follows the events that start and end the scripted expert's six primitives, measured from
world state and commands instead of read from the expert's script:

* ``reach_base`` until the gripper is first commanded closed, then ``grip_move_base``;
* after the top is released (the command opens again): ``reach_leg`` once the commanded hand position
  turns back toward the leg (comes ``TURN_BACK_M`` closer to it than the farthest it got since the
  release; the lift straight up after a release stays in the primitive that released), or
  ``reach_base`` again when the top did not reach the fixture corner (a retry);
* ``reach_leg`` until the gripper is commanded closed, then ``grip_move_leg`` (carry);
* ``insert`` from the first step the grasped leg's stud tip is within ``NEAR_AXIS_M`` of a sleeve axis;
* after the leg is released: ``screw`` once the hand turns back toward the leg (the back-out after the
  release is the end of ``insert``) when the leg went into the sleeve, else ``reach_leg`` (a regrasp);
* ``screw`` to the end.

On the expert's own demos the rule agrees with the expert's labels on about 99 % of the steps (the
tests check it on fresh expert episodes, with and without a deliberate miss): its transitions are
the expert's, off by a step or two where the hand lifts or backs out after a release.

Why this rule and not the selector of a hierarchical policy: the selector's choices are the thing
self-improvement is meant to correct; labelling the policy's own demos with them would teach the
selector its own mistakes back. The rule labels flat and hierarchical rollouts alike, in the expert's
primitives that the skill policies of an expert-label hierarchy are trained on.
"""

from __future__ import annotations

import math

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.robot import GRIPPER_MAX
from cmaskill_sim.screw import leg_in_top, stud_near_sleeve

CLOSED_BELOW = GRIPPER_MAX / 2  # a commanded width below half open is a close command (m)
NEAR_AXIS_M = 0.015  # the carry ends, and the insertion starts, this close to a sleeve axis (m)
TURN_BACK_M = 0.003  # the hand heads for the next part once it is this much closer to it (m)
TOP_INDEX = names.PART_NAMES.index("table_top")
LEG_INDEX = names.PART_NAMES.index("leg_0")  # the leg the task assembles
STAGE_CORNER = names.STAGES.index("top_in_fixture")
STAGE_GRASPED = names.STAGES.index("leg_grasped")
STAGE_IN_SLEEVE = names.STAGES.index("leg_in_sleeve")
_P = {p: i for i, p in enumerate(names.PRIMITIVES)}


def stud_offsets(parts_poses: np.ndarray) -> np.ndarray:
    """(N,) distance (m) of the task leg's stud tip from the nearest sleeve axis at each step; inf while
    the leg is tilted more than 30 deg from upright (lying, not being inserted)."""
    poses = np.asarray(parts_poses, dtype=np.float64).reshape(len(parts_poses), -1, 7)
    out = np.full(len(poses), math.inf)
    for t, p in enumerate(poses):
        near = stud_near_sleeve(
            *leg_in_top(p[TOP_INDEX, :3], p[TOP_INDEX, 3:], p[LEG_INDEX, :3], p[LEG_INDEX, 3:])
        )
        if near is not None:
            out[t] = near[0]
    return out


def primitive_labels(actions: np.ndarray, parts_poses: np.ndarray, stage: np.ndarray) -> np.ndarray:
    """(N,) int64 index into ``names.PRIMITIVES`` for every step (see the module doc for the rule).

    actions: (N, 10) commanded end-effector targets; parts_poses: (N, 35) the observation at each step
    (before its action); stage: (N,) the furthest task stage reached by each step (``states[:, 1]``).
    """
    actions = np.asarray(actions, dtype=np.float64)
    poses = np.asarray(parts_poses, dtype=np.float64).reshape(len(actions), -1, 7)
    stage = np.asarray(stage).astype(np.int64)
    if not (len(actions) == len(poses) == len(stage)):
        raise ValueError(f"{len(actions)} actions, {len(poses)} part poses and {len(stage)} stages differ")
    closed = actions[:, 9] < CLOSED_BELOW
    offsets = stud_offsets(parts_poses)
    labels = np.empty(len(actions), dtype=np.int64)
    phase = "reach_base"
    # after a release: (the primitive that follows, the part the hand heads for, farthest distance so far)
    pending: tuple[str, int, float] | None = None
    for t in range(len(actions)):
        released = t > 0 and closed[t - 1] and not closed[t]
        if pending is not None:
            nxt, part, far = pending
            dist = float(np.linalg.norm(actions[t, :2] - poses[t, part, :2]))
            if dist <= far - TURN_BACK_M:
                phase, pending = nxt, None
            else:
                pending = (nxt, part, max(far, dist))
        if pending is None:
            if phase in ("reach_base", "reach_leg") and closed[t]:
                phase = "grip_move_base" if phase == "reach_base" else "grip_move_leg"
            elif phase == "grip_move_base" and released:
                retry = stage[t] < STAGE_CORNER
                pending = (
                    "reach_base" if retry else "reach_leg",
                    TOP_INDEX if retry else LEG_INDEX,
                    -math.inf,
                )
            elif phase == "grip_move_leg" and released:
                pending = ("reach_leg", LEG_INDEX, -math.inf)  # the leg dropped out of the hand
            elif phase == "grip_move_leg" and stage[t] >= STAGE_GRASPED and offsets[t] < NEAR_AXIS_M:
                phase = "insert"
            elif phase == "insert" and released:
                pending = ("screw" if stage[t] >= STAGE_IN_SLEEVE else "reach_leg", LEG_INDEX, -math.inf)
            if pending is not None:  # the release step itself belongs to the primitive that released
                dist = float(np.linalg.norm(actions[t, :2] - poses[t, pending[1], :2]))
                pending = (pending[0], pending[1], dist)
        labels[t] = _P[phase]
    return labels


def agreement(labels: np.ndarray, reference: np.ndarray) -> float:
    """Share of steps whose labels equal the reference's."""
    labels, reference = np.asarray(labels), np.asarray(reference)
    return float(np.mean(labels == reference)) if len(reference) else 1.0
