"""`cmaskill replay`: restore a demo's recorded states in the simulator, render them to MP4, and check
that replaying the recorded actions reproduces the recorded trajectory (how far it drifts).

Two open-loop checks: from ``reset(seed)`` (the sim is deterministic, so a demo collected with that seed
should replay exactly) and from ``set_state(states[0])`` (restoring does not include contact warm-start
caches, so small solver-level differences can grow through contacts).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.data import schema
from cmaskill.data.files import json_attr, open_demo_file
from cmaskill.data.provenance import env_kwargs_from_args, sim_code_version
from cmaskill.episodes import Recorder, Step, episode_env, run_episode
from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill.video import VideoWriter
from cmaskill_sim import names

FRAME_SOURCES = ("render", "recorded")
DRIFT_TOLERANCE_M = 1e-3  # report the first step whose position error exceeds 1 mm


@dataclass
class ReplayConfig:
    """What to replay (``out`` None: no video; ``scale``: nearest-neighbour upscaling of the frames)."""

    path: str = helped(help="HDF5 demo file.")
    demo: int | str = helped(0, help="Demo index or name (3 or demo_3).")
    out: str | None = helped("demo.mp4", help="MP4 to write.")
    fps: int = helped(names.CONTROL_HZ, help="Video frame rate.")
    frames: str = helped(
        "render", help="render: restore each state and render it; recorded: stored images (no simulator)."
    )
    check_actions: bool = helped(
        True, help="Also replay the actions open loop (from reset(seed) and from state 0) and report drift."
    )
    scale: int = 2

    def __post_init__(self) -> None:
        if self.frames not in FRAME_SOURCES:
            raise UserError(f"frames must be one of {', '.join(FRAME_SOURCES)}, got {self.frames!r}")
        if self.fps < 1:
            raise UserError(f"fps must be >= 1, got {self.fps}")
        if self.scale < 1:
            raise UserError(f"scale must be >= 1, got {self.scale}")
        if self.out is not None and Path(self.out).is_dir():
            raise UserError(f"out {self.out} is a directory; give a file path such as demo.mp4")

    def demo_name(self) -> str:
        if isinstance(self.demo, int) or str(self.demo).isdigit():
            return schema.demo_name(int(self.demo))
        return str(self.demo)


def _positions(parts_poses: np.ndarray) -> np.ndarray:
    """(..., 35) parts poses -> (..., 5, 3) positions."""
    return parts_poses.reshape(*parts_poses.shape[:-1], len(names.PART_NAMES), 7)[..., :3]


def position_errors(obs: dict[str, np.ndarray], rec: dict[str, np.ndarray], t: int) -> tuple[float, float]:
    """(ee, parts) max-abs position error in metres of ``obs`` against recorded step ``t``."""
    ee = parts = 0.0
    if names.PROPRIO in rec:
        sl = names.PROPRIO_SLICES["ee_pos"]
        ee = float(np.max(np.abs(obs[names.PROPRIO][sl] - rec[names.PROPRIO][t][sl])))
    if names.PARTS_POSES in rec:
        parts = float(
            np.max(np.abs(_positions(obs[names.PARTS_POSES]) - _positions(rec[names.PARTS_POSES][t])))
        )
    return ee, parts


def replay(cfg: ReplayConfig) -> dict[str, Any]:
    """Replay one demo (see ReplayConfig); returns a JSON-able report.

    Report: demo, steps, seed, video, frames; with frames="render" ``state_restore_max_abs``
    (max |get_state() - recorded| right after set_state); with check_actions ``from_seed`` and
    ``from_state``: max ee / parts position error (m) against the recorded obs, the first step over 1 mm,
    recorded and replayed success.
    """
    with open_demo_file(cfg.path) as f:
        data = f[schema.DATA]
        name = cfg.demo_name()
        if name not in data:
            have = schema.sorted_demo_names(data.keys())
            span = f"{have[0]} .. {have[-1]}" if have else "none"
            raise UserError(f"{cfg.path} has no {name} (demos: {span}); pass --demo with one of them")
        grp = data[name]
        cams = [c for c in names.CAMERAS if f"{schema.OBS}/{c}" in grp]
        need = [schema.ACTIONS]
        if cfg.frames == "render" or cfg.check_actions:
            need.append(schema.STATES)
        for key in need:
            if key not in grp:
                raise UserError(
                    f"{cfg.path}/{name} has no '{key}', which replay needs (try --frames recorded --no-check-actions)"
                )
        if cfg.frames == "recorded" and cfg.out is not None and not cams:
            raise UserError(f"{cfg.path}/{name} has no camera images; use --frames render")
        env_args = json_attr(data.attrs.get(schema.ENV_ARGS, "{}"))
        actions = grp[schema.ACTIONS][()]
        states = grp[schema.STATES][()] if schema.STATES in grp else None
        prim = grp[schema.PRIMITIVE][()] if schema.PRIMITIVE in grp else None
        rec = {
            k: grp[schema.OBS][k][()]
            for k in (names.PROPRIO, names.PARTS_POSES)
            if f"{schema.OBS}/{k}" in grp
        }
        rec_frames = [grp[schema.OBS][c][()] for c in cams] if cfg.frames == "recorded" and cfg.out else []
        seed = int(grp.attrs[schema.DEMO_SEED]) if schema.DEMO_SEED in grp.attrs else None
        rec_success = bool(grp.attrs.get(schema.DEMO_SUCCESS, True))
        # a takeover demo (collect --takeover) starts mid-episode: only the replay from its first state applies
        info = json_attr(grp.attrs.get("info", "{}"))
        taken_over = isinstance(info, dict) and isinstance(info.get("takeover"), dict)
    n = int(actions.shape[0])
    report: dict[str, Any] = {"demo": name, "steps": n, "seed": seed, "config": asdict(cfg)}
    recorded_code = (
        (env_args.get("collection") or {}).get("code_version") if isinstance(env_args, dict) else None
    )
    if cfg.frames == "recorded" and not cfg.check_actions:  # no simulator needed
        if cfg.out is not None:
            report.update(_write_video(cfg, None, states, prim, rec_frames, name, n))
        return report
    # demos replay exactly only under the simulator code that recorded them
    report["code_version_recorded"] = recorded_code
    report["code_version_now"] = sim_code_version()
    report["code_matches"] = recorded_code == report["code_version_now"]
    with episode_env(env_kwargs_from_args(env_args)) as env:
        env.reset(seed=seed)  # builds the scene; the states below overwrite it
        if cfg.out is not None:
            report.update(_write_video(cfg, env, states, prim, rec_frames, name, n))
        if cfg.check_actions:
            assert states is not None
            if seed is not None and not taken_over:
                report["from_seed"] = _drift(env, seed, actions, rec, rec_success)
            env.set_state(states[0])
            report["from_state"] = _drift(env, None, actions, rec, rec_success)
    return report


def _write_video(
    cfg: ReplayConfig,
    env: Any,
    states: np.ndarray | None,
    prim: np.ndarray | None,
    rec_frames: list[np.ndarray],
    name: str,
    n: int,
) -> dict[str, Any]:
    out: dict[str, Any] = {"video": os.fspath(cfg.out), "frames": n}
    restore_err = 0.0
    with VideoWriter(cfg.out, fps=cfg.fps, scale=cfg.scale, bar_slots=0) as video:  # type: ignore[arg-type]
        for t in range(n):
            label = ""
            if prim is not None and 0 <= int(prim[t]) < len(names.PRIMITIVES):
                label = names.PRIMITIVES[int(prim[t])]
            if cfg.frames == "render":
                env.set_state(states[t])  # type: ignore[index]
                got = np.asarray(env.get_state(), dtype=np.float64)
                restore_err = max(restore_err, float(np.max(np.abs(got - states[t]))))  # type: ignore[index]
                images = [np.asarray(env.render())]
            else:
                images = [fr[t] for fr in rec_frames]
            video.add(images, text=f"{name} t={t} {label}")
    if cfg.frames == "render":
        out["state_restore_max_abs"] = restore_err
    return out


class _RecordedActions:
    """A policy that plays a demo's recorded actions back, open loop."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = actions
        self.t = 0

    def reset(self) -> None:
        self.t = 0

    def select_action(self, obs: Any) -> np.ndarray:
        action = np.asarray(self.actions[self.t], dtype=np.float32)
        self.t += 1
        return action


