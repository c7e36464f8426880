"""``cmaskill segment``: unsupervised skill segmentation of an attention file, scored against the
expert's labels, with a table of every method x feature set, model selection for k, the Screw split
analysis, a t-SNE figure, and a segment-label file for ``train-skills`` / ``WindowDataset(labels=)``.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cmaskill.errors import UserError
from cmaskill.segment import io, methods, metrics
from cmaskill.segment.config import BASELINE_FEATURES, FEATURE_SETS, SegmentConfig
from cmaskill_sim import names

SCREW = names.PRIMITIVES.index("screw")


@dataclass
class SegmentResults:
    """What ``segment`` found; ``rows`` hold one dict per method x feature set."""

    config: dict[str, object]
    rows: list[dict[str, object]]
    best: dict[str, object]
    model_selection: dict[str, object] | None
    screw_split: list[dict[str, object]]
    files: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _composite(row: dict[str, object]) -> float:
    return float(np.mean([row["mof"], row["edit"], row["f1@50"]]))  # type: ignore[arg-type]


def segment(config: SegmentConfig) -> SegmentResults:
    """Run every chosen method on every chosen feature set; write labels, tables and figures."""
    from threadpoolctl import threadpool_limits  # comes with scikit-learn, imported with it

    with threadpool_limits(config.threads):
        return _segment(config)


def _segment(config: SegmentConfig) -> SegmentResults:
    t_start = time.perf_counter()
    needed = sorted({f for s in config.feature_list for f in FEATURE_SETS[s]} | {"primitive", "proprio"})
    timings: dict[str, float] = {}
    att = io.read_attention(config.attention, fields=needed, data_path=config.data)
    timings["read"] = time.perf_counter() - t_start
    for s in config.feature_list:
        missing = [f for f in FEATURE_SETS[s] if f not in att.arrays or len(att.arrays[f]) != len(att.demos)]
        if missing:
            raise UserError(f"attention file {config.attention} lacks {missing} needed by --features {s}")
    lengths = [len(a) for a in att.get(FEATURE_SETS[config.feature_list[0]][0])]
    methods.check_k([np.zeros(n) for n in lengths], config.k)
    gt = att.get("primitive") if "primitive" in att.arrays else None
    figures = Path(config.figures) if config.figures else Path(config.out).parent / "segment_report"
    figures.mkdir(parents=True, exist_ok=True)

    prepared: dict[str, list[np.ndarray]] = {}
    blocks_done: dict[str, list[np.ndarray]] = {}  # per attention-file field, shared by feature sets
    rows: list[dict[str, object]] = []
    found: dict[tuple[str, str], list[np.ndarray]] = {}
    for feat in config.feature_list:
        t0 = time.perf_counter()
        for f in FEATURE_SETS[feat]:
            if f not in blocks_done:
                blocks_done[f] = methods.prepare_block(att.get(f), pca_dim=config.pca_dim, seed=config.seed)
        prepared[feat] = methods.combine([blocks_done[f] for f in FEATURE_SETS[feat]])
        t_prep = time.perf_counter() - t0
        for name in config.method_list:
            t0 = time.perf_counter()
            labels = methods.fit(name, prepared[feat], config.k, seed=config.seed, prepared=True)
            row: dict[str, object] = {
                "method": name,
                "features": feat,
                "seconds": round(time.perf_counter() - t0 + t_prep / len(config.method_list), 3),
            }
            if gt is not None:
                row.update(
                    {k: round(v, 2) for k, v in metrics.score_all(labels, gt, config.tolerance).items()}
                )
            rows.append(row)
            found[(name, feat)] = labels

    # best: on CMA-derived features when any were run (the question is whether they beat proprio)
    cma_rows = [r for r in rows if r["features"] != BASELINE_FEATURES] or rows
    best_row = max(cma_rows, key=_composite) if gt is not None else cma_rows[0]
    best_key = (str(best_row["method"]), str(best_row["features"]))
    best_labels = found[best_key]
    best: dict[str, object] = {"method": best_key[0], "features": best_key[1], "metrics": best_row}
    if gt is not None:
        baseline = [r for r in rows if r["features"] == BASELINE_FEATURES and r["method"] == best_key[0]]
        if baseline and best_key[1] != BASELINE_FEATURES:
            best["baseline_proprio"] = baseline[0]
            best["beats_proprio"] = _composite(best_row) > _composite(baseline[0])
        flat_gt = np.concatenate(gt)
        # context for MoF: the share of the commonest primitive (Screw dominates expert demos)
        best["mof_majority_class"] = round(100.0 * float(np.bincount(flat_gt).max() / len(flat_gt)), 2)
        mapping = metrics.hungarian_map(np.concatenate(best_labels), flat_gt)
        prim_names = list(att.meta.get("primitive_names") or names.PRIMITIVES)  # type: ignore[arg-type]
        best["matched_primitives"] = {
            f"skill{c}": prim_names[g] if g < len(prim_names) else str(g) for c, g in sorted(mapping.items())
        }

    files: dict[str, str] = {}
    source = str(att.meta.get("source", ""))
    files["labels"] = str(
        io.save_labels(
            config.out,
            dict(zip(att.demos, best_labels, strict=True)),
            source=source,
            source_fingerprint=str(att.meta.get("source_fingerprint", "")) or None,
            method=best_key[0],
            k=config.k,
            features=best_key[1],
            attention=str(config.attention),
            extra={
                "matched_primitives": best.get("matched_primitives", {}),
                "metrics": best_row,
                "config": config.to_dict(),
            },
        )
    )

    timings["methods"] = time.perf_counter() - t_start - timings["read"]
    t0 = time.perf_counter()
    selection = None
    ks = [k for k in config.select_ks if 2 <= k <= min(lengths)]
    if ks:
        selection = methods.select_k(prepared[best_key[1]], ks, seed=config.seed)
        selection["features"] = best_key[1]
        selection["k_given"] = config.k

    timings["select_k"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    split = []
    if gt is not None and "proprio" in att.arrays:
        for k_split in config.split_ks:
            if k_split <= min(lengths):
                lab = methods.fit("kmeans", prepared[best_key[1]], k_split, seed=config.seed, prepared=True)
                split.append(screw_split(lab, gt, att.get("proprio"), k_split, best_key[1]))

    timings["screw_split"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = SegmentResults(config.to_dict(), rows, best, selection, split, files)
    _write_reports(results, figures, files)
    if config.tsne_points and "embedding" in prepared:
        files["tsne"] = str(
            plot_tsne(
                prepared["embedding"], gt, found.get((best_key[0], "embedding"), best_labels), figures, config
            )
        )
    if gt is not None:
        files["ribbons"] = str(plot_ribbons(att.demos, gt, found, best_key[1], config.method_list, figures))
    timings["figures"] = time.perf_counter() - t0
    results.timings = {k: round(v, 2) for k, v in timings.items()}
    results.seconds = round(time.perf_counter() - t_start, 2)
    (figures / "segment_results.json").write_text(json.dumps(results.to_dict(), indent=2))
    return results


# ---- Screw split --------------------------------------------------------------------------------


def screw_split(
    labels: Sequence[np.ndarray],
    gt: Sequence[np.ndarray],
    proprio: Sequence[np.ndarray],
    k: int,
    features: str,
) -> dict[str, object]:
    """Where the expert's Screw frames go under frame-wise k-means with k clusters, and whether the
    split follows the gripper: per cluster, its share of Screw frames and the share of those with the
    gripper closed (width below the midpoint between the smallest and largest width seen in Screw);
    ``gripper_agreement`` = accuracy of predicting open/closed from the cluster id alone (majority per
    cluster) among Screw frames, against ``gripper_majority`` (always the commoner state)."""
    lab = np.concatenate(labels)
    is_screw = np.concatenate(gt) == SCREW
    width = np.concatenate([p[:, names.PROPRIO_SLICES["gripper_width"]].ravel() for p in proprio])
    if not is_screw.any():
        return {"k": k, "features": features, "screw_frames": 0}
    w = width[is_screw]
    closed = w < 0.5 * (w.min() + w.max())
    c = lab[is_screw]
    clusters = []
    correct = 0
    for cid in np.unique(c):
        m = c == cid
        share_closed = float(closed[m].mean())
        correct += int(max(closed[m].sum(), (~closed[m]).sum()))
        clusters.append(
            {
                "cluster": int(cid),
                "share_of_screw": round(float(m.mean()), 4),
                "share_gripper_closed": round(share_closed, 4),
                "mean_gripper_width": round(float(w[m].mean()), 5),
                "share_of_cluster_in_screw": round(float(m.sum() / (lab == cid).sum()), 4),
            }
        )
    clusters.sort(key=lambda r: -r["share_of_screw"])  # type: ignore[operator]
    main = [r for r in clusters if r["share_of_screw"] >= 0.1]  # type: ignore[operator]
    return {
        "k": k,
        "features": features,
        "screw_frames": int(is_screw.sum()),
        "clusters": clusters,
        "n_main_clusters": len(main),
        "gripper_agreement": round(correct / len(c), 4),
        "gripper_majority": round(float(max(closed.mean(), 1 - closed.mean())), 4),
    }


# ---- reports and figures ------------------------------------------------------------------------

TABLE_KEYS = (
    "method",
    "features",
    "mof",
    "mof_per_demo",
    "ari",
    "nmi",
    "edit",
    "f1@10",
    "f1@25",
    "f1@50",
    "boundary_precision",
    "boundary_recall",
    "n_segments_per_demo",
    "seconds",
)


def _write_reports(results: SegmentResults, figures: Path, files: dict[str, str]) -> None:
    keys = [k for k in TABLE_KEYS if any(k in r for r in results.rows)]
    with open(figures / "segment_table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(results.rows)
    lines = [
        f"# Segmentation, k={results.config['k']}",
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ]
    for r in results.rows:
        lines.append("| " + " | ".join(str(r.get(k, "")) for k in keys) + " |")
    b = results.best
    lines += ["", f"Best: **{b['method']}** on **{b['features']}** (labels in `{files['labels']}`)."]
    if "beats_proprio" in b:
        lines.append(f"Beats the same method on raw proprioception: {b['beats_proprio']}.")
    if "mof_majority_class" in b:
        lines.append(f"MoF of labelling every frame with the commonest primitive: {b['mof_majority_class']}.")
    if "matched_primitives" in b:
        lines.append(
            "Hungarian match: " + ", ".join(f"{s} -> {p}" for s, p in b["matched_primitives"].items())
        )
    sel = results.model_selection
    if sel:
        lines += [
            "",
            f"## Model selection for k (features {sel['features']}, given k={sel['k_given']})",
            "",
            f"best k: BIC {sel['best_bic']}, elbow {sel['best_elbow']}, silhouette {sel['best_silhouette']}",
            "",
            "| k | ordered SSE | BIC | k-means silhouette |",
            "|---|---|---|---|",
        ]
        for r in sel["rows"]:  # type: ignore[union-attr]
            lines.append(f"| {r['k']} | {r['sse']:.1f} | {r['bic']:.1f} | {r['silhouette']:.3f} |")
    for s in results.screw_split:
        if not s.get("screw_frames"):
            continue
        lines += [
            "",
            f"## Screw split, frame-wise k-means k={s['k']} on {s['features']}",
            "",
            f"{s['n_main_clusters']} clusters hold >= 10 % of Screw frames; cluster id predicts gripper "
            f"open/closed with accuracy {s['gripper_agreement']:.3f} (majority {s['gripper_majority']:.3f}).",
            "",
            "| cluster | share of Screw | gripper closed | mean width (m) | cluster frames in Screw |",
            "|---|---|---|---|---|",
        ]
        for c in s["clusters"]:  # type: ignore[union-attr]
            lines.append(
                f"| {c['cluster']} | {c['share_of_screw']:.3f} | {c['share_gripper_closed']:.3f} | "
                f"{c['mean_gripper_width']:.4f} | {c['share_of_cluster_in_screw']:.3f} |"
            )
    (figures / "segment_table.md").write_text("\n".join(lines) + "\n")
    files["table_csv"] = str(figures / "segment_table.csv")
    files["table_md"] = str(figures / "segment_table.md")


def _plt():  # noqa: ANN202 - matplotlib module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    return plt


def plot_tsne(
    x: Sequence[np.ndarray],
    gt: Sequence[np.ndarray] | None,
    found: Sequence[np.ndarray],
    figures: Path,
    config: SegmentConfig,
) -> Path:
    """t-SNE of (PCA-reduced) embeddings of a random subsample of frames, coloured by expert label
    and by found segment. Returns the PNG path."""
    from sklearn.manifold import TSNE  # slow to import: only the t-SNE figure needs it

    plt = _plt()
    flat = np.concatenate(x)
    rng = np.random.default_rng(config.seed)
    idx = np.sort(rng.choice(len(flat), size=min(len(flat), config.tsne_points), replace=False))
    emb = TSNE(
        n_components=2,
        perplexity=min(30.0, max(2.0, (len(idx) - 1) / 3)),
        init="pca",
        random_state=config.seed,
    ).fit_transform(flat[idx])
    panels = [("found segment", np.concatenate(found)[idx], [f"skill{i}" for i in range(config.k)])]
    if gt is not None:
        panels.insert(0, ("expert primitive", np.concatenate(gt)[idx], list(names.PRIMITIVES)))
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 5), squeeze=False)
    for ax, (title, lab, lab_names) in zip(axes[0], panels, strict=True):
        for c in np.unique(lab):
            m = lab == c
            ax.scatter(emb[m, 0], emb[m, 1], s=4, label=lab_names[c] if c < len(lab_names) else str(c))
        ax.set_title(f"t-SNE of CMA embeddings: {title}")
        ax.legend(markerscale=3, fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    path = figures / "tsne_embedding.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ribbons(
    demos: Sequence[str],
    gt: Sequence[np.ndarray],
    found: dict[tuple[str, str], list[np.ndarray]],
    features: str,
    method_list: Sequence[str],
    figures: Path,
    n_demos: int = 4,
) -> Path:
    """Per demo (the first ``n_demos``): the expert labels and each method's segments on ``features``
    as colour ribbons over time (segment ids Hungarian-mapped to expert ids so colours agree)."""
    plt = _plt()
    rows = [m for m in method_list if (m, features) in found]
    n = min(n_demos, len(demos))
    fig, axes = plt.subplots(n, 1, figsize=(10, 0.45 * (len(rows) + 1) * n + 0.6), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for i in range(n):
        ax = axes[i, 0]
        strips = [gt[i]]
        for m in rows:
            mapping = metrics.hungarian_map(np.concatenate(found[(m, features)]), np.concatenate(gt))
            strips.append(metrics.apply_map(found[(m, features)][i], mapping))
        img = np.stack(strips)
        colours = np.where(img[..., None] >= 0, cmap(np.clip(img, 0, 9) % 10)[..., :3], 0.85)
        ax.imshow(colours, aspect="auto", interpolation="nearest")
        ax.set_yticks(range(len(strips)), ["expert", *rows], fontsize=7)
        ax.set_title(f"{demos[i]} ({features})", fontsize=8)
    axes[-1, 0].set_xlabel("step")
    fig.tight_layout()
    path = figures / "segments_ribbons.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
