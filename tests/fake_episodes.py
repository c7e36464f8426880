"""The fake episode source's episodes: random arrays with the real shapes and dtypes, deterministic in
the seed, so the data layer is tested without the simulator. (A module of its own, light to import:
collect's worker processes import it to run an episode.)

Its knobs come in the collect config's ``env_options`` (they reach the source as env kwargs):
``fake_steps`` (default 20-40 by seed), ``fake_fail_every`` (every k-th seed fails), ``fake_delay``
(seconds of sleep, to mimic work), ``fake_raise_at`` (this seed raises RuntimeError), ``fake_exit_at``
(this seed kills its worker process, as a simulator segfault would).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from cmaskill.data.episode import Episode
from cmaskill_sim import names


def fake_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "live"
) -> Episode:
    """A deterministic random episode with the real shapes (no simulator); ``images`` is ignored
    (images are always made)."""
    if env_kwargs.get("fake_raise_at") is not None and seed == int(env_kwargs["fake_raise_at"]):
        raise RuntimeError(f"fake episode source: seed {seed} fails on purpose")
    if env_kwargs.get("fake_exit_at") is not None and seed == int(env_kwargs["fake_exit_at"]):
        # a worker dying hard, as a simulator segfault would, after the earlier seeds' results have had
        # time to reach the parent (else on a loaded machine it may die before any is committed)
        time.sleep(1.0)
        os._exit(3)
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
