"""Simulator speed: env steps per second on one core, per physics profile (EnvConfig.physics), with both
cameras (96x96) + tactile and with cameras and tactile off, and where a step's time goes.

Run: ``python benchmarks/bench_sim.py [--steps 300] [--image-size 96] [--profiles default,fast]``. Not a
test. The env replays the scripted expert's actions of seeds 0, 1, 2 (pushing, grasping, inserting,
screwing: the contact-heavy work of a real collection), recorded under the same profile.

Rates are by CPU time of this process (time.process_time: robust to other load on the shared 2-core
machine; wall-clock is printed beside them), median of three episodes. The split comes from a fourth,
instrumented pass (timers around every stepSimulation, camera render and tactile read): physics =
PyBullet's stepSimulation; render = the enabled cameras (TinyRenderer + frustum culling); tactile =
the tactile read; python = the rest of env.step (IK, screw coupling, task checks, observation
assembly). The timers themselves add a little to the instrumented total.

Reference points measured on this kind of machine (REFERENCE.md): panda-gym PandaPickAndPlace-v3 with
one 96x96 TinyRenderer camera does 25.6 env steps/s, 827 without rendering; Panda + plane physics alone
~27,000 stepSimulation/s (printed as a calibration to scale numbers from a loaded or different machine).
Expert success under a profile: ``cmaskill rollout --policy expert --episodes 20 --seed 500 --randomness
low --no-cameras --workers 2 --env-options '{"physics": "fast"}'`` (and ``--randomness med``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.env import EnvConfig, OneLegEnv

PANDA_GYM_ONE_CAMERA = 25.6
PANDA_GYM_NO_CAMERA = 827.0
TARGET_FULL, TARGET_BARE = 150.0, 600.0


def _actions(cfg: EnvConfig, n: int, seed: int) -> list[np.ndarray]:
    """The scripted expert's actions for episode ``seed`` under ``cfg``'s physics (at most n), recorded
    in a camera-free env."""
    from cmaskill_sim.expert import ScriptedExpert

    rec = OneLegEnv(config=EnvConfig.from_dict({**cfg.to_dict(), "cameras": [], "tactile": True}))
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
    return out


def _timed(fn: Callable[..., Any], acc: list[float]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.process_time() - t

    return wrapper


def measure(cfg: EnvConfig, n: int, episodes: list[list[np.ndarray]]) -> dict[str, float]:
    """Steps/s (median over episodes, CPU and wall) and the per-step split in ms for one env config."""
    env = OneLegEnv(config=cfg)
    try:
        cpu, wall = [], []
        for seed, acts in enumerate(episodes):
            env.reset(seed=seed)
            c0, w0 = time.process_time(), time.perf_counter()
            for a in acts:
                env.step(a)
            cpu.append(len(acts) / (time.process_time() - c0))
            wall.append(len(acts) / (time.perf_counter() - w0))
        # Instrumented pass (instance attributes shadow the methods env.step looks up).
        phys, rend, tact = [0.0], [0.0], [0.0]
        env.sim.step = _timed(env.sim.step, phys)  # type: ignore[method-assign]
        for cam in env.cameras.values():
            cam.render = _timed(cam.render, rend)  # type: ignore[method-assign]
        env.tactile.read = _timed(env.tactile.read, tact)  # type: ignore[method-assign]
        acts = episodes[0]
        env.reset(seed=0)
        phys[0] = rend[0] = tact[0] = 0.0
        c0 = time.process_time()
        for a in acts:
            env.step(a)
        total = (time.process_time() - c0) / len(acts)
        k = 1e3 / len(acts)
        physics, render, tactile = phys[0] * k, rend[0] * k, tact[0] * k
        return {
            "rate": statistics.median(cpu),
            "wall": statistics.median(wall),
            "physics": physics,
            "render": render,
            "tactile": tactile,
            "python": 1e3 * total - physics - render - tactile,
        }
    finally:
        env.close()


def measure_reset(cfg: EnvConfig, repeats: int, steps: list[np.ndarray]) -> dict[str, list[float]]:
    """Seconds (wall) per episode start, two ways: a fresh env (construct, reset, close: what the
    project's runners do per episode) and ``reset(seed)`` of an env that has just run ``steps`` (it
    rebuilds its world, so the seed's episode is the fresh env's bit for bit)."""
    fresh, used = [], []
    for i in range(repeats):
        t0 = time.perf_counter()
        env = OneLegEnv(config=cfg)
        env.reset(seed=i)
        fresh.append(time.perf_counter() - t0)
        for a in steps:
            env.step(a)
        t0 = time.perf_counter()
        env.reset(seed=i + 1)
        used.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        env.close()
        fresh[-1] += time.perf_counter() - t0
    return {"fresh": fresh, "used": used}


def calibration_steps_per_second(n: int = 2000) -> float:
    """REFERENCE's physics anchor (pybullet_data Panda + plane, 240 Hz, no control): ~27,000 steps/s."""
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
    ap.add_argument("--profiles", default="default,fast", help="comma-separated EnvConfig.physics names")
    args = ap.parse_args()

    rows = []
    for profile in args.profiles.split(","):
        base = EnvConfig(physics=profile)
        episodes = [_actions(base, args.steps, seed) for seed in range(3)]
        full = EnvConfig(physics=profile, image_size=args.image_size, cameras=names.CAMERAS, tactile=True)
        bare = EnvConfig(physics=profile, cameras=(), tactile=False)
        sub = f"{base.substeps}x{1e3 * base.timestep:.2f}ms"
        rows.append(
            (
                profile,
                sub,
                f"2 cams {args.image_size}px + tactile",
                TARGET_FULL,
                measure(full, args.steps, episodes),
            )
        )
        rows.append((profile, sub, "cameras + tactile off", TARGET_BARE, measure(bare, args.steps, episodes)))

    print("cmaskill_sim OneLeg-v0, one process; steps/s by CPU time of the process (wall in brackets)")
    print("split: ms of CPU per env step, from an instrumented pass over the seed-0 episode")
    head = (
        f"{'profile':8s} {'substeps':12s} {'observation':24s} {'steps/s':>8s} {'(wall)':>8s} {'target':>7s}"
    )
    print(head + f" {'ms/step':>8s} {'physics':>8s} {'render':>7s} {'tactile':>8s} {'python':>7s}")
    for profile, sub, obs, target, r in rows:
        ok = "ok" if r["rate"] >= target else "MISS"
        print(
            f"{profile:8s} {sub:12s} {obs:24s} {r['rate']:8.1f} {r['wall']:8.1f} {f'>={target:.0f}':>7s}"
            f" {1e3 / r['rate']:8.2f} {r['physics']:8.2f} {r['render']:7.2f} {r['tactile']:8.2f}"
            f" {r['python']:7.2f}  {ok}"
        )
    print(
        "episode start, ms wall (min / median of 7): fresh env (construct + reset + close) vs reset of a used env"
    )
    warm = _actions(EnvConfig(), 30, 0)  # a used env has run the first 30 steps of an expert episode
    configs = {
        "2 cams + tactile": EnvConfig(image_size=args.image_size),
        "no cameras": EnvConfig(cameras=(), tactile=False),
    }
    for label, cfg in configs.items():
        r = measure_reset(cfg, 7, warm)
        f, u = r["fresh"], r["used"]
        print(
            f"  {label:18s} fresh {1e3 * min(f):6.1f} / {1e3 * statistics.median(f):6.1f}   used"
            f" {1e3 * min(u):6.1f} / {1e3 * statistics.median(u):6.1f}   used/fresh (medians)"
            f" {statistics.median(u) / statistics.median(f):.2f}"
        )
    print("reference anchors (REFERENCE.md, this kind of machine):")
    print(f"  panda-gym PickAndPlace, 1 camera 96x96: {PANDA_GYM_ONE_CAMERA:8.1f} steps/s")
    print(f"  panda-gym PickAndPlace, no camera:      {PANDA_GYM_NO_CAMERA:8.1f} steps/s")
    print(
        f"  calibration, Panda + plane stepSimulation/s: {calibration_steps_per_second():8.0f} (REFERENCE ~27,000)"
    )


if __name__ == "__main__":
    main()
