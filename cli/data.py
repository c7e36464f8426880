"""`cmaskill collect`, `cmaskill info`, `cmaskill replay`: thin wrappers over cmaskill.data."""

from __future__ import annotations

import json

import typer

from cli.app import app, argument, option, split_list
from cmaskill.data.collect import EXPERT_SOURCE, CollectConfig
from cmaskill.data.collect import collect as run_collect
from cmaskill.data.info import describe, format_description
from cmaskill.data.merge import merge_demo_files
from cmaskill.data.replay import ReplayConfig
from cmaskill.data.replay import replay as run_replay
from cmaskill.errors import UserError
from cmaskill.improve.snippets import SnippetSettings, snippet_source
from cmaskill.improve.takeover import TakeoverSettings, takeover_source


@app.command()
def collect(
    n: int = option(CollectConfig, "n", "--n"),
    out: str = option(CollectConfig, "out", "--out"),
    seed: int = option(CollectConfig, "seed"),
    randomness: str = option(CollectConfig, "randomness"),
    workers: str = option(CollectConfig, "workers"),
    image_size: int = option(CollectConfig, "image_size"),
    cameras: str = option(CollectConfig, "cameras", to_cli=",".join),
    noise: float | None = option(CollectConfig, "noise"),
    recovery: float | None = option(CollectConfig, "recovery"),
    takeover: str | None = option(TakeoverSettings, "policy", "--takeover", default=None),
    takeover_min_offset: float = option(TakeoverSettings, "min_offset_mm", "--takeover-min-offset"),
    takeover_above: float | None = option(TakeoverSettings, "above_rim_mm", "--takeover-above"),
    snippets: int | None = option(SnippetSettings, "per_demo", "--snippets", default=None),
    keep_failures: bool = option(CollectConfig, "keep_failures"),
    live_images: bool = option(CollectConfig, "live_images"),
    max_attempts: int | None = option(CollectConfig, "max_attempts"),
    resume: bool = option(CollectConfig, "resume", "--resume"),
    overwrite: bool = option(CollectConfig, "overwrite", "--overwrite"),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run the scripted expert and write successful demos to a robomimic-layout HDF5 file."""
    if takeover is None and takeover_above is not None:
        raise UserError(
            "--takeover-above needs --takeover RUN (the policy whose approach the expert takes over)"
        )
    if takeover is not None and snippets is not None:
        raise UserError("choose one of --takeover and --snippets, not both")
    source = EXPERT_SOURCE
    if takeover is not None:
        source = takeover_source(
            TakeoverSettings(policy=takeover, min_offset_mm=takeover_min_offset, above_rim_mm=takeover_above)
        )
    if snippets is not None:
        source = snippet_source(SnippetSettings(per_demo=snippets, first_seed=seed))
    cfg = CollectConfig(
        n=n,
        out=out,
        seed=seed,
        randomness=randomness,
        workers=workers,
        image_size=image_size,
        cameras=split_list(cameras),
        noise=noise,
        recovery=recovery,
        keep_failures=keep_failures,
        live_images=live_images,
        max_attempts=max_attempts,
        resume=resume,
        overwrite=overwrite,
    )
    s = run_collect(cfg, progress=progress, source=source)
    if as_json:
        typer.echo(json.dumps(s, indent=2))
    else:
        where = s["path"] or f"{out} (nothing written)"
        cpu = s["episode_cpu_s_per_demo"]
        typer.echo(
            f"{where}: {s['successful_demos']}/{s['wanted']} demos from {s['attempts']} attempts "
            f"({s['failures']} failed); this run {s['new_demos']} demos in {s['wall_s']:.1f} s with "
            f"{s['workers']} workers"
            + (f" ({cpu:.1f} worker CPU s per demo)" if cpu else "")
            + f"; {s['file_bytes'] / 1e6:.1f} MB"
        )
        if s["failure_reasons"] and (takeover is not None or snippets is not None):
            typer.echo(
                "failed attempts: " + "; ".join(f"{n} {why}" for why, n in s["failure_reasons"].items())
            )
    if s["interrupted"]:
        typer.echo(f"interrupted: finished demos kept; continue with --resume --out {out}", err=True)
        raise typer.Exit(130)
    if not s["complete"]:
        typer.echo(f"only {s['successful_demos']} of {n} demos after {s['attempts']} attempts", err=True)
        raise typer.Exit(1)


@app.command()
def merge(
    inputs: list[str] = typer.Argument(..., help="Demo files; the first keeps its validation demos."),
    out: str = typer.Option(..., "--out", help="Merged HDF5 file to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
) -> None:
    """One training file from several demo files: the first as it is, the others' demos added to train."""
    s = merge_demo_files(inputs, out, overwrite=overwrite)
    typer.echo(
        f"{s['path']}: {s['demos']} demos ({s['added']} added to mask/train; the {s['valid']} validation "
        "demos are the first file's)"
    )


@app.command()
def info(
    file: str = typer.Argument(..., help="HDF5 demo file (robomimic layout)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
) -> None:
    """Show what a demo file holds: demos, samples, keys, primitives, masks, env args."""
    desc = describe(file)
    typer.echo(json.dumps(desc, indent=2) if as_json else format_description(desc))


@app.command()
def replay(
    file: str = argument(ReplayConfig, "path"),
    demo: str = option(ReplayConfig, "demo", to_cli=str),
    out: str = option(ReplayConfig, "out"),
    frames: str = option(ReplayConfig, "frames"),
    check_actions: bool = option(ReplayConfig, "check_actions"),
    fps: int = option(ReplayConfig, "fps"),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Render a recorded demo to MP4 and report how far replaying its actions drifts."""
    report = run_replay(
        ReplayConfig(path=file, demo=demo, out=out, frames=frames, check_actions=check_actions, fps=fps)
    )
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    typer.echo(f"{report['demo']}: {report['steps']} steps -> {report.get('video')}")
    if report.get("code_matches") is False:
        typer.echo(
            f"note: the simulator code ({report['code_version_now']}) differs from the one that recorded "
            f"this file ({report['code_version_recorded']}); action replay is expected to drift"
        )
    if "state_restore_max_abs" in report:
        typer.echo(f"state restore: max |get_state - recorded| = {report['state_restore_max_abs']:.3g}")
    for key, what in (
        ("from_seed", "actions from reset(seed)"),
        ("from_state", "actions from set_state(states[0])"),
    ):
        ar = report.get(key)
        if ar:
            typer.echo(
                f"{what}: ee max err {ar['ee_pos_max_err_m'] * 1000:.3g} mm, parts max err "
                f"{ar['parts_pos_max_err_m'] * 1000:.3g} mm, first step > 1 mm: {ar['first_step_over_1mm']}, "
                f"success recorded {ar['success_recorded']} / replayed {ar['success_replayed']}"
            )
