"""Simulator speed: env steps per second on one core, per physics profile (EnvConfig.physics), with both
cameras (96x96) + tactile and with cameras and tactile off, where a step's time goes, and what starting an
episode costs.

Run: ``python benchmarks/bench_sim.py [--repeats 5] [--steps 300] [--profiles default,fast]``. Not a
test.
The env replays the scripted expert's actions of seeds 0, 1, 2 (pushing, grasping, inserting, screwing:
the contact-heavy work of a real collection), recorded under the same profile.

Every figure is CPU time of this process (time.process_time), printed with its ratio to a reference
measured in the same run, repeat by repeat, as best and median over ``--repeats`` (the repeats of all
configurations interleaved): on a shared machine the raw figures move with the load, the ratios less.
- Physics reference ``ref_phys``: pybullet_data's Panda on a plane (the REFERENCE.md anchor, ~27,000
  stepSimulation/s on an idle machine of this kind), 24 stepSimulation calls of 1/240 s = one control
  step of the default profile. Env rates are printed as ``x ref`` = env steps/s over ref_phys steps/s.
- Render reference ``ref_rend``: one TinyRenderer image of pybullet_data's plane and cube at the
  benchmark's image size (REFERENCE.md: a plane and a box alone ~430 frames/s at 96x96). Render ms per
  env step are printed in units of it (two cameras that cost the reference each = 2.0).
- The split (ms per step) comes from one instrumented pass over the seed-0 episode, its ratios from
  references measured just before it: physics =
  stepSimulation; render = the enabled cameras (TinyRenderer + frustum culling + background); tactile =
  the tactile read; python = the rest of env.step (IK, screw coupling, task checks, observation
  assembly). The timers add a little to the instrumented total.
Expert success under a profile: ``cmaskill rollout --policy expert --episodes 100 --seed 0 --randomness
low --no-cameras --workers 2 --env-options '{"physics": "fast"}'`` (and ``--randomness med``).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
import pybullet_data
from pybullet_utils import bullet_client

from cmaskill_sim import bullet, names, sensors
from cmaskill_sim.env import PHYSICS_PROFILES, EnvConfig, OneLegEnv

TARGET_FULL, TARGET_BARE = 150.0, 400.0  # env steps/s: both cameras + tactile, and bare
REF_SUBSTEPS = 24


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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


class References:
    """The same-run references: a Panda + plane physics client, and a plane + cube client to render."""

    def __init__(self, image_size: int) -> None:
        with bullet.native_stdout_muted():
            self.c = bullet_client.BulletClient(connection_mode=p.DIRECT)
        self.c.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.c.setTimeStep(1.0 / 240.0)
        self.c.setGravity(0, 0, -9.81)
        self.c.loadURDF("plane.urdf")
        self.c.loadURDF("franka_panda/panda.urdf", useFixedBase=True)
        with bullet.native_stdout_muted():
            self.r = bullet_client.BulletClient(connection_mode=p.DIRECT)
        self.r.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.r.loadURDF("plane.urdf")
        self.r.loadURDF("cube.urdf", [0.5, 0.0, 0.5])
        self.size = image_size
        self.view = self.r.computeViewMatrix([2.0, 0.0, 1.5], [0.5, 0.0, 0.3], [0.0, 0.0, 1.0])
        self.proj = self.r.computeProjectionMatrixFOV(45.0, 1.0, 0.02, 10.0)

    def physics_ms(self, steps: int = 40) -> float:
        """CPU ms of one reference control step (REF_SUBSTEPS stepSimulation calls)."""
        t0 = time.process_time()
        for _ in range(steps * REF_SUBSTEPS):
            self.c.stepSimulation()
        return 1e3 * (time.process_time() - t0) / steps

    def render_ms(self, frames: int = 30) -> float:
        t0 = time.process_time()
        for _ in range(frames):
            self.r.getCameraImage(
                self.size, self.size, self.view, self.proj, shadow=0, renderer=p.ER_TINY_RENDERER
            )
        return 1e3 * (time.process_time() - t0) / frames

    def close(self) -> None:
        self.c.disconnect()
        self.r.disconnect()


def run_steps(cfg: EnvConfig, episodes: list[list[np.ndarray]]) -> float:
    """CPU ms per env step over the episodes (each from its own seed's reset) in one env."""
    env = OneLegEnv(config=cfg)
    try:
        cpu, n = 0.0, 0
        for seed, acts in enumerate(episodes):
            env.reset(seed=seed)
            t0 = time.process_time()
            for a in acts:
                env.step(a)
            cpu += time.process_time() - t0
            n += len(acts)
        return 1e3 * cpu / n
    finally:
        env.close()


@contextmanager
def _timers() -> Iterator[dict[str, float]]:
    """Accumulate CPU seconds spent in stepSimulation, camera renders and tactile reads (the methods
    are wrapped on their classes, so worlds rebuilt by reset are timed too)."""
    acc = {"physics": 0.0, "render": 0.0, "tactile": 0.0}
    patched = [(bullet.BulletSim, "step", "physics"), (sensors.Camera, "render", "render")]
    patched.append((sensors.Tactile, "read", "tactile"))
    originals = [(cls, name, getattr(cls, name)) for cls, name, _ in patched]

    def wrap(fn: Callable[..., Any], key: str) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[key] += time.process_time() - t

        return timed

    for (cls, name, key), (_, _, fn) in zip(patched, originals, strict=True):
        setattr(cls, name, wrap(fn, key))
    try:
        yield acc
    finally:
        for cls, name, fn in originals:
            setattr(cls, name, fn)


def split_ms(cfg: EnvConfig, acts: list[np.ndarray]) -> dict[str, float]:
    """ms per step in physics / render / tactile / python, from one instrumented episode (seed 0)."""
    env = OneLegEnv(config=cfg)
    try:
        with _timers() as acc:
            env.reset(seed=0)
            for key in acc:
                acc[key] = 0.0
            t0 = time.process_time()
            for a in acts:
                env.step(a)
            total = time.process_time() - t0
            out = {key: 1e3 * v / len(acts) for key, v in acc.items()}
        out["python"] = 1e3 * total / len(acts) - sum(out.values())
        return out
    finally:
        env.close()


def reset_ms(cfg: EnvConfig, warm: list[np.ndarray]) -> tuple[float, float]:
    """Wall ms of one episode start two ways: a fresh env (construct, reset, close: what the project's
    runners do per episode) and ``reset(seed)`` of an env that has just run ``warm`` (it rebuilds its
    world, so the seed's episode is the fresh env's bit for bit)."""
    t0 = time.perf_counter()
    env = OneLegEnv(config=cfg)
    env.reset(seed=0)
    fresh = time.perf_counter() - t0
    for a in warm:
        env.step(a)
    t0 = time.perf_counter()
    env.reset(seed=1)
    used = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.close()
    fresh += time.perf_counter() - t0
    return 1e3 * fresh, 1e3 * used


def _mm(values: list[float], fmt: str = "{:.2f}") -> str:
    return f"{fmt.format(min(values))} / {fmt.format(statistics.median(values))}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed passes per configuration")
    ap.add_argument("--steps", type=int, default=300, help="at most this many steps of each expert episode")
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument(
        "--profiles", default=",".join(PHYSICS_PROFILES), help="comma-separated EnvConfig.physics"
    )
    args = ap.parse_args()

    refs = References(args.image_size)
    configs: list[tuple[str, str, EnvConfig, float, list[list[np.ndarray]]]] = []
    for profile in args.profiles.split(","):
        base = EnvConfig(physics=profile)
        episodes = [_actions(base, args.steps, seed) for seed in range(3)]
        full = EnvConfig(physics=profile, image_size=args.image_size, cameras=names.CAMERAS, tactile=True)
        bare = EnvConfig(physics=profile, cameras=(), tactile=False)
        configs.append((profile, f"2 cams {args.image_size}px + tactile", full, TARGET_FULL, episodes))
        configs.append((profile, "cameras + tactile off", bare, TARGET_BARE, episodes))

    ref_phys: list[float] = []
    ref_rend: list[float] = []
    ms: dict[int, list[float]] = {i: [] for i in range(len(configs))}
    ratio: dict[int, list[float]] = {i: [] for i in range(len(configs))}
    for _ in range(args.repeats):  # interleaved, so each repeat's ratios share its load
        ref_phys.append(refs.physics_ms())
        ref_rend.append(refs.render_ms())
        for i, (_, _, cfg, _, episodes) in enumerate(configs):
            ms[i].append(run_steps(cfg, episodes))
            ratio[i].append(ref_phys[-1] / ms[i][-1])  # env steps/s over reference steps/s
    splits = []
    for _, _, cfg, _, episodes in configs:  # each instrumented pass with references taken just before it
        splits.append((split_ms(cfg, episodes[0]), refs.physics_ms(), refs.render_ms()))

    print(f"cmaskill_sim OneLeg-v0, one process, CPU: {cpu_name()}")
    print(
        f"figures: best / median over {args.repeats} repeats, CPU time of the process; target met (ok) by the"
        " best repeat, the least disturbed by other load"
    )
    print(
        f"ref_phys (Panda + plane, {REF_SUBSTEPS} x stepSimulation at 1/240 s): {_mm(ref_phys)} ms per step"
        f" (best = {1e3 / min(ref_phys):.0f} steps/s)"
    )
    print(
        f"ref_rend (plane + cube, TinyRenderer {args.image_size}x{args.image_size}): {_mm(ref_rend)} ms per image"
    )
    print(
        f"{'profile':8s} {'observation':24s} {'steps/s (best / med)':>20s} {'x ref_phys':>13s} {'target':>7s}"
        f"   split ms/step: physics (x ref_phys) | render (x ref_rend) | tactile | python"
    )
    for i, (profile, label, _, target, _) in enumerate(configs):
        rates = [1e3 / v for v in ms[i]]
        s, rp, rr = splits[i]
        ok = "ok" if max(rates) >= target else "MISS"
        print(
            f"{profile:8s} {label:24s} {max(rates):9.1f} / {statistics.median(rates):6.1f}"
            f" {max(ratio[i]):6.3f}/{statistics.median(ratio[i]):5.3f} {f'>={target:.0f}':>7s} {ok:4s}"
            f"  {s['physics']:5.2f} ({s['physics'] / rp:4.2f}) | {s['render']:5.2f} ({s['render'] / rr:4.2f})"
            f" | {s['tactile']:4.2f} | {s['python']:4.2f}"
        )

    print(
        "episode start, wall ms (min / median of 5): fresh env (construct + reset + close) | reset of a used env"
    )
    warm = _actions(EnvConfig(), 30, 0)  # a used env has run the first 30 steps of an expert episode
    for label, cfg in (
        ("2 cams + tactile", EnvConfig(image_size=args.image_size)),
        ("no cameras", EnvConfig(cameras=(), tactile=False)),
    ):
        fresh, used = zip(*(reset_ms(cfg, warm) for _ in range(5)), strict=True)
        print(
            f"  {label:18s} fresh {_mm(list(fresh), '{:.1f}')} | used {_mm(list(used), '{:.1f}')}"
            f"   used / fresh (medians) {statistics.median(used) / statistics.median(fresh):.2f}"
        )
    refs.close()


if __name__ == "__main__":
    main()
