"""`cmaskill train`: train the CMA diffusion policy on a demo file (library: cmaskill.train.train)."""

from __future__ import annotations

import os

import typer

from cli.app import app


@app.command("train")
def train_cmd(
    data: str = typer.Option(..., "--data", help="Demo file (HDF5) from `cmaskill collect`."),
    modalities: str = typer.Option(
        "all", help="all, or a comma list of front_rgb,wrist_rgb,proprio,tactile."
    ),
    preset: str = typer.Option(
        "cpu",
        help="cpu (small: 22 000 steps, one to two hours on a 2-core CPU) or paper (U-Net 256/512/1024, 1.2 M steps).",
    ),
    steps: int = typer.Option(None, help="Optimiser steps (default: the preset's)."),
    batch_size: int = typer.Option(None, help="Batch size per process (default: the preset's, 32)."),
    image_encoder: str = typer.Option(
        None,
        help="conv (trainable CNN) or r3m (frozen R3M ResNet-18); default r3m when --r3m-weights is given, else conv.",
    ),
    r3m_weights: str = typer.Option(None, help="The official R3M ResNet-18 checkpoint file (model.pt)."),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu or cuda."),
    seed: int = typer.Option(0, help="Seed of initialisation, shuffling and noise."),
    out: str = typer.Option(
        "runs/train", help="Run directory (config.json, checkpoint/, metrics.csv, loss.png, policy/)."
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the run in --out from its last checkpoint: the same run as uninterrupted, bit for bit on one machine (with more --steps, train it on further).",
    ),
    eval_every: int = typer.Option(
        None, help="Steps between validation evaluations (default: the preset's)."
    ),
    lr: float = typer.Option(None, help="Peak learning rate (default: the preset's; cpu 5e-4)."),
    init_from: str = typer.Option(
        None,
        help="Start from this finished run's policy (same preset; its modalities or a subset) instead of random weights.",
    ),
    primitive_balance: float = typer.Option(
        None,
        help="Window sampling by primitive label: 0 uniform, 1 every primitive equally often (default: the preset's; cpu 0.5, paper 0).",
    ),
    num_workers: int = typer.Option(0, help="DataLoader worker processes."),
    threads: int = typer.Option(
        None, help="Torch intra-op threads (1 is far faster on a busy shared machine)."
    ),
    end_windows: str = typer.Option(
        "drop",
        help="Last steps of each demo: pad (train on every step; actions past the end repeat the last) "
        "or drop (no window whose executed actions run past the end, as Diffusion Policy).",
    ),
    deliberate: str = typer.Option(
        "skip",
        help="Steps of a deliberate mistake (collect --recovery): keep (imitate them like any step) or "
        "skip (no training window whose executed actions include one: learn the recovery, not the miss).",
    ),
    modality_dropout: float = typer.Option(
        0.0,
        help="Drop each modality of each training window with this probability (never all), its tokens "
        "replaced by a learned absent token, so the policy can run with modalities masked (rollout "
        "--mask, importance). 0 = off.",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Train the multi-modal CMA diffusion policy (works under `torchrun --nproc_per_node N` too)."""
    # imported when the command runs: training loads torch (seconds), which no other command should
    # pay for at start-up; so these options are this command's own, not TrainConfig fields' help
    from cmaskill.train import TrainConfig, train

    cfg = TrainConfig(
        data=data,
        modalities=modalities,
        preset=preset,
        steps=steps,
        batch_size=batch_size,
        image_encoder=image_encoder,
        r3m_weights=r3m_weights,
        device=device,
        seed=seed,
        out=out,
        resume=resume,
        eval_every=eval_every,
        lr=lr,
        init_from=init_from,
        num_workers=num_workers,
        threads=threads,
        primitive_balance=primitive_balance,
        end_windows=end_windows,
        deliberate=deliberate,
        modality_dropout=modality_dropout,
    )
    result = train(cfg, progress=progress)
    if result.world_size == 1 or os.environ.get("RANK", "0") == "0":
        val = "n/a" if result.val_loss is None else f"{result.val_loss:.4f}"
        typer.echo(
            f"trained {result.steps} steps ({result.preset} preset, {result.steps_per_s:.2f} steps/s): "
            f"train loss {result.train_loss:.4f}, val loss {val} -> {result.policy_dir}"
        )
