"""Simulator speed: env steps per second on one core, with both cameras (96x96) + tactile and with
cameras off, and the split between physics/control and rendering.

Run: ``python benchmarks/bench_sim.py [--steps 300] [--image-size 96] [--substeps N]``. The env replays
the scripted expert's actions of a few seeds (the contact-heavy work of a real collection). Not a
test. Rates are by CPU time of this process (robust to other load on a shared machine; wall-clock is
printed beside them), median of three episodes. Reference point measured on this kind of
machine (REFERENCE.md): panda-gym PandaPickAndPlace-v3 with one 96x96 TinyRenderer camera does 25.6
env steps/s, 827 without rendering.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.env import EnvConfig, OneLegEnv

PANDA_GYM_ONE_CAMERA = 25.6
PANDA_GYM_NO_CAMERA = 827.0


def _actions(env: OneLegEnv, n: int, seed: int) -> list[np.ndarray]:
    """The scripted expert's actions for episode ``seed`` (pushing, grasping, inserting, screwing: the
    contact-heavy work a real collection does), recorded in a camera-free copy of ``env``; at most n."""
    from cmaskill_sim.expert import ScriptedExpert

    cfg = EnvConfig.from_dict({**env.config.to_dict(), "cameras": [], "tactile": True})
    rec = OneLegEnv(config=cfg)
    try:
        obs, _ = rec.reset(seed=seed)
        expert = ScriptedExpert(seed=seed)
        expert.reset(obs)
        out = []
        for _ in range(n):
            a = expert.act(obs)
            out.append(a)
            obs, _, terminated, truncated, _ = rec.step(a)
            if terminated or truncated:
                break
    finally:
        rec.close()
    env.reset(seed=seed)
    return out


def steps_per_second(env: OneLegEnv, n: int, repeats: int = 3) -> tuple[float, float]:
    """Median steps/s by CPU time of this process and by wall time (equal on an idle core)."""
    cpu, wall = [], []
    for r in range(repeats):
        acts = _actions(env, n, seed=r)
        c0, w0 = time.process_time(), time.perf_counter()
        for a in acts:
            env.step(a)
        cpu.append(len(acts) / (time.process_time() - c0))
        wall.append(len(acts) / (time.perf_counter() - w0))
    return statistics.median(cpu), statistics.median(wall)


def render_seconds(env: OneLegEnv, n: int) -> float:
    """Seconds per observation spent rendering the enabled cameras."""
    env.reset(seed=0)
    cams = [env.cameras[c] for c in env.config.cameras]
    t0 = time.process_time()
    for _ in range(n):
        for cam in cams:
            cam.render()
    return (time.process_time() - t0) / n


def tactile_seconds(env: OneLegEnv, n: int) -> float:
    env.reset(seed=0)
    t0 = time.process_time()
    for _ in range(n):
        env.tactile.read()
    return (time.process_time() - t0) / n


def calibration_steps_per_second(n: int = 2000) -> float:
    """REFERENCE's physics anchor (pybullet_data Panda + plane, 240 Hz, no control): ~27,000 steps/s
    on this kind of machine; printed so numbers from a loaded or different machine can be scaled."""
    import pybullet as p
    import pybullet_data
    from pybullet_utils import bullet_client

    c = bullet_client.BulletClient(connection_mode=p.DIRECT)
    try:
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        c.setTimeStep(1.0 / 240.0)
        c.setGravity(0, 0, -9.81)
        c.loadURDF("plane.urdf")
        c.loadURDF("franka_panda/panda.urdf", useFixedBase=True)
        t0 = time.process_time()
        for _ in range(n):
            c.stepSimulation()
        return n / (time.process_time() - t0)
    finally:
        c.disconnect()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="at most this many steps of each expert episode")
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--substeps", type=int, default=None, help="physics substeps per action (default: env's)")
    args = ap.parse_args()

    physics = {}
    if args.substeps is not None:
        physics = {"substeps": args.substeps, "timestep": 0.1 / args.substeps}
        physics["ik_every"] = max(1, args.substeps // 3)
    full = OneLegEnv(image_size=args.image_size, cameras=names.CAMERAS, tactile=True, **physics)
    bare = OneLegEnv(cameras=(), tactile=False, **physics)
    full_rate, full_wall = steps_per_second(full, args.steps)
    bare_rate, bare_wall = steps_per_second(bare, args.steps)
    t_render = render_seconds(full, 200)
    t_tactile = tactile_seconds(full, 200)
    t_full = 1.0 / full_rate
    t_physics = 1.0 / bare_rate
    substeps, timestep = full.config.substeps, full.config.timestep
    full.close()
    bare.close()

    print(f"cmaskill_sim OneLeg-v0, one core, {substeps} substeps of {timestep:.5f} s per action")
    print("steps/s by CPU time of this process (wall-clock in brackets; equal on an idle machine)")
    print(f"{'configuration':52s} {'steps/s':>9s} {'(wall)':>9s} {'ms/step':>9s} {'target':>8s}")
    label = f"both cameras {args.image_size}x{args.image_size} + tactile"
    print(f"{label:52s} {full_rate:9.1f} {full_wall:9.1f} {1e3 * t_full:9.2f} {'>= 150':>8s}")
    print(
        f"{'cameras off, tactile off':52s} {bare_rate:9.1f} {bare_wall:9.1f} {1e3 * t_physics:9.2f} {'>= 600':>8s}"
    )
    for label, rate in (
        ("panda-gym PickAndPlace, 1 camera 96x96 (REFERENCE)", PANDA_GYM_ONE_CAMERA),
        ("panda-gym PickAndPlace, no camera (REFERENCE)", PANDA_GYM_NO_CAMERA),
    ):
        print(f"{label:52s} {rate:9.1f} {'':9s} {1e3 / rate:9.2f}")
    print(
        f"{'calibration: Panda + plane stepSimulation/s':52s} {calibration_steps_per_second():9.0f}   (REFERENCE ~27,000)"
    )
    print("split of one full step (ms of CPU):")
    print(f"  physics + control ({substeps} substeps, IK, coupling)  {1e3 * t_physics:7.2f}")
    print(f"  rendering (2 cameras)                           {1e3 * t_render:7.2f}")
    print(f"  tactile                                         {1e3 * t_tactile:7.2f}")
    rest = max(t_full - t_physics - t_render - t_tactile, 0.0)
    print(f"  rest (observation assembly, task checks)        {1e3 * rest:7.2f}")


if __name__ == "__main__":
    main()
