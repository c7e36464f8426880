"""`cmaskill reproduce`: the whole study in one command (collect -> ... -> report)."""

from __future__ import annotations

from cli.app import app, option
from cmaskill.study import StudyConfig
from cmaskill.study import reproduce as run_study


@app.command()
def reproduce(
    budget: str = option(StudyConfig, "budget"),
    out: str = option(StudyConfig, "out"),
    resume: bool = option(StudyConfig, "resume", "--resume"),
    seed: int = option(StudyConfig, "seed"),
    workers: str = option(StudyConfig, "workers"),
    device: str = option(StudyConfig, "device"),
    randomness: str = option(StudyConfig, "randomness"),
    base_steps: int = option(StudyConfig, "base_steps"),
) -> None:
    """Re-run the paper's study end to end and write OUT/report.md (and report.html)."""
    run_study(
        StudyConfig(
            budget=budget,
            out=out,
            resume=resume,
            seed=seed,
            workers=workers,
            device=device,
            randomness=randomness,
            base_steps=base_steps,
        )
    )
