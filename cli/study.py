"""`cmaskill reproduce`: the whole study in one command (collect -> ... -> report)."""

from __future__ import annotations

import typer

from cli.app import app


@app.command()
def reproduce(
    budget: str = typer.Option(
        "cpu", help="smoke (minutes), cpu (default, hours on a laptop) or paper (GPU)."
    ),
    out: str = typer.Option("study", help="Study folder: data, runs, analysis, figures, report.md/.html."),
    resume: bool = typer.Option(False, "--resume", help="Continue a study in OUT, skipping finished stages."),
    seed: int = typer.Option(0, help="Collect seed (rollouts use unseen seeds from 100000 + SEED)."),
    workers: str = typer.Option("auto", help="Collect/rollout worker processes ('auto' = CPU count)."),
    device: str = typer.Option("auto", help="Torch device for training: auto, cpu or cuda."),
    randomness: str = typer.Option("low", help="Initial-state randomness: low or med."),
) -> None:
    """Re-run the paper's study end to end and write OUT/report.md (and report.html)."""
    from cmaskill.study import StudyConfig
    from cmaskill.study import reproduce as run_study

    run_study(
        StudyConfig(
            budget=budget,
            out=out,
            resume=resume,
            seed=seed,
            workers=workers,
            device=device,
            randomness=randomness,
        )
    )
