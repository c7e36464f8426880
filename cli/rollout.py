"""`cmaskill rollout`: closed-loop evaluation of the expert or a trained policy in the simulator."""

from __future__ import annotations

import json

import typer

from cli.app import app


@app.command()
def rollout(
    policy: str = typer.Option("expert", help="'expert', or a trained run / checkpoint path."),
    episodes: int = typer.Option(50, help="Number of episodes; episode i uses env seed SEED + i."),
    seed: int = typer.Option(
        None,
        help="Env seed of the first episode (default: 0 for the expert; for a learned policy "
        "100000, far above the collect seeds, so its episodes are unseen configurations).",
    ),
    randomness: str = typer.Option("low", help="Initial-state randomness: low or med."),
    workers: int = typer.Option(1, help="Worker processes (results do not depend on it)."),
    no_cameras: bool = typer.Option(False, "--no-cameras", help="Camera-free env (fast; no video)."),
    image_size: int = typer.Option(None, help="Camera image side in pixels (default: the env's)."),
    video: str = typer.Option(None, help="Write one MP4 per episode into this folder."),
    json_path: str = typer.Option(None, "--json", help="Write the full JSON result to this file."),
    hierarchical: bool = typer.Option(False, "--hierarchical", help="Run a skills run hierarchically."),
    device: str = typer.Option("cpu", help="Torch device for learned policies: cpu, cuda or auto."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    inference_steps: int = typer.Option(
        None, help="DDIM denoising steps per plan for learned policies (default: the checkpoint's)."
    ),
    action_steps: int = typer.Option(
        None, help="Actions executed per plan before re-planning (default: the checkpoint's)."
    ),
    plan_samples: int = typer.Option(
        None,
        help="Chunks sampled per plan for learned policies; the medoid of the executed actions is "
        "run (default: the checkpoint's: 8 for `cpu`-preset runs since session 12, else 1).",
    ),
    env_options: str = typer.Option(
        None, help='Extra env settings as a JSON object, e.g. \'{"physics": "fast"}\' (EnvConfig fields).'
    ),
    switch_rule: str = typer.Option(
        None,
        help="--hierarchical: switching-rule fields replacing the run's own, as a JSON object, e.g. "
        '\'{"regress_window": 10, "regress_after": 6}\' (SwitchRule fields).',
    ),
) -> None:
    """Run episodes, print a summary table, optionally write JSON and videos."""
    from cmaskill.errors import UserError
    from cmaskill.rollout import (
        UNSEEN_SEED_BASE,
        RolloutConfig,
        format_summary,
        policy_spec_from_arg,
        run_rollout,
    )

    try:
        options = json.loads(env_options) if env_options else {}
    except json.JSONDecodeError as exc:
        raise UserError(f"--env-options is not valid JSON ({exc}): {env_options!r}") from exc
    try:
        switch = json.loads(switch_rule) if switch_rule else None
    except json.JSONDecodeError as exc:
        raise UserError(f"--switch-rule is not valid JSON ({exc}): {switch_rule!r}") from None
    if switch is not None and not isinstance(switch, dict):
        raise UserError(f"--switch-rule must be a JSON object, got {switch_rule!r}")
    sampler = {
        "num_inference_steps": inference_steps,
        "n_action_steps": action_steps,
        "plan_samples": plan_samples,
    }
    spec = policy_spec_from_arg(
        policy, hierarchical=hierarchical, device=device, sampler=sampler, switch=switch
    )
    if seed is None:
        seed = 0 if spec.kind == "expert" else UNSEEN_SEED_BASE
    config = RolloutConfig(
        policy=spec,
        episodes=episodes,
        seed=seed,
        randomness=randomness,
        workers=workers,
        cameras=not no_cameras,
        image_size=image_size,
        video_dir=video,
        json_path=json_path,
        progress=progress,
        env_options=options,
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
    from cmaskill.errors import UserError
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
        from pathlib import Path

        out = Path(json_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(out)  # a failed write never leaves a half file in place of an old one
        typer.echo(f"wrote {json_path}")