class _Drift(Recorder):
    """Position error of each replayed step against the recorded observation of the next step."""

    def __init__(self, rec: dict[str, np.ndarray], n: int) -> None:
        self.rec, self.n = rec, n
        self.ee_err, self.parts_err = np.zeros(n), np.zeros(n)

    def after_step(self, step: Step) -> str | None:
        if step.t < self.n:
            self.ee_err[step.t - 1], self.parts_err[step.t - 1] = position_errors(step.obs, self.rec, step.t)
            return None
        return "every recorded action replayed"


def _drift(
    env: Any, seed: int | None, actions: np.ndarray, rec: dict[str, np.ndarray], rec_success: bool
) -> dict[str, Any]:
    """Step every recorded action from ``reset(seed)`` (``seed`` None: from the env's current state) and
    compare with the recorded obs t+1."""
    drift = _Drift(rec, len(actions))
    result = run_episode(env, _RecordedActions(actions), seed, [drift], max_steps=len(actions))
    over = np.flatnonzero(np.maximum(drift.ee_err, drift.parts_err) > DRIFT_TOLERANCE_M)
    return {
        "steps_replayed": result.steps,
        "ee_pos_max_err_m": float(drift.ee_err.max()),
        "parts_pos_max_err_m": float(drift.parts_err.max()),
        "first_step_over_1mm": int(over[0]) + 1 if over.size else None,
        "success_recorded": rec_success,
        "success_replayed": result.success,
    }
