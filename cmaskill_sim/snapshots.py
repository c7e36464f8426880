"""Save what the cameras see at the task's milestones (for looking at the sim, and for the docs).

``python -m cmaskill_sim.snapshots docs/frames/sim --seed 3 --image-size 192`` runs the scripted expert
once and writes ``<stage>.png`` (front | wrist side by side) at reset and the first time each stage in
names.STAGES is reached.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v3 as iio

from cmaskill_sim import names
from cmaskill_sim.env import OneLegEnv


def save_stage_frames(
    out_dir: str | Path, seed: int = 3, randomness: str = "low", image_size: int = 192
) -> dict:
    """Run one expert episode; write a PNG per milestone; return {stage: step} of what was saved."""
    from cmaskill_sim.expert import ScriptedExpert  # the expert is a separate module with its own owner

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = OneLegEnv(randomness=randomness, image_size=image_size, cameras=(), tactile=True)
    saved: dict[str, int] = {}
    try:
        obs, info = env.reset(seed=seed)
        expert = ScriptedExpert(seed=seed)
        expert.reset(obs)
        iio.imwrite(out / "0_reset.png", env.render())
        saved["reset"] = 0
        seen = info["stage_index"]
        for t in range(env.config.max_steps):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if info["stage_index"] > seen:
                seen = info["stage_index"]
                iio.imwrite(out / f"{seen}_{info['stage']}.png", env.render())
                saved[info["stage"]] = t + 1
            if terminated or truncated:
                break
    finally:
        env.close()
    return saved


def main() -> None:
    ap = argparse.ArgumentParser(description="save front|wrist frames at the task's milestones")
    ap.add_argument("out_dir")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--randomness", default="low", choices=names.RANDOMNESS_LEVELS)
    ap.add_argument("--image-size", type=int, default=192)
    args = ap.parse_args()
    saved = save_stage_frames(args.out_dir, args.seed, args.randomness, args.image_size)
    print(saved)


if __name__ == "__main__":
    main()
