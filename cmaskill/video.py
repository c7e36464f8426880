"""MP4 videos of rollouts: camera images side by side, a text line, and optional attention bars.

Frames are composed with OpenCV and encoded with imageio-ffmpeg (H.264, yuv420p). The 96x96 camera
images are upscaled with nearest-neighbour so the overlay text stays readable.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from cmaskill.episodes import ExpertPolicy, Recorder, Step, episode_env, run_episode
from cmaskill_sim import names

# One colour per modality (RGB) so the bars read the same in every video.
_MODALITY_COLOURS: dict[str, tuple[int, int, int]] = {
    names.FRONT_RGB: (230, 120, 40),
    names.WRIST_RGB: (240, 200, 40),
    names.PROPRIO: (60, 170, 230),
    names.TACTILE: (200, 80, 200),
}
_TEXT_ROW = 22  # pixels per overlay row (font scale 0.5 is ~12 px tall)
_BAR_ROW = 16


def _even(n: int) -> int:
    # yuv420p needs even width and height
    return n + (n % 2)


def compose_frame(
    images: Sequence[np.ndarray],
    text: str = "",
    weights: Mapping[str, float] | None = None,
    scale: int = 3,
    bar_slots: int | None = None,
) -> np.ndarray:
    """One video frame: ``images`` (each uint8 HxWx3) side by side, upscaled by ``scale``, above a
    strip with ``text`` and, when ``weights`` ({modality: weight in [0, 1]}) is given, one
    horizontal bar per modality. ``bar_slots`` reserves room for that many bars whatever ``weights``
    holds (frames of one video must share a size). Returns uint8 (H', W', 3) with even sides."""
    if not images:
        raise ValueError("compose_frame needs at least one image")
    height = max(img.shape[0] for img in images)
    tiles = []
    for img in images:
        img = np.asarray(img, dtype=np.uint8)
        if img.shape[0] != height:  # pad shorter images at the bottom
            pad = np.zeros((height - img.shape[0], img.shape[1], 3), np.uint8)
            img = np.concatenate([img, pad], axis=0)
        tiles.append(img)
    top = np.concatenate(tiles, axis=1)
    if scale != 1:
        top = cv2.resize(top, (top.shape[1] * scale, top.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    n_bars = len(weights) if weights else 0
    if bar_slots is not None:
        if n_bars > bar_slots:
            raise ValueError(f"{n_bars} attention bars do not fit in bar_slots={bar_slots}")
        n_bars = bar_slots
    strip_h = _TEXT_ROW + n_bars * _BAR_ROW + 4
    width = _even(top.shape[1])
    frame = np.zeros((_even(top.shape[0] + strip_h), width, 3), np.uint8)
    frame[: top.shape[0], : top.shape[1]] = top
    y0 = top.shape[0]
    if text:
        cv2.putText(frame, text, (4, y0 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    if weights:
        label_w = min(80, width // 3)
        bar_max = max(width - label_w - 44, 10)
        for i, (modality, value) in enumerate(weights.items()):
            y = y0 + _TEXT_ROW + i * _BAR_ROW
            value = float(np.clip(value, 0.0, 1.0))
            colour = _MODALITY_COLOURS.get(modality, (180, 180, 180))
            cv2.putText(frame, modality, (4, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
            x1 = label_w + int(round(value * bar_max))
            cv2.rectangle(frame, (label_w, y + 2), (max(x1, label_w + 1), y + 12), colour, thickness=-1)
            cv2.putText(
                frame,
                f"{value:.2f}",
                (label_w + bar_max + 4, y + 11),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
    return frame


class VideoWriter:
    """Write composed frames to an MP4 file; use as a context manager.

    ``add(images, text, weights)`` composes one frame (see ``compose_frame``). All frames of a file must
    have the same size: pass the same cameras every frame; room for ``bar_slots`` attention bars is
    always reserved (default: one per modality), so frames with and without weights can mix.
    """

    def __init__(
        self, path: str | Path, fps: int = 10, scale: int = 3, bar_slots: int = len(names.MODALITIES)
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.scale = scale
        self.bar_slots = bar_slots
        self.frames = 0
        self._writer = _imageio().get_writer(
            str(self.path),
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=1,  # sides are already even; never let imageio resize
            quality=7,
        )

    def add(
        self,
        images: Sequence[np.ndarray],
        text: str = "",
        weights: Mapping[str, float] | None = None,
    ) -> None:
        """Append one frame built from ``images`` (uint8 HxWx3 each), ``text`` and optional ``weights``."""
        self._writer.append_data(compose_frame(images, text, weights, self.scale, self.bar_slots))
        self.frames += 1

    def close(self) -> None:
        """Finish the file (safe to call twice)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def camera_images(obs: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """The camera images present in ``obs``, in names.CAMERAS order (front, then wrist)."""
    return [np.asarray(obs[key]) for key in names.CAMERAS if key in obs]


def _imageio() -> Any:
    """``imageio.v2``, imported on first use."""
    import imageio.v2 as imageio  # slow to import: only what writes images pays for it

    return imageio


# Moments of an expert episode worth a still: (file stem, test on the step's info; first match wins).
_STILL_MOMENTS: tuple[tuple[str, str], ...] = (
    ("1_reset", "start"),
    ("2_leg_grasp", "leg_grasped"),
    ("3_insertion", "leg_in_sleeve"),
    ("4_success", "assembled"),
)


class _Stills(Recorder):
    """Writes a still of each moment in ``_STILL_MOMENTS`` the first time the episode reaches its stage
    (the furthest stage can jump two stages in one step: every still due is written), and stops the
    episode once all are written."""

    def __init__(self, out: Path, seed: int, scale: int) -> None:
        self.out, self.seed, self.scale = out, seed, scale
        self.pending = list(_STILL_MOMENTS)
        self.written: list[Path] = []

    def _due(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any], step: int, primitive: str) -> None:
        while self.pending and names.STAGES.index(info["stage"]) >= names.STAGES.index(self.pending[0][1]):
            stem, _ = self.pending.pop(0)
            text = f"seed {self.seed}  step {step}  {primitive}  [{info['stage']}]"
            path = self.out / f"{stem}.png"
            _imageio().imwrite(path, compose_frame(camera_images(obs), text, scale=self.scale))
            self.written.append(path)

    def start(self, env: Any, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        self._due(obs, info, 0, "reset")

    def before_action(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any], t: int) -> str | None:
        return None if self.pending else "every still written"

    def after_step(self, step: Step) -> None:
        self._due(step.obs, step.info, step.t, step.primitive or "")


def save_expert_stills(
    out_dir: str | Path, seed: int = 0, randomness: str = "low", image_size: int = 96, scale: int = 3
) -> list[Path]:
    """Run the scripted expert once and save front | wrist PNGs at reset, at the leg grasp, at the
    insertion (stud engaged in the sleeve) and at success, upscaled ``scale`` times with the step and
    primitive written below. Returns the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stills = _Stills(out, seed, scale)
    with episode_env({"randomness": randomness, "image_size": image_size, "cameras": names.CAMERAS}) as env:
        run_episode(env, ExpertPolicy(), seed, [stills])
    return stills.written
