"""`cmaskill train-skills`: one policy per skill label, the skill selector and the comparison with the
whole-trajectory policy (library: cmaskill.skills.train_skills)."""

from __future__ import annotations

import json

import typer

from cli.app import app, option, split_list
from cmaskill.errors import UserError
from cmaskill.skills.config import SelectorConfig, TrainSkillsConfig
from cmaskill.skills.switching import SwitchRule


@app.command("train-skills")
def train_skills_cmd(
    data: str = option(TrainSkillsConfig, "data"),
    labels: str = option(TrainSkillsConfig, "labels"),
    total_steps: int = option(TrainSkillsConfig, "total_steps"),
    budget: str = option(TrainSkillsConfig, "budget"),
    modalities: str = option(TrainSkillsConfig, "modalities"),
    attention: str = option(TrainSkillsConfig, "attention"),
    threshold: float = option(TrainSkillsConfig, "threshold"),
    importance: str = option(TrainSkillsConfig, "importance"),
    tolerance: float = option(TrainSkillsConfig, "tolerance"),
    baseline: str = option(TrainSkillsConfig, "baseline"),
    init_from: str = option(TrainSkillsConfig, "init_from"),
    out: str = option(TrainSkillsConfig, "out"),
    preset: str = option(TrainSkillsConfig, "preset"),
    batch_size: int = option(TrainSkillsConfig, "batch_size"),
    image_encoder: str = option(TrainSkillsConfig, "image_encoder"),
    r3m_weights: str = option(TrainSkillsConfig, "r3m_weights"),
    device: str = option(TrainSkillsConfig, "device"),
    seed: int = option(TrainSkillsConfig, "seed"),
    confirm_steps: int = option(SwitchRule, "confirm_steps"),
    regress_after: int = option(SwitchRule, "regress_after"),
    regress_window: int = option(SwitchRule, "regress_window", default=0),
    max_jump: int = option(SwitchRule, "max_jump"),
    selector_features: str = option(SelectorConfig, "features", "--selector-features", to_cli=",".join),
    selector_progress: bool = option(
        SelectorConfig, "progress", "--selector-progress/--no-selector-progress"
    ),
    train_options: str = option(TrainSkillsConfig, "train_options", default=None),
    compare_draws: int = option(TrainSkillsConfig, "compare_draws"),
    resume: bool = option(TrainSkillsConfig, "resume", "--resume"),
    plan: bool = typer.Option(
        False, "--plan", help="Only check the inputs and print each skill's steps, frames and modalities."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Print progress."),
) -> None:
    """Train one diffusion policy per skill, the skill selector, and compare with --baseline."""
    # torch (seconds): loaded only when this command runs
    from cmaskill.skills.train_skills import (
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
