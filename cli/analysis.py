"""`cmaskill attend`, `cmaskill importance` and `cmaskill segment`: attention analysis, modality importance
measured by masking, and unsupervised skill segmentation."""

from __future__ import annotations

import typer

from cli.app import app, option
from cmaskill.attention import AttendConfig, run_attend
from cmaskill.importance import ALL, ImportanceConfig, run_importance
from cmaskill.segment.config import SegmentConfig


@app.command()
def attend(
    policy: str = option(AttendConfig, "policy"),
    data: str = option(AttendConfig, "data"),
    demos: str = option(AttendConfig, "demos"),
    out: str = option(AttendConfig, "out"),
    figures: str = option(AttendConfig, "figures"),
    batch_size: int = option(AttendConfig, "batch_size"),
    device: str = option(AttendConfig, "device"),
    seed: int = option(AttendConfig, "seed"),
    untrained_control: bool = option(
        AttendConfig, "untrained_control", "--untrained-control/--no-untrained-control"
    ),
) -> None:
    """Store per-step CMA attention, modality importance and embeddings; summarise by primitive."""
    res = run_attend(
        AttendConfig(
            policy=policy,
            data=data,
            demos=demos,
            out=out,
            figures=figures,
            batch_size=batch_size,
            device=device,
            seed=seed,
            untrained_control=untrained_control,
        )
    )
    typer.echo(
        f"wrote {res.out} ({len(res.demos)} demos, modalities {', '.join(res.modalities)}) in {res.seconds:.1f} s"
    )
    c = res.classification
    if "accuracy_attention" in c:
        typer.echo(
            f"primitive from attention: accuracy {c['accuracy_attention']:.3f} "
            f"(modality importance only {c['accuracy_modality_importance']:.3f}; "
            f"shuffled labels {c['accuracy_shuffled_labels']:.3f}; chance {c['chance_majority']:.3f})"
        )
        if "accuracy_attention_untrained" in c:
            typer.echo(f"same from an untrained copy of the policy: {c['accuracy_attention_untrained']:.3f}")
    typer.echo(f"tables and figures: {res.files.get('table_md', '')}")


@app.command()
def importance(
    policy: str = option(ImportanceConfig, "policy"),
    data: str = option(ImportanceConfig, "data"),
    labels: str = option(ImportanceConfig, "labels"),
    json_path: str = option(ImportanceConfig, "json_path", "--json"),
    figures: str = option(ImportanceConfig, "figures"),
    windows: int = option(ImportanceConfig, "windows"),
    draws: int = option(ImportanceConfig, "draws"),
    seed: int = option(ImportanceConfig, "seed"),
    device: str = option(ImportanceConfig, "device"),
    untrained_control: bool = option(
        ImportanceConfig, "untrained_control", "--untrained-control/--no-untrained-control"
    ),
) -> None:
    """Per skill and modality: exact Shapley values of the loss reduction over every coalition of masked
    modalities, the loss with each modality masked, the CMA attention share, an untrained control, and
    their rank agreement (a policy trained with --modality-dropout)."""
    doc = run_importance(
        ImportanceConfig(
            policy=policy,
            data=data,
            labels=labels,
            json_path=json_path,
            figures=figures,
            windows=windows,
            draws=draws,
            seed=seed,
            device=device,
            untrained_control=untrained_control,
        )
    )
    whole = doc["skills"][ALL]
    ranked = sorted(whole["shapley"], key=whole["shapley"].get, reverse=True)
    typer.echo(
        f"all frames: loss {whole['loss_all']:.4f} with every modality, {whole['loss_none']:.4f} with none; "
        "Shapley order " + " > ".join(ranked)
    )
    typer.echo(
        f"wrote {doc['files']['json']}, {doc['files']['table']} and {doc['files']['figure']} "
        f"({doc['settings']['seconds']:.1f} s)"
    )


@app.command()
def segment(
    attention: str = option(SegmentConfig, "attention"),
    k: int = option(SegmentConfig, "k"),
    features: str = option(SegmentConfig, "features"),
    method: str = option(SegmentConfig, "method"),
    out: str = option(SegmentConfig, "out"),
    figures: str | None = option(SegmentConfig, "figures"),
    data: str | None = option(SegmentConfig, "data"),
    tsne_points: int = option(SegmentConfig, "tsne_points"),
    seed: int = option(SegmentConfig, "seed"),
) -> None:
    """Segment demos into skills without labels; score against the expert's primitives."""
    # scikit-learn: slow to import, so only when the command runs (SegmentConfig itself is light)
    from cmaskill.segment.run import segment as run_segment

    res = run_segment(
        SegmentConfig(
            attention=attention,
            k=k,
            features=features,
            method=method,
            out=out,
            figures=figures,
            data=data,
            tsne_points=tsne_points,
            seed=seed,
        )
    )
    b = res.best
    m = b["metrics"]
    line = f"best: {b['method']} on {b['features']}"
    if "mof" in m:
        line += f": MoF {m['mof']:.1f}, Edit {m['edit']:.1f}, F1@50 {m['f1@50']:.1f}"
    if "beats_proprio" in b:
        base = b["baseline_proprio"]
        line += f" (same method on proprio: MoF {base['mof']:.1f}, Edit {base['edit']:.1f}, F1@50 {base['f1@50']:.1f})"
    typer.echo(line)
    sel = res.model_selection
    if sel:
        typer.echo(
            f"k selection on {sel['features']}: BIC {sel['best_bic']}, elbow {sel['best_elbow']}, "
            f"silhouette {sel['best_silhouette']} (given k={k})"
        )
    for sp in res.screw_split:
        if sp.get("screw_frames"):
            typer.echo(
                f"Screw split (k-means k={sp['k']} on {sp['features']}): {sp['n_main_clusters']} clusters hold "
                f">= 10 % of Screw frames; cluster id predicts gripper open/closed with accuracy "
                f"{sp['gripper_agreement']:.3f} (majority {sp['gripper_majority']:.3f})"
            )
    typer.echo(f"wrote {res.files['labels']}; table {res.files['table_md']} ({res.seconds:.1f} s)")
