"""``OneLegEnv``: the Gymnasium env composing sim, robot, sensors, screw coupling and task.

Action (10,) float32, absolute, robot base frame: end-effector position (3, m; clipped to x [0.3, 0.8],
y [-0.55, 0.55], z [0.005, 0.4]) | rotation 6D (6, first two ROWS of the rotation matrix; re-
orthonormalised) | gripper target width (1, m, clipped to [0, 0.065]; 0 = close with 20 N per finger).
The end-effector frame's z axis points out of the palm (down when the hand points at the table) and its
y axis along the finger travel. One action lasts 0.1 s (10 Hz).

Observation dict: the enabled cameras (uint8 H x W x 3), ``proprio`` (16,), ``tactile`` (38,) when
enabled, ``parts_poses`` (35,) (layouts in ``names``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np

from cmaskill_sim import names, task
from cmaskill_sim.bullet import BulletSim
from cmaskill_sim.errors import UserError
from cmaskill_sim.geometry import matrix_to_rot6d, quat_to_matrix, rot6d_to_matrix
from cmaskill_sim.robot import (
    EE_HIGH,
    EE_LOW,
    GRIPPER_MAX,
    LEFT_FINGER,
    RIGHT_FINGER,
    ControlConfig,
    PandaRobot,
)
from cmaskill_sim.screw import SPIN_KEEP, ScrewCoupling, stud_near_sleeve
from cmaskill_sim.sensors import DEFAULT_CAMERAS, Camera, CameraSpec, Tactile

_SPEC_FIELDS = ("eye", "target", "up", "fov_deg", "mount", "near", "far")
_POS, _ROT6D = names.ACTION_SLICES["pos"], names.ACTION_SLICES["rot6d"]


def _action_rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """``geometry.rot6d_to_matrix`` for one (6,) float64 vector, in plain floats (it runs every step).

    The same floating-point operations in the same order as the numpy version (bit-identical results,
    checked by a test); degenerate inputs go to the numpy version and its fallbacks.
    """
    a0, a1, a2, b0, b1, b2 = (float(v) for v in r6)
    na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if not na > 1e-9:
        return rot6d_to_matrix(r6)
    a0, a1, a2 = a0 / na, a1 / na, a2 / na
    d = a0 * b0 + a1 * b1 + a2 * b2
    b0, b1, b2 = b0 - d * a0, b1 - d * a1, b2 - d * a2
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if not nb > 1e-6:
        return rot6d_to_matrix(r6)
    b0, b1, b2 = b0 / nb, b1 / nb, b2 / nb
    return np.array([[a0, a1, a2], [b0, b1, b2], [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]])


# Named physics presets (EnvConfig.physics): the four EnvConfig fields, then the per-substep constants
# that depend on the substep length (motor position gains, the screw's spin brake). "default" is the
# recorded physics: never change it. "fast" uses 3x longer substeps; its gains were tuned by expert
# success (the per-second-equivalent gains, 1 - (1 - g) ** 3, made the insertion fail: 4/16 seeds).
PHYSICS_PROFILES: dict[str, dict[str, Any]] = {
    "default": {
        "timestep": 1.0 / 240.0,
        "substeps": 24,
        "ik_every": 8,
        "solver_iterations": 50,
        "position_gain": ControlConfig.position_gain,
        "finger_gain": ControlConfig.finger_gain,
        "spin_keep": SPIN_KEEP,
    },
    "fast": {
        "timestep": 1.0 / 80.0,
        "substeps": 8,
        "ik_every": 2,
        "solver_iterations": 50,
        "position_gain": 0.43,
        "finger_gain": 0.29,
        "spin_keep": 0.165,
    },
}
_PROFILE_FIELDS = ("timestep", "substeps", "ik_every", "solver_iterations")


@dataclass
class EnvConfig:
    """Everything that defines an env instance (saved as ``env_args`` beside every dataset).

    randomness: initial-pose noise level, one of names.RANDOMNESS_LEVELS.
    image_size: camera images are image_size x image_size pixels (16..512).
    cameras: which cameras to render into the observation (subset of names.CAMERAS; () = none).
    tactile: compute the ``tactile`` observation (omitted from the dict when False).
    max_steps: episode length before truncation.
    timestep: physics timestep (s); substeps * timestep must equal one control period (0.1 s).
    substeps: stepSimulation calls per action.
    ik_every: substeps between differential-IK updates.
    solver_iterations: constraint-solver iterations per substep (PyBullet's default 50; it stops
        early once converged).
    physics: a named preset of (timestep, substeps, ik_every, solver_iterations), one of
        PHYSICS_PROFILES; the four fields then take the preset's values (giving any of them another
        value than its default or the preset's is an error).
        "default": 1/240 s x 24 substeps, IK every 8, 50 solver iterations: the physics every dataset
            so far was recorded with (the golden-episode test keeps it bit for bit).
        "fast": 1/80 s x 8 substeps, IK every 2, 50 iterations, motor gains and the screw's spin
            brake retuned for the longer substeps (PHYSICS_PROFILES). Measured (benchmarks/bench_sim.py,
            CPU time, loaded 2-core machine): camera-free 324 vs 141 steps/s for "default" (2.3x),
            both cameras + tactile 114 vs 83. Expert (``cmaskill rollout --policy expert --episodes 20
            --seed 500 --no-cameras --workers 2 --env-options '{"physics": "fast"}'``): 20/20 at low,
            20/20 at med, mean 217 / 218 steps. Not the same physics: never mix with data recorded
            under "default".
        With physics="default" and hand-set fields the per-substep gains keep their 1/240 s values.
    camera_overrides: per camera name, fields of CameraSpec to change (eye, target, up, fov_deg, ...).
    """

    randomness: str = "low"
    image_size: int = 96
    cameras: tuple[str, ...] = names.CAMERAS
    tactile: bool = True
    max_steps: int = names.MAX_EPISODE_STEPS
    timestep: float = 1.0 / 240.0
    substeps: int = 24
    ik_every: int = 8
    solver_iterations: int = 50
    physics: str = "default"
    camera_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._apply_physics_profile()
        self.cameras = tuple(self.cameras)
        task.check_randomness(self.randomness)
        for cam in self.cameras:
            if cam not in names.CAMERAS:
                raise UserError(f"unknown camera {cam!r} in cameras: use any of {', '.join(names.CAMERAS)}")
        if len(set(self.cameras)) != len(self.cameras):
            raise UserError(f"cameras lists a camera twice: {self.cameras}")
        if not (isinstance(self.image_size, int) and 16 <= self.image_size <= 512):
            raise UserError(f"image_size must be an int in 16..512, got {self.image_size!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise UserError(f"max_steps must be a positive int, got {self.max_steps!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise UserError(f"substeps must be a positive int, got {self.substeps!r}")
        if not (isinstance(self.solver_iterations, int) and 1 <= self.solver_iterations <= 1000):
            raise UserError(f"solver_iterations must be an int in 1..1000, got {self.solver_iterations!r}")
        if not (isinstance(self.ik_every, int) and 1 <= self.ik_every <= self.substeps):
            raise UserError(f"ik_every must be an int in 1..substeps, got {self.ik_every!r}")
        period = self.timestep * self.substeps
        if abs(period - 1.0 / names.CONTROL_HZ) > 1e-9:
            raise UserError(
                f"timestep * substeps must be {1.0 / names.CONTROL_HZ} s (10 Hz control), got "
                f"timestep={self.timestep} substeps={self.substeps}"
            )
        for cam, over in self.camera_overrides.items():
            if cam not in names.CAMERAS:
                raise UserError(
                    f"unknown camera {cam!r} in camera_overrides: use any of {', '.join(names.CAMERAS)}"
                )
            bad = [k for k in over if k not in _SPEC_FIELDS]
            if bad:
                raise UserError(
                    f"camera_overrides[{cam!r}] has unknown fields {bad}: use {', '.join(_SPEC_FIELDS)}"
                )

    def _apply_physics_profile(self) -> None:
        if self.physics not in PHYSICS_PROFILES:
            raise UserError(
                f"unknown physics profile {self.physics!r}: use one of {', '.join(PHYSICS_PROFILES)}"
            )
        if self.physics == "default":  # the fields are the user's (their defaults are this profile)
            return
        for name in _PROFILE_FIELDS:
            value = PHYSICS_PROFILES[self.physics][name]
            current = getattr(self, name)
            if current == value:
                continue
            if current != PHYSICS_PROFILES["default"][name]:
                raise UserError(
                    f"physics={self.physics!r} sets {name}={value!r}, got {name}={current!r}: leave {name} "
                    "out, or use physics='default' to set the physics fields yourself"
                )
            setattr(self, name, value)

    def camera_spec(self, cam: str) -> CameraSpec:
        over = {
            k: tuple(v) if isinstance(v, list) else v for k, v in self.camera_overrides.get(cam, {}).items()
        }
        return replace(DEFAULT_CAMERAS[cam], **over)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (``from_dict`` inverts it)."""
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        json.dumps(d)  # fail early if an override is not JSON-able
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EnvConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = [k for k in d if k not in known]
        if unknown:
            raise UserError(f"unknown env config keys {unknown}: known are {sorted(known)}")
        return cls(**dict(d))


