"""One recorded episode (what a worker returns and the writer stores) and a fake episode source.

The fake source makes tiny random arrays with the real shapes and dtypes, deterministic in the seed, so
the data layer can be tested and benchmarked without the simulator.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmaskill_sim import names


@dataclass
class Episode:
    """Arrays of one episode, N steps; step t = (obs t, state t, action t -> reward t, done t).

    obs: {key: (N, ...)} images uint8 (N, H, W, 3), low-dim float32 (N, D).
    actions (N, 10) float32 absolute ee targets; rewards (N,) float32; dones (N,) uint8;
    states (N, S) float64 (env.get_state() before action t); primitive (N,) int64 expert labels.
    """

    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    states: np.ndarray
    primitive: np.ndarray
    success: bool
    seed: int
    info: dict[str, Any] = field(default_factory=dict)  # JSON-able extras (e.g. final stage)
    # (N,) uint8, 1 on the steps of a deliberate mistake (collect --recovery); None = none in the episode
    deliberate: np.ndarray | None = None
    cpu_s: float = 0.0  # CPU seconds the source spent (for the summary; never written to the file)

    @property
    def num_samples(self) -> int:
        return int(self.actions.shape[0])

    def validate(self) -> None:
        """Raise ValueError if the arrays disagree in length, shape or dtype (a bug in the source)."""
        n = self.num_samples
        if n < 1:
            raise ValueError("episode has no steps")
        expect = {
            "actions": (self.actions, (n, names.ACTION_DIM)),
            "rewards": (self.rewards, (n,)),
            "dones": (self.dones, (n,)),
            "primitive": (self.primitive, (n,)),
        }
        if self.deliberate is not None:
            expect["deliberate"] = (self.deliberate, (n,))
        for key, (arr, shape) in expect.items():
            if arr.shape != shape:
                raise ValueError(f"episode {key} has shape {arr.shape}, expected {shape}")
        if self.states.ndim != 2 or self.states.shape[0] != n:
            raise ValueError(f"episode states has shape {self.states.shape}, expected ({n}, S)")
        if not self.obs:
            raise ValueError("episode has no observations")
        for key, arr in self.obs.items():
            if arr.shape[0] != n:
                raise ValueError(f"episode obs[{key!r}] has {arr.shape[0]} steps, expected {n}")
            if key in names.CAMERAS and (arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3):
                raise ValueError(
                    f"episode obs[{key!r}] must be uint8 (N, H, W, 3), got {arr.dtype} {arr.shape}"
                )


def fake_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "live"
) -> Episode:
    """A deterministic random episode with the real shapes (no simulator).

    env_kwargs: ``image_size``, ``cameras``, optional ``fake_steps`` (default 20-40 by seed),
    ``fake_fail_every`` (every k-th seed fails), ``fake_delay`` (seconds of sleep, to mimic work),
    ``fake_raise_at`` (this seed raises RuntimeError), ``fake_exit_at`` (this seed kills its process). ``images`` is accepted for
    the source signature and ignored (images are always made).
    """
    if env_kwargs.get("fake_raise_at") is not None and seed == int(env_kwargs["fake_raise_at"]):
        raise RuntimeError(f"fake episode source: seed {seed} fails on purpose")
    if env_kwargs.get("fake_exit_at") is not None and seed == int(env_kwargs["fake_exit_at"]):
        os._exit(3)  # a worker dying hard, as a simulator segfault would
    rng = np.random.default_rng(seed)
    n = int(env_kwargs.get("fake_steps") or rng.integers(20, 41))
    size = int(env_kwargs.get("image_size", 96))
    obs: dict[str, np.ndarray] = {}
    for cam in env_kwargs.get("cameras", names.CAMERAS):
        # smooth-ish images (a gradient plus noise) so compression behaves a bit like renders
        base = np.linspace(0, 200, size, dtype=np.float32)[None, :, None, None]
        noise = rng.integers(0, 40, size=(n, size, size, 3))
        obs[cam] = np.clip(base + noise, 0, 255).astype(np.uint8)
    obs[names.PROPRIO] = rng.standard_normal((n, names.PROPRIO_DIM)).astype(np.float32)
    if env_kwargs.get("tactile", True):
        obs[names.TACTILE] = rng.random((n, names.TACTILE_DIM)).astype(np.float32)
    obs[names.PARTS_POSES] = rng.standard_normal((n, names.PARTS_POSES_DIM)).astype(np.float32)
    # labels: non-decreasing through the six primitives, like the expert's phases
    cuts = np.sort(rng.integers(0, n, size=len(names.PRIMITIVES) - 1))
    primitive = np.searchsorted(cuts, np.arange(n), side="right").astype(np.int64)
    fail_every = int(env_kwargs.get("fake_fail_every") or 0)
    success = not (fail_every and seed % fail_every == 0)
    rewards = np.zeros(n, dtype=np.float32)
    dones = np.zeros(n, dtype=np.uint8)
    if success:
        rewards[-1] = 1.0
        dones[-1] = 1
    delay = float(env_kwargs.get("fake_delay") or 0.0)
    if delay:
        time.sleep(delay)
    return Episode(
        obs=obs,
        actions=rng.standard_normal((n, names.ACTION_DIM)).astype(np.float32),
        rewards=rewards,
        dones=dones,
        states=rng.standard_normal((n, 12)),
        primitive=primitive,
        success=success,
        seed=seed,
        info={"noise": expert_kwargs.get("noise")},
    )
