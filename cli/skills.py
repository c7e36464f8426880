"""`cmaskill train-skills`: one policy per skill label, the skill selector and the comparison with the
whole-trajectory policy (library: cmaskill.skills.train_skills)."""

from __future__ import annotations

import json

import typer

from cli.app import app, split_list
from cmaskill.errors import UserError


@app.command("train-skills")
def train_skills_cmd(
    data: str = typer.Option(..., "--data", help="Demo file (HDF5) from `cmaskill collect`."),
    labels: str = typer.Option(
        "expert", help="'expert' (the expert's primitives) or a segments.h5 from `cmaskill segment`."
    ),
    total_steps: int = typer.Option(
        None,
        help="Steps over all skills (default: the --baseline's minus the --init-from run's; with "
        "--init-from alone half its steps; else the preset's).",
    ),
    budget: str = typer.Option(
        "equal",
        help="Split of the steps: equal (paper, the recipe) or matched to the updates the "
        "whole-trajectory run spends on each skill's frames.",
    ),
    modalities: str = typer.Option(
        "all",
        help="all | attention | importance | a comma list (e.g. proprio,tactile) for every skill.",
    ),
    attention: str = typer.Option(
        None, help="attention.h5 from `cmaskill attend` (for --modalities attention)."
    ),
    threshold: float = typer.Option(
        None, help="Keep modalities with mean importance >= T in a skill (default 1/(2N))."
    ),
    importance: str = typer.Option(
        None,
        help="importance.json from `cmaskill importance` on the same data and labels (for --modalities importance).",
    ),
    tolerance: float = typer.Option(
        None,
        help="--modalities importance: drop a modality when masking it (and the ones dropped with it) "
        "costs less than this fraction of the skill's loss (default 0.02).",
    ),
    baseline: str = typer.Option(None, help="Run dir of the whole-trajectory policy to compare against."),
    init_from: str = typer.Option(
        None,
        help="Start every skill policy from this finished run (pretrain, then specialise: the recipe "
        "that assembles best). Its steps count in the total; the skills continue at the learning rate "
        "its schedule reaches when stretched to the total. Skills may see a subset of its modalities.",
    ),
    out: str = typer.Option("runs/skills", help="Output run directory."),
    preset: str = typer.Option("cpu", help="Training preset of each skill policy: cpu or paper."),
    batch_size: int = typer.Option(None, help="Batch size (default: the preset's)."),
    image_encoder: str = typer.Option(None, help="conv or r3m (default: the preset's)."),
    r3m_weights: str = typer.Option(None, help="R3M checkpoint file (for --image-encoder r3m)."),
    device: str = typer.Option("auto", help="auto, cpu or cuda."),
    seed: int = typer.Option(0, help="Seed of every skill run and the selector."),
    confirm_steps: int = typer.Option(3, help="Selector hysteresis: agreeing predictions needed to switch."),
    regress_after: int = typer.Option(30, help="Agreeing predictions needed to move back a skill."),
    regress_window: int = typer.Option(
        0, help="Move back by a vote: REGRESS_AFTER of the last REGRESS_WINDOW predictions (0 = consecutive)."
    ),
    max_jump: int = typer.Option(1, help="Most skills the selector may move ahead at once (0 = no limit)."),
    selector_features: str = typer.Option(
        "proprio,tactile", help="Selector inputs (comma list of modalities)."
    ),
    selector_progress: bool = typer.Option(
        False, "--selector-progress/--no-selector-progress", help="Give the selector the elapsed-time prior."
    ),
    train_options: str = typer.Option(
        None, help="Extra TrainConfig fields as JSON, e.g. '{\"eval_every\": 100}'."
    ),
    compare_draws: int = typer.Option(
        8, help="Noise draws per validation window in the --baseline comparison (same for both sides)."
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Keep finished skill runs and continue unfinished ones bit for bit (the selector is retrained).",
    ),
    plan: bool = typer.Option(
        False, "--plan", help="Only check the inputs and print each skill's steps, frames and modalities."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Print progress."),
) -> None:
    """Train one diffusion policy per skill, the skill selector, and compare with --baseline."""
    # imported when the command runs: the skills modules load torch (seconds), which no other command
    # should pay for at start-up; so these options are this command's own, not the configs' help
    from cmaskill.skills.selector import SelectorConfig
    from cmaskill.skills.switching import SwitchRule
    from cmaskill.skills.train_skills import (
        TrainSkillsConfig,
        format_plan,
        format_report,
        init_run_steps,
        plan_skills,
        train_skills,
    )

    try:
        options = json.loads(train_options) if train_options else {}
    except json.JSONDecodeError as exc:
        raise UserError(f"--train-options is not valid JSON ({exc}): {train_options!r}") from None
    if not isinstance(options, dict):
        raise UserError(f"--train-options must be a JSON object, got {train_options!r}")
    cfg = TrainSkillsConfig(
        data=data,
        labels=labels,
        total_steps=total_steps,
        budget=budget,
        modalities=modalities,
        attention=attention,
        threshold=threshold,
        importance=importance,
        tolerance=tolerance,
        baseline=baseline,
        init_from=init_from,
        out=out,
        preset=preset,
        batch_size=batch_size,
        image_encoder=image_encoder,
        r3m_weights=r3m_weights,
        device=device,
        seed=seed,
        selector=SelectorConfig(
            features=split_list(selector_features),
            progress=selector_progress,
            seed=seed,
            switch=SwitchRule(
                confirm_steps=confirm_steps,
                regress_after=regress_after,
                regress_window=regress_window or None,
                max_jump=None if max_jump == 0 else max_jump,
            ),
        ),
        train_options=options,
        compare_draws=compare_draws,
        resume=resume,
    )
    if plan:  # choosing a --threshold before an hour of training: see what it keeps
        plans, total, _ = plan_skills(cfg)
        typer.echo(format_plan(plans, total, init_run_steps(cfg)))
        return
    manifest = train_skills(cfg, progress=progress)
    typer.echo(format_report(manifest))
