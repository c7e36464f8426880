"""`cmaskill train`: train the CMA diffusion policy on a demo file (library: cmaskill.train.train)."""

from __future__ import annotations

import os

import typer

from cli.app import app, option
from cmaskill.train_config import TrainConfig


@app.command("train")
def train_cmd(
    data: str = option(TrainConfig, "data"),
    modalities: str = option(TrainConfig, "modalities"),
    preset: str = option(TrainConfig, "preset"),
    steps: int = option(TrainConfig, "steps"),
    batch_size: int = option(TrainConfig, "batch_size"),
    image_encoder: str = option(TrainConfig, "image_encoder"),
    r3m_weights: str = option(TrainConfig, "r3m_weights"),
    device: str = option(TrainConfig, "device"),
    seed: int = option(TrainConfig, "seed"),
    out: str = option(TrainConfig, "out"),
    resume: bool = option(TrainConfig, "resume", "--resume"),
    eval_every: int = option(TrainConfig, "eval_every"),
    lr: float = option(TrainConfig, "lr"),
    init_from: str = option(TrainConfig, "init_from"),
    primitive_balance: float = option(TrainConfig, "primitive_balance"),
    num_workers: int = option(TrainConfig, "num_workers"),
    threads: int = option(TrainConfig, "threads"),
    end_windows: str = option(TrainConfig, "end_windows"),
    deliberate: str = option(TrainConfig, "deliberate"),
    modality_dropout: float = option(TrainConfig, "modality_dropout"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Train the multi-modal CMA diffusion policy (works under `torchrun --nproc_per_node N` too)."""
    from cmaskill.train import train  # torch (seconds): loaded only when this command runs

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
