"""`cmaskill improve`: self-improvement rounds, a policy's own successful rollouts added to its training
data and the policy fine-tuned on them (library: cmaskill.improve.rounds)."""

from __future__ import annotations

import json

import typer

from cli.app import app, option
from cmaskill.improve.rounds import STATE_FILE, ImproveConfig, improve


@app.command("improve")
def improve_cmd(
    policy: str = option(ImproveConfig, "policy", "--policy"),
    data: str = option(ImproveConfig, "data", "--data"),
    out: str = option(ImproveConfig, "out", "--out"),
    rounds: int = option(ImproveConfig, "rounds"),
    episodes: int = option(ImproveConfig, "episodes"),
    steps: int | None = option(ImproveConfig, "steps"),
    seed_base: int = option(ImproveConfig, "seed_base"),
    workers: str = option(ImproveConfig, "workers"),
    device: str = option(ImproveConfig, "device"),
    resume: bool = option(ImproveConfig, "resume", "--resume"),
    progress: bool = typer.Option(True, help="Show progress bars and a line per round."),
    as_json: bool = typer.Option(False, "--json", help=f"Print {STATE_FILE} at the end."),
) -> None:
    """Roll out a policy, add its successful episodes to its demos (labelled, marked source=policy) and
    fine-tune it on them, round after round."""
    cfg = ImproveConfig(
        policy=policy,
        data=data,
        out=out,
        rounds=rounds,
        episodes=episodes,
        steps=steps,
        seed_base=seed_base,
        workers=workers,
        device=device,
        resume=resume,
    )
    try:
        state = improve(cfg, progress=progress)
    except KeyboardInterrupt:
        typer.echo(
            "interrupted: finished rounds are kept; continue with the same command and --resume", err=True
        )
        raise typer.Exit(130) from None
    if as_json:
        typer.echo(json.dumps(state, indent=2))
        return
    for rec in state["rounds"]:
        typer.echo(
            f"round {rec['round']}: seeds {rec['seeds'][0]}-{rec['seeds'][1]}, {rec['successes']}/{rec['rollouts']} "
            f"successful rollouts, {rec['demos_added']} demos added, {rec['steps']} steps, {rec['wall_s']:.0f} s"
            + (f" -> {out}/{rec['policy']}" if rec["policy"] else "")
        )
