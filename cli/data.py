"""`cmaskill collect`, `cmaskill info`, `cmaskill replay`: thin wrappers over cmaskill.data."""

from __future__ import annotations

import json

import typer

from cli.app import app, split_list
from cmaskill.data.collect import EXPERT_SOURCE, CollectConfig
from cmaskill.data.collect import collect as run_collect
from cmaskill.errors import UserError
from cmaskill_sim import names


@app.command()
def collect(
    n: int = typer.Option(50, "--n", help="Successful demos to collect."),
    out: str = typer.Option("data/one_leg.h5", "--out", help="HDF5 file to write."),
    seed: int = typer.Option(0, help="Attempt j uses seed + j."),
    randomness: str = typer.Option(
        "low", help="Initial-pose randomness: " + ", ".join(names.RANDOMNESS_LEVELS) + "."
    ),
    workers: str = typer.Option(
        "auto", help="Worker processes: 'auto' (CPU count) or an integer; 1 = no pool."
    ),
    image_size: int = typer.Option(96, help="Camera image side in pixels."),
    cameras: str = typer.Option(",".join(names.CAMERAS), help="Comma-separated cameras to record."),
    noise: float | None = typer.Option(
        None, help="Expert position noise in m (std, 0..0.01; default: the expert's own)."
    ),
    insert_offset: float | None = typer.Option(
        None,
        help="The expert ends its carry up to this far (m, 0..0.01) off the sleeve axis and corrects it "
        "while inserting, so the demos show the correction (default: the expert's own).",
    ),
    recovery: float | None = typer.Option(
        None,
        help="Share of episodes (0..1) whose first insertion the expert misses on purpose (stud 4-8 mm off "
        "the axis, down onto the sleeve wall), then lifts, re-aligns and inserts: demos that show a "
        "recovery (default: the expert's own, none).",
    ),
    takeover: str | None = typer.Option(
        None,
        help="Expert relabelling of a learned policy's own misses: the run (a `cmaskill train` or "
        "`train-skills` run) drives each episode until its first insertion; when that misses the sleeve "
        "axis, the expert takes over from there (lift, re-align, insert, screw) and the demo is the "
        "policy's last steps (marked, never imitated with `train --deliberate skip`) plus the expert's.",
    ),
    takeover_min_offset: float = typer.Option(
        2.0, help="With --takeover: a first insertion at least this far off the axis (mm) is a miss."
    ),
    takeover_above: float | None = typer.Option(
        None,
        help="With --takeover: take over before contact, as soon as the stud tip is below this height "
        "over the rim (mm, e.g. 15) while at least --takeover-min-offset off the axis; the expert "
        "re-aligns from there (default: at the miss on the sleeve wall, then lift).",
    ),
    keep_failures: bool = typer.Option(False, help="Also store failed episodes (in mask/failed)."),
    live_images: bool = typer.Option(
        False, help="Render cameras during the run (default: re-render successes from states)."
    ),
    max_attempts: int | None = typer.Option(None, help="Give up after this many attempts (default 2n+20)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted file up to --n."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing file."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run the scripted expert and write successful demos to a robomimic-layout HDF5 file."""
    if takeover is None and takeover_above is not None:
        raise UserError(
            "--takeover-above needs --takeover RUN (the policy whose approach the expert takes over)"
        )
    source = EXPERT_SOURCE
    if takeover is not None:
        # imported only for --takeover: it loads a learned policy (torch, seconds at start-up)
        from cmaskill.improve.takeover import TakeoverSettings, takeover_source

        source = takeover_source(
            TakeoverSettings(policy=takeover, min_offset_mm=takeover_min_offset, above_rim_mm=takeover_above)
        )
    cfg = CollectConfig(
        n=n,
        out=out,
        seed=seed,
        randomness=randomness,
        workers=workers,
        image_size=image_size,
        cameras=split_list(cameras),
        noise=noise,
        insert_offset=insert_offset,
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
        if s["failure_reasons"] and takeover is not None:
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
    from cmaskill.data.merge import merge_demo_files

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
    from cmaskill.data.info import describe, format_description

    desc = describe(file)
    typer.echo(json.dumps(desc, indent=2) if as_json else format_description(desc))


@app.command()
def replay(
    file: str = typer.Argument(..., help="HDF5 demo file."),
    demo: str = typer.Option("0", help="Demo index or name (3 or demo_3)."),
    out: str = typer.Option("demo.mp4", help="MP4 to write."),
    frames: str = typer.Option(
        "render", help="render: restore each state and render it; recorded: stored images."
    ),
    check_actions: bool = typer.Option(
        True, help="Also replay the actions open loop (from reset(seed) and from state 0) and report drift."
    ),
    fps: int = typer.Option(names.CONTROL_HZ, help="Video frame rate."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Render a recorded demo to MP4 and report how far replaying its actions drifts."""
    from cmaskill.data.replay import ReplayConfig
    from cmaskill.data.replay import replay as run_replay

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
