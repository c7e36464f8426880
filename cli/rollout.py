"""`cmaskill rollout`: closed-loop evaluation of the expert or a trained policy in the simulator."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from cli.app import app, option
from cmaskill.errors import UserError
from cmaskill.rollout import PolicyArgs, RolloutConfig, format_summary, run_rollout


def _json_or_none(value: dict) -> str | None:
    return json.dumps(value) if value else None


def _json_object(text: str | None, flag: str) -> dict | None:
    """The JSON object an option holds (None when not given); UserError for anything else."""
    if not text:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{flag} is not valid JSON ({exc}): {text!r}") from None
    if not isinstance(value, dict):
        raise UserError(f"{flag} must be a JSON object, got {text!r}")
    return value


@app.command()
def rollout(
    policy: str = option(PolicyArgs, "policy"),
    episodes: int = option(RolloutConfig, "episodes"),
    seed: int = option(RolloutConfig, "seed"),
    randomness: str = option(RolloutConfig, "randomness"),
    workers: int = option(RolloutConfig, "workers"),
    cameras: bool = option(RolloutConfig, "cameras", "--cameras/--no-cameras"),
    image_size: int = option(RolloutConfig, "image_size"),
    video: str = option(RolloutConfig, "video_dir", "--video"),
    json_path: str = option(RolloutConfig, "json_path", "--json"),
    hierarchical: bool = option(PolicyArgs, "hierarchical", "--hierarchical"),
    device: str = option(PolicyArgs, "device"),
    progress: bool = option(RolloutConfig, "progress", "--progress/--no-progress"),
    inference_steps: int = option(PolicyArgs, "inference_steps"),
    action_steps: int = option(PolicyArgs, "action_steps"),
    plan_samples: int = option(PolicyArgs, "plan_samples"),
    env_options: str = option(RolloutConfig, "env_options", to_cli=_json_or_none),
    switch_rule: str = option(PolicyArgs, "switch_rule"),
    mask: str = option(PolicyArgs, "mask"),
) -> None:
    """Run episodes, print a summary table, optionally write JSON and videos."""
    switch = _json_object(switch_rule, "--switch-rule")
    spec = PolicyArgs(
        policy=policy,
        hierarchical=hierarchical,
        device=device,
        inference_steps=inference_steps,
        action_steps=action_steps,
        plan_samples=plan_samples,
        switch_rule=switch,
        mask=mask,
    ).spec()
    config = RolloutConfig(
        policy=spec,
        episodes=episodes,
        seed=seed,
        randomness=randomness,
        workers=workers,
        cameras=cameras,
        image_size=image_size,
        video_dir=video,
        json_path=json_path,
        progress=progress,
        env_options=_json_object(env_options, "--env-options") or {},
    )
    result = run_rollout(config)
    typer.echo(format_summary(result))
    if json_path:
        typer.echo(f"wrote {json_path}")


@app.command()
def compare(
    results: list[str] = typer.Argument(
        ...,
        help="Rollout JSON files (`rollout --json`), one argument per policy; a comma list merges "
        "several files of one policy (e.g. two seed ranges). The first is the reference.",
    ),
    names: str = typer.Option(
        None,
        help="Comma list of labels, one per policy (default: file names). A label given more than once "
        "names training draws of one recipe: each is shown as LABEL#i, and the recipes are also "
        "compared pooled over their draws (draw i against the reference's draw i).",
    ),
    json_path: str = typer.Option(None, "--json", help="Also write the comparison to this JSON file."),
    common_seeds: bool = typer.Option(
        False,
        "--common-seeds",
        help="Summarise every policy on the seeds all of them ran (default: each on its own).",
    ),
) -> None:
    """Compare policies evaluated on the same seeds: success with 95 % CIs, furthest stages, and a
    paired exact McNemar test of each against the first."""
    # imported when the command runs: scipy.stats is slow to import (every command would pay for it)
    from cmaskill.rollout_compare import compare as compare_groups
    from cmaskill.rollout_compare import format_comparison, load_group

    labels = [s.strip() for s in names.split(",")] if names else [None] * len(results)
    if len(labels) != len(results):
        raise UserError(
            f"--names gives {len(labels)} labels for {len(results)} policies; give one per policy"
        )
    # a label given to several policies names training draws of one recipe: rows "hier#1", "hier#2"
    # and one pooled paired test of the recipe
    draws = {label: labels.count(label) for label in labels if label}
    seen: dict[str, int] = {}
    groups = []
    for arg, label in zip(results, labels, strict=True):
        group = load_group([p for p in arg.split(",") if p], label)
        if label and draws[label] > 1:
            seen[label] = seen.get(label, 0) + 1
            group = {**group, "name": f"{label}#{seen[label]}", "recipe": label}
        groups.append(group)
    result = compare_groups(groups, common_seeds=common_seeds)
    typer.echo(format_comparison(result))
    if json_path:
        out = Path(json_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(out)  # a failed write never leaves a half file in place of an old one
        typer.echo(f"wrote {json_path}")
