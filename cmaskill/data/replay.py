"""`cmaskill replay`: restore a demo's recorded states in the simulator, render them to MP4, and check
that replaying the recorded actions from the first state reproduces the recorded trajectory."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.data import schema
from cmaskill.data.dataset import _json_attr, open_demo_file
from cmaskill_sim import names
from cmaskill_sim.errors import UserError

FRAME_SOURCES = ("render", "recorded")
DRIFT_TOLERANCE_M = 1e-3  # report the first step whose position error exceeds 1 mm


@dataclass
class ReplayConfig:
    """What to replay: ``demo`` index or name; ``out`` MP4 path (None: no video); ``frames`` "render"
    (restore each state and render it) or "recorded" (the stored camera images, no simulator);
    ``check_actions``: also step the recorded actions from state 0 and measure drift."""

    path: str
    demo: int | str = 0
    out: str | None = "demo.mp4"
    fps: int = names.CONTROL_HZ
    frames: str = "render"
    check_actions: bool = True
    scale: int = 2

    def __post_init__(self) -> None:
        if self.frames not in FRAME_SOURCES:
            raise UserError(f"frames must be one of {', '.join(FRAME_SOURCES)}, got {self.frames!r}")
        if self.fps < 1:
            raise UserError(f"fps must be >= 1, got {self.fps}")
        if self.out is not None and Path(self.out).is_dir():
            raise UserError(f"out {self.out} is a directory; give a file path such as demo.mp4")

    def demo_name(self) -> str:
        if isinstance(self.demo, int) or str(self.demo).isdigit():
            return schema.demo_name(int(self.demo))
        return str(self.demo)


def _env_kwargs(env_args: dict[str, Any]) -> dict[str, Any]:
    # the exact kwargs collect built the env with; fall back to the recorded env config
    coll = env_args.get("collection", {}) if isinstance(env_args, dict) else {}
    kw = coll.get("env_kwargs") or env_args.get("env_kwargs") or {}
    kw = {k: v for k, v in kw.items() if not k.startswith("fake_")}
    if "cameras" in kw:
        kw["cameras"] = tuple(kw["cameras"])
    return kw


def _positions(obs_parts: np.ndarray) -> np.ndarray:
    """(..., 35) parts poses -> (..., 5, 3) positions."""
    return obs_parts.reshape(*obs_parts.shape[:-1], len(names.PART_NAMES), 7)[..., :3]


def replay(cfg: ReplayConfig) -> dict[str, Any]:
    """Replay one demo (see ReplayConfig); returns a JSON-able report.

    Report: demo, steps, video, frames, state_restore_max_abs (|get_state() - recorded| after
    set_state, max over steps), and when checked ``action_replay``: max ee / parts position error (m)
    against the recorded obs, the first step over 1 mm, recorded and replayed success.
    """
    with open_demo_file(cfg.path) as f:
        data = f[schema.DATA]
        name = cfg.demo_name()
        if name not in data:
            have = schema.sorted_demo_names(data.keys())
            raise UserError(
                f"{cfg.path} has no {name} (demos: {have[0] if have else 'none'} .. {have[-1] if have else ''})"
            )
        grp = data[name]
        env_args = _json_attr(data.attrs.get(schema.ENV_ARGS, "{}"))
        need = [schema.ACTIONS] + ([schema.STATES] if (cfg.frames == "render" or cfg.check_actions) else [])
        if cfg.frames == "recorded":
            need += [f"{schema.OBS}/{c}" for c in names.CAMERAS if f"{schema.OBS}/{c}" in grp][:2] or [
                f"{schema.OBS}/{names.FRONT_RGB}"
            ]
        for key in need:
            if key not in grp:
                raise UserError(
                    f"{cfg.path}/{name} has no '{key}', which replay with frames={cfg.frames} needs"
                )
        actions = grp[schema.ACTIONS][()]
        states = grp[schema.STATES][()] if schema.STATES in grp else None
        prim = grp[schema.PRIMITIVE][()] if schema.PRIMITIVE in grp else None
        rec_obs = {
            k: grp[schema.OBS][k][()]
            for k in (names.PROPRIO, names.PARTS_POSES)
            if f"{schema.OBS}/{k}" in grp
        }
        rec_frames = (
            [grp[schema.OBS][c][()] for c in names.CAMERAS if f"{schema.OBS}/{c}" in grp]
            if cfg.frames == "recorded"
            else []
        )
        seed = int(grp.attrs.get(schema.DEMO_SEED, 0))
        rec_success = bool(grp.attrs.get(schema.DEMO_SUCCESS, True))
    n = int(actions.shape[0])
    prim_names = list(names.PRIMITIVES)
    report: dict[str, Any] = {"demo": name, "steps": n, "seed": seed, "config": asdict(cfg)}

    env = None
    if cfg.frames == "render" or cfg.check_actions:
        from cmaskill_sim.env import OneLegEnv

        env = OneLegEnv(**_env_kwargs(env_args))
        env.reset(seed=seed)  # builds the scene; every step below is set from the recorded state
    try:
        if cfg.out is not None:
            from cmaskill.video import VideoWriter

            restore_err = 0.0
            with VideoWriter(cfg.out, fps=cfg.fps, scale=cfg.scale, bar_slots=0) as video:
                for t in range(n):
                    label = (
                        prim_names[int(prim[t])]
                        if prim is not None and 0 <= int(prim[t]) < len(prim_names)
                        else ""
                    )
                    if cfg.frames == "render":
                        env.set_state(states[t])  # type: ignore[union-attr]
                        got = np.asarray(env.get_state(), dtype=np.float64)  # type: ignore[union-attr]
                        restore_err = max(restore_err, float(np.max(np.abs(got - states[t]))))
                        images = [np.asarray(env.render())]  # type: ignore[union-attr]
                    else:
                        images = [fr[t] for fr in rec_frames]
                    video.add(images, text=f"{name} t={t} {label}")
            report["video"] = os.fspath(cfg.out)
            report["frames"] = n
            if cfg.frames == "render":
                report["state_restore_max_abs"] = restore_err
        if cfg.check_actions:
            report["action_replay"] = _replay_actions(env, states, actions, rec_obs, rec_success)  # type: ignore[arg-type]
    finally:
        if env is not None:
            env.close()
    return report


def _replay_actions(
    env: Any, states: np.ndarray, actions: np.ndarray, rec_obs: dict[str, np.ndarray], rec_success: bool
) -> dict[str, Any]:
    """Set state 0, step every recorded action, compare positions with the recorded obs t+1."""
    env.set_state(states[0])
    ee_err = np.zeros(len(actions))
    parts_err = np.zeros(len(actions))
    success = False
    steps = 0
    for t, action in enumerate(actions):
        obs, _, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
        steps = t + 1
        success = success or bool(info.get("success", False))
        if t + 1 < len(actions):
            if names.PROPRIO in rec_obs:
                sl = names.PROPRIO_SLICES["ee_pos"]
                ee_err[t] = float(np.max(np.abs(obs[names.PROPRIO][sl] - rec_obs[names.PROPRIO][t + 1][sl])))
            if names.PARTS_POSES in rec_obs:
                parts_err[t] = float(
                    np.max(
                        np.abs(
                            _positions(obs[names.PARTS_POSES]) - _positions(rec_obs[names.PARTS_POSES][t + 1])
                        )
                    )
                )
        if terminated or truncated:
            break
    worst = np.maximum(ee_err, parts_err)
    over = np.flatnonzero(worst > DRIFT_TOLERANCE_M)
    return {
        "steps_replayed": steps,
        "ee_pos_max_err_m": float(ee_err.max()),
        "parts_pos_max_err_m": float(parts_err.max()),
        "first_step_over_1mm": int(over[0]) + 1 if over.size else None,
        "success_recorded": rec_success,
        "success_replayed": success,
    }
