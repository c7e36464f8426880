"""One recorded episode (what a worker returns and the writer stores) and the recorder that makes it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmaskill.episodes import Recorder, Step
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
    # what made the demo (schema.SOURCE_*); None: the collect source's name (``collect`` fills it in)
    source: str | None = None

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


class EpisodeRecorder(Recorder):
    """Records every step of an episode for an ``Episode``: for step t the observation t, the state t
    (``env.get_state()`` before the action), the policy's primitive label and ``deliberate`` flag, then
    action t -> reward t, done t (1 when the episode terminated at t)."""

    def start(self, env: Any, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        self.env = env
        self.frames: dict[str, list[np.ndarray]] = {k: [] for k in obs}
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.dones: list[int] = []
        self.labels: list[int] = []
        self.deliberate: list[bool] = []

    def before_action(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any], t: int) -> None:
        for key, value in obs.items():
            self.frames[key].append(np.asarray(value))
        self.states.append(np.asarray(self.env.get_state(), dtype=np.float64))

    def after_step(self, step: Step) -> None:
        self.actions.append(np.asarray(step.action, dtype=np.float32))
        self.labels.append(_PRIMITIVE_INDEX.get(step.primitive, -1))  # type: ignore[arg-type]
        self.deliberate.append(step.deliberate)
        self.rewards.append(float(step.reward))
        self.dones.append(int(step.terminated))

    def episode(
        self,
        success: bool,
        seed: int,
        info: dict[str, Any],
        start: int = 0,
        always_deliberate: bool = False,
    ) -> Episode:
        """The recorded steps from step ``start`` on as an Episode; ``deliberate`` is stored only when a
        step is marked (or always, with ``always_deliberate``)."""
        cut = slice(start, None)
        deliberate = np.asarray(self.deliberate, dtype=np.uint8)[cut]
        return Episode(
            obs={k: np.stack(v)[cut] for k, v in self.frames.items()},
            actions=np.stack(self.actions)[cut].astype(np.float32),
            rewards=np.asarray(self.rewards, dtype=np.float32)[cut],
            dones=np.asarray(self.dones, dtype=np.uint8)[cut],
            states=np.stack(self.states)[cut],
            primitive=np.asarray(self.labels, dtype=np.int64)[cut],
            success=success,
            seed=seed,
            info=info,
            deliberate=deliberate if always_deliberate or deliberate.any() else None,
        )


_PRIMITIVE_INDEX = {p: i for i, p in enumerate(names.PRIMITIVES)}
