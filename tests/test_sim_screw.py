"""Helical coupling and success test: turning screws in, no turning no descent, the wrong way fails;
success accepts the assembled pose and rejects 6 mm / 25 degrees off."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmaskill_sim import names, task
from cmaskill_sim.env import OneLegEnv
from cmaskill_sim.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix
from cmaskill_sim.screw import ASSEMBLED_Z, HOLES, LEAD

HOLE = 3  # the sleeve nearest the robot's right, clear of the arm at its reset pose


# The coupling's tests run under the recorded physics and the fast profile (its 3x longer substeps).
@pytest.fixture(params=["default", "fast"])
def env(request):
    e = OneLegEnv(cameras=(), tactile=False, physics=request.param)
    e.reset(seed=0)
    yield e
    e.close()


def _place_leg_in_sleeve(
    env: OneLegEnv, h: float, yaw: float, tilt_deg: float = 0.0, offset: float = 0.0
) -> None:
    """Put leg_0 upright in the sleeve, its centre ``h`` above the assembled pose."""
    tp, tq = env.sim.base_pose(env.top)
    r = quat_to_matrix(tq)
    pos = tp + r @ np.array([HOLES[HOLE][0] + offset, HOLES[HOLE][1], ASSEMBLED_Z + h])
    q = quat_multiply(tq, quat_from_axis_angle([0, 0, 1], yaw))
    q = quat_multiply(q, quat_from_axis_angle([1, 0, 0], math.radians(tilt_deg)))
    env.sim.reset_base(env.legs[0], pos, q)
    for _ in range(max(1, round(0.0125 / env.config.timestep))):  # 12.5 ms of fall, whatever the substep
        env.sim.step()
    env.screw.check_engage()


def _spin(env: OneLegEnv, omega: float, steps: int) -> None:
    """Drive leg_0 about the vertical at ``omega`` rad/s (stands in for the gripper's twist)."""
    for _ in range(steps):
        for _ in range(env.config.substeps):
            lin, _ = env.sim.base_velocity(env.legs[0])
            env.sim.set_base_velocity(env.legs[0], lin, (0.0, 0.0, omega))
            env.sim.step()
            env.screw.substep()
        env.screw.check_engage()
    env._update_task()


def _height(env: OneLegEnv) -> float:
    return float(env.screw.rel_pose(0)[0][2] - ASSEMBLED_Z)


def test_engages_in_sleeve_and_settles_on_the_thread(env: OneLegEnv) -> None:
    _place_leg_in_sleeve(env, h=0.020, yaw=0.3)
    assert env.screw.engaged_leg(0)
    _spin(env, 0.0, 3)
    h = _height(env)
    assert 0.020 - LEAD - 1e-3 <= h <= 0.020 + 1e-3  # dropped at most one lead onto the thread
    assert env._info()["stage"] == "leg_in_sleeve"


def test_misaligned_or_off_axis_leg_does_not_engage(env: OneLegEnv) -> None:
    _place_leg_in_sleeve(env, h=0.020, yaw=0.0, tilt_deg=12.0)
    assert not env.screw.engaged_leg(0)
    _place_leg_in_sleeve(env, h=0.020, yaw=0.0, offset=0.006)
    assert not env.screw.engaged_leg(0)
    _place_leg_in_sleeve(env, h=0.030, yaw=0.0)  # stud tip above the rim
    assert not env.screw.engaged_leg(0)


def test_a_stud_pushed_deep_without_engaging_never_counts_as_assembled(env: OneLegEnv) -> None:
    # below the thread start the thread cannot catch: no engagement, and the assembled pose reached
    # by pressing straight down is not a success
    _place_leg_in_sleeve(env, h=0.010, yaw=0.0)
    assert not env.screw.engaged_leg(0)
    _place_leg_in_sleeve(env, h=0.0005, yaw=0.0)
    assert not env.screw.engaged_leg(0)
    env._update_task()
    assert not env._info()["success"]


def test_no_turning_no_descent(env: OneLegEnv) -> None:
    _place_leg_in_sleeve(env, h=0.020, yaw=0.3)
    _spin(env, 0.0, 2)
    h0 = _height(env)
    _spin(env, 0.0, 20)
    # Under "fast" the leg settles onto the thread over about 0.4 s instead of 0.1 s (the constraints'
    # position correction per 12.5 ms substep is the default's per 4.2 ms), so it is still settling here.
    assert abs(_height(env) - h0) < (2e-4 if env.config.physics == "default" else 5e-4)
    assert env.screw.turns() == pytest.approx(0.0, abs=1e-3)


def test_clockwise_turning_lowers_leg_by_the_lead_and_assembles(env: OneLegEnv) -> None:
    _place_leg_in_sleeve(env, h=0.020, yaw=0.3)
    _spin(env, 0.0, 2)
    h0 = _height(env)
    _spin(env, -math.pi, 5)  # half a second at -pi rad/s: a quarter turn clockwise from above
    turns = env.screw.turns()
    assert 0.2 < turns < 0.3
    assert h0 - _height(env) == pytest.approx(turns * LEAD, abs=3e-4)
    assert not env._info()["success"]
    _spin(env, -math.pi, 45)
    info = env._info()
    assert info["success"] and info["stage"] == "assembled"
    assert abs(_height(env)) < 1e-3
    # Seated: further turning neither lowers it nor spins it out of the assembled pose.
    _spin(env, -math.pi, 5)
    assert abs(_height(env)) < 1e-3 and env._info()["success"]


def test_wrong_direction_does_not_assemble(env: OneLegEnv) -> None:
    _place_leg_in_sleeve(env, h=0.020, yaw=0.3)
    _spin(env, 0.0, 2)
    h0 = _height(env)
    _spin(env, math.pi, 40)  # counter-clockwise: unscrews up to the thread start, never in
    assert _height(env) >= h0 - 1e-4
    assert env.screw.turns() < 0
    assert not env._info()["success"] and env._info()["stage"] == "leg_in_sleeve"


def test_state_round_trip_keeps_the_coupling(env: OneLegEnv) -> None:
    _place_leg_in_sleeve(env, h=0.020, yaw=0.3)
    _spin(env, -math.pi, 3)
    state = env.get_state()
    env.reset(seed=5)
    assert not env.screw.couplings
    env.set_state(state)
    assert env.screw.engaged_leg(0)
    _spin(env, 0.0, 5)
    assert np.allclose(env.get_state()[-24:], state[-24:], atol=1e-3)


# ---- the success test on its own (part poses set directly) --------------------------------------


def _top_pose() -> tuple[np.ndarray, np.ndarray]:
    return np.array([0.59, 0.08, task.TOP_HEIGHT / 2]), quat_from_axis_angle([0, 0, 1], 0.4)


@pytest.mark.parametrize("hole", range(4))
def test_assembled_pose_accepted_at_every_hole(hole: int) -> None:
    tp, tq = _top_pose()
    lp, lq = task.assembled_pose(tp, tq, hole)
    assert task.is_assembled(tp, tq, lp, lq)
    assert task.is_assembled(tp, tq, lp + quat_to_matrix(tq) @ [0.004, -0.004, 0.004], lq)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_six_mm_off_rejected(axis: int) -> None:
    tp, tq = _top_pose()
    lp, lq = task.assembled_pose(tp, tq, 1)
    d = np.zeros(3)
    d[axis] = 0.006
    assert not task.is_assembled(tp, tq, lp + quat_to_matrix(tq) @ d, lq)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
def test_twenty_five_degrees_off_rejected(axis: list[int]) -> None:
    tp, tq = _top_pose()
    lp, lq = task.assembled_pose(tp, tq, 2)
    assert not task.is_assembled(tp, tq, lp, quat_multiply(lq, quat_from_axis_angle(axis, math.radians(25))))
    assert task.is_assembled(tp, tq, lp, quat_multiply(lq, quat_from_axis_angle(axis, math.radians(15))))


def test_initial_poses_respect_the_randomness_level() -> None:
    for level, (dpos, _) in task.RANDOMNESS.items():
        rng = np.random.default_rng(0)
        for _ in range(20):
            poses = task.sample_initial_poses(rng, level)
            assert set(poses) == set(names.PART_NAMES)
            top = poses["table_top"][0]
            assert abs(top[0] - task.TOP_XY[0]) <= dpos and abs(top[1] - task.TOP_XY[1]) <= dpos
            for leg in names.PART_NAMES[1:]:
                axis = quat_to_matrix(poses[leg][1])[:, 2]
                assert abs(axis[2]) < 1e-9  # lying flat
                assert axis[0] > np.cos(np.radians(46))  # stud toward the robot (axis along +x)
    with pytest.raises(Exception, match="low, med"):
        task.sample_initial_poses(np.random.default_rng(0), "hard")


def test_med_tops_never_spawn_inside_the_fixture_walls() -> None:
    rng = np.random.default_rng(1)
    half = (task.TOP_SIZE / 2, task.TOP_SIZE / 2)
    for _ in range(200):
        pos, quat = task.sample_initial_poses(rng, "med")["table_top"]
        r = quat_to_matrix(quat)
        fp = task._footprint(pos[:2], math.atan2(r[1, 0], r[0, 0]), half)
        assert not any(task._overlap(fp, wall, 0.0) for wall in task._FIXTURE_PRINTS)


def test_top_in_corner() -> None:
    cq = quat_from_axis_angle([0, 0, 1], math.radians(90.0 + 3.0))  # square: yaw modulo 90
    corner = np.array([task.CORNER_XY[0], task.CORNER_XY[1], task.TOP_HEIGHT / 2])
    assert task.top_in_corner(corner, cq)
    assert not task.top_in_corner(corner - [0.03, 0, 0], cq)
    assert not task.top_in_corner(corner, quat_from_axis_angle([0, 0, 1], math.radians(30)))


def _fall_one_step(env: OneLegEnv, with_begin: bool = True) -> None:
    """One env step's physics and engagement check for a leg let go above the sleeve."""
    if with_begin:
        env.screw.begin_step()
    for _ in range(env.config.substeps):
        env.sim.step()
        env.screw.substep()
    env.screw.check_engage()


def test_a_leg_dropped_above_the_rim_is_caught_at_the_thread_start(env: OneLegEnv) -> None:
    from cmaskill_sim.screw import H_MAX, SLEEVE_HEIGHT

    # aligned, stud tip 3 mm above the rim, let go: within one 0.1 s step it falls past the whole
    # catch window (1-7 mm below the rim), which a once-per-step test alone would miss
    for with_begin in (False, True):
        tp, tq = env.sim.base_pose(env.top)
        pos = tp + quat_to_matrix(tq) @ np.array([*HOLES[HOLE], ASSEMBLED_Z + SLEEVE_HEIGHT + 0.003])
        env.sim.reset_base(env.legs[0], pos, quat_multiply(tq, quat_from_axis_angle([0, 0, 1], 0.3)))
        _fall_one_step(env, with_begin)
        if not with_begin:
            assert _height(env) < H_MAX - 0.006 and not env.screw.engaged_leg(0)  # fell through
            env.screw.reset()
    assert env.screw.engaged_leg(0)
    _spin(env, 0.0, 3)
    assert H_MAX - LEAD - 1e-3 <= _height(env) <= H_MAX + 1e-3  # lifted onto the thread's first turn
    assert env._info()["stage"] == "leg_in_sleeve" and not env._info()["success"]