class OneLegEnv(gym.Env):
    """FurnitureBench ``one_leg`` in PyBullet: push the top into the fixture corner, pick a leg, insert
    it into a sleeve and screw it in (see the module docstring for the action and observation)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": names.CONTROL_HZ}

    def __init__(
        self, config: EnvConfig | None = None, render_mode: str | None = None, **kwargs: Any
    ) -> None:
        if config is not None and kwargs:
            raise UserError(f"pass either config or keyword arguments, not both (got {sorted(kwargs)})")
        self.config = config if config is not None else EnvConfig(**kwargs)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UserError(f"unknown render_mode {render_mode!r}: use 'rgb_array' or None")
        self.render_mode = render_mode
        cfg = self.config
        self.sim = BulletSim(cfg.timestep, solver_iterations=cfg.solver_iterations)
        self._build_world()

        size = cfg.image_size
        spaces: dict[str, gym.Space] = {}
        for cam in cfg.cameras:
            spaces[cam] = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        spaces[names.PROPRIO] = gym.spaces.Box(-np.inf, np.inf, (names.PROPRIO_DIM,), np.float32)
        if cfg.tactile:
            spaces[names.TACTILE] = gym.spaces.Box(-np.inf, np.inf, (names.TACTILE_DIM,), np.float32)
        spaces[names.PARTS_POSES] = gym.spaces.Box(-np.inf, np.inf, (names.PARTS_POSES_DIM,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        low = np.concatenate([EE_LOW, -np.ones(6), [0.0]]).astype(np.float32)
        high = np.concatenate([EE_HIGH, np.ones(6), [GRIPPER_MAX]]).astype(np.float32)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)

    def _build_world(self) -> None:
        """Load the bodies, constraints and sensors into the empty physics world, snapshot it, and run
        one throw-away reset. A fresh env and every ``reset`` that rebuilds go through exactly this
        sequence, which is what makes an episode depend on its seed only (see ``reset``)."""
        cfg = self.config
        self.table = self.sim.load("table", "workspace_table.urdf", (0, 0, 0), fixed=True)
        self.fixture = self.sim.load("fixture", "fixture.urdf", (0, 0, 0), fixed=True)
        profile = PHYSICS_PROFILES[cfg.physics]
        control = replace(
            ControlConfig(), position_gain=profile["position_gain"], finger_gain=profile["finger_gain"]
        )
        self.robot = PandaRobot(self.sim, control)
        self.parts: list[int] = []
        for name in names.PART_NAMES:
            urdf = "table_top.urdf" if name == "table_top" else f"{name}.urdf"
            # Multibodies (not maximal coordinates): the screw coupling moves constraint pivots,
            # which PyBullet supports on multibody constraints only (plain rigid bodies would solve
            # contacts ~20% faster but their constraints cannot be re-pivoted or snapshotted).
            self.parts.append(self.sim.load(name, urdf, (0, 0, -1.0 - len(self.parts))))
        self.top, self.legs = self.parts[0], self.parts[1:]
        self.screw = ScrewCoupling(self.sim, self.top, self.legs, spin_keep=profile["spin_keep"])
        size = cfg.image_size
        self.cameras = {
            cam: Camera(self.sim, cfg.camera_spec(cam), size, size, self.robot) for cam in names.CAMERAS
        }
        self.tactile = Tactile(self.sim, self.robot)
        # Snapshot of the freshly built world: each reset starts from it (poses, velocities, contacts).
        self._fresh = self.sim.save_state()
        # One throw-away reset: the very first reset after building differs from later ones in the
        # last bits (its restore is the world's first collision pass).
        self._reset_world(np.random.default_rng(0))
        self._pristine = True  # nothing but the build and the throw-away reset has run in this world

    # ---- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; the same seed gives the same episode on a fresh env and on a used one.

        A used world is rebuilt first (``BulletSim.reset_world``, then ``_build_world``): restoring the
        snapshot alone puts the bodies back but not the collision pipeline's own bookkeeping from the
        episodes before (overlapping pairs, contact manifolds and their order, which sets the solver's),
        and the same actions then drifted apart in the last bits after some steps, then visibly.
        """
        super().reset(seed=seed)
        if not self._pristine:
            self.sim.reset_world()
            self._build_world()
        self._pristine = False
        self._reset_world(self.np_random)
        return self._obs(), self._info()

    def _reset_world(self, rng: np.random.Generator) -> None:
        self.screw.reset()  # user constraints are not part of a snapshot: remove them first
        self.sim.restore_state(self._fresh)
        self.robot.reset()
        poses = task.sample_initial_poses(rng, self.config.randomness)
        for name, body in zip(names.PART_NAMES, self.parts, strict=True):
            self.sim.reset_base(body, *poses[name])
        # Let the parts settle onto the table (they start DROP_CLEARANCE above it). (Sleeping resting
        # parts saved little for multibodies and broke bit-identical episodes: sleep timers are not
        # part of a snapshot.)
        for _ in range(6):
            self.sim.step()
        self._steps = 0
        self._stage = 0
        self._success = False
        self._update_task()

    def step(self, action: np.ndarray):
        a = self._check_action(action)
        self._pristine = False
        self.robot.set_target(a[_POS], _action_rot6d_to_matrix(a[_ROT6D]), a[9])
        cfg = self.config
        sim_step, screw_substep, ik_update = self.sim.step, self.screw.substep, self.robot.ik_update
        self.screw.begin_step()
        for i in range(cfg.substeps):
            if i % cfg.ik_every == 0:
                ik_update(min(1.0, (i + cfg.ik_every) / cfg.substeps))
            sim_step()
            screw_substep()
        poses = self._read_poses()
        self.screw.check_engage(poses)
        self._steps += 1
        self._update_task(poses)
        terminated = self._success
        truncated = (not terminated) and self._steps >= cfg.max_steps
        return self._obs(), float(self._success), terminated, truncated, self._info()

    def render(self) -> np.ndarray:
        """Front and wrist images side by side: (image_size, 2 * image_size, 3) uint8."""
        return np.concatenate([self.cameras[cam].render() for cam in names.CAMERAS], axis=1)

    def close(self) -> None:
        if getattr(self, "sim", None) is not None:
            self.sim.close()
            self.sim = None  # type: ignore[assignment]

    # ---- replay support ---------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Flat float64 state: step count, stage, success, robot, parts (pose + velocity), couplings."""
        parts = []
        for body in self.parts:
            pos, quat = self.sim.base_pose(body)
            lin, ang = self.sim.base_velocity(body)
            parts.append(np.concatenate([pos, quat, lin, ang]))
        head = np.array([self._steps, self._stage, float(self._success)], dtype=np.float64)
        return np.concatenate([head, self.robot.get_state(), *parts, self.screw.get_state()])

    @property
    def state_dim(self) -> int:
        return 3 + PandaRobot.STATE_DIM + 13 * len(self.parts) + ScrewCoupling.STATE_DIM

    def set_state(self, state: np.ndarray) -> None:
        """Restore a ``get_state`` vector (poses, velocities, motor targets, couplings). Continuing from
        it matches the original run to solver precision, not bit for bit (contact warm-start caches
        are not part of the state)."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_dim,):
            raise UserError(f"state must have shape ({self.state_dim},), got {state.shape}")
        self._pristine = False
        self._steps, self._stage, self._success = int(state[0]), int(state[1]), bool(state[2] > 0.5)
        k = 3
        self.robot.set_state(state[k : k + PandaRobot.STATE_DIM])
        k += PandaRobot.STATE_DIM
        for body in self.parts:
            s = state[k : k + 13]
            self.sim.reset_base(body, s[0:3], s[3:7], s[7:10], s[10:13])
            k += 13
        self.screw.set_state(state[k:])
        self.sim.configure()
        self._poses = self._read_poses()

    # ---- internals --------------------------------------------------------------------------------
    def _check_action(self, action: Any) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise UserError(f"action must be a numeric array of shape ({names.ACTION_DIM},): {exc}") from exc
        if a.shape != (names.ACTION_DIM,):
            raise UserError(f"action must have shape ({names.ACTION_DIM},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise UserError(
                f"action has NaN or inf entries at {np.flatnonzero(~np.isfinite(a)).tolist()}: {a.tolist()}"
            )
        return a

    def _read_poses(self) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """The parts' base poses (top first, then the legs), read once after the physics: the engagement
        test, task checks, observation and info of a step all use these."""
        return [self.sim.base_pose_tuple(body) for body in self.parts]

    def _update_task(self, poses: list[tuple[tuple[float, ...], tuple[float, ...]]] | None = None) -> None:
        """Stage and success from the world now; ``poses``: the parts' poses if just read (``_read_poses``).
        The observation and info of the step use the same poses."""
        self._poses = poses if poses is not None else self._read_poses()
        top_pos, top_quat = self._poses[0]
        stage = 0
        if task.top_in_corner(top_pos, top_quat):
            stage = 1
        # One contact query per finger per step, shared with the tactile observation.
        self._finger_contacts = {
            link: self.sim.contacts(self.robot.body, link_a=link) for link in (LEFT_FINGER, RIGHT_FINGER)
        }
        pads = [self._forces_by_body(LEFT_FINGER), self._forces_by_body(RIGHT_FINGER)]
        success = False
        for li, leg in enumerate(self.legs):
            pos, quat = self._poses[1 + li]
            forces = (pads[0].get(leg, 0.0), pads[1].get(leg, 0.0))
            # The table-contact query only matters once the pads squeeze a lifted leg (leg_held's other
            # two conditions), so it is skipped otherwise.
            if (
                min(forces) >= task.GRASP_FORCE
                and float(pos[2]) >= task.LIFT_Z
                and task.leg_held(forces, self.sim.has_contact(leg, self.table), float(pos[2]))
            ):
                stage = max(stage, 2)
            if self.screw.engaged_leg(li):
                stage = max(stage, 3)
            # The pose test alone could be met by pressing an unscrewed leg down at the right yaw
            # (the thread constraint yields a few mm under a hard push): the thread must agree.
            thread_h = self.screw.thread_height(li)
            if (
                thread_h is not None
                and thread_h <= task.SUCCESS_POS_TOL
                and task.is_assembled(top_pos, top_quat, pos, quat)
            ):
                success = True
        if self.screw.turns() >= 0.5:
            stage = max(stage, 4)
        if success:
            stage = 5
        self._success = success
        self._stage = max(self._stage, stage)

    def _forces_by_body(self, link: int) -> dict[int, float]:
        out: dict[int, float] = {}
        for c in self._finger_contacts[link]:
            out[c.body_b] = out.get(c.body_b, 0.0) + c.normal_force
        return out

    def _obs(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        for cam in self.config.cameras:
            obs[cam] = self.cameras[cam].render()
        pos, quat, lin, ang = self.robot.ee_state()
        obs[names.PROPRIO] = np.concatenate(
            [pos, matrix_to_rot6d(quat_to_matrix(quat)), lin, ang, [self.robot.gripper_width()]]
        ).astype(np.float32)
        if self.config.tactile:
            obs[names.TACTILE] = self.tactile.read(self._finger_contacts)
        obs[names.PARTS_POSES] = np.array(
            [v for pos, quat in self._poses for v in (*pos, *quat)], dtype=np.float64
        ).astype(np.float32)
        return obs

    def _stud(self) -> dict[str, float] | None:
        """The upright leg whose stud tip is nearest a sleeve axis: offset and height in mm, tilt in deg
        (None while every leg lies flat; ``info`` then has no ``stud`` key). Tells how close an
        insertion came, step by step."""
        best = None
        for rel in self.screw.upright_rel_poses(self._poses):
            near = stud_near_sleeve(*rel)
            if near is not None and (best is None or near[0] < best[0]):
                best = near
        if best is None:
            return None
        return {
            "offset_mm": 1000.0 * best[0],
            "above_rim_mm": 1000.0 * best[1],
            "tilt_deg": math.degrees(best[2]),
        }

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "success": bool(self._success),
            "stage": names.STAGES[self._stage],
            "stage_index": int(self._stage),
            "screw_turns": float(self.screw.turns()),
            "steps": int(self._steps),
        }
        stud = self._stud()
        if stud is not None:  # absent, not None: Gymnasium's vector envs batch each key by one type
            info["stud"] = stud
        return info
