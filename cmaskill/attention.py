"""``cmaskill attend``: run every step of chosen demos through a trained policy's Cross-Modality
Attention (CMA) and store, per step, the attention, the importance derived from it and the CMA
embedding; summarise how the attention differs across the expert's primitives.

Importance (the derivation the README states)
---------------------------------------------
Let ``A`` (L x L) be the last CMA layer's attention softmax(QK^T / sqrt(d_k)) averaged over heads, for
the L = To * N tokens of one observation window (To observation steps x N modalities, step-major);
row i holds how query token i distributes its attention over key tokens, so each row sums to 1.

- token importance ``a_j = (1/L) * sum_i A[i, j]``: the attention key token j receives, averaged over
  all query tokens. Because each row sums to 1, ``sum_j a_j = 1``.
- modality importance ``w_m = sum_{j : modality(j) = m} a_j`` (summed over the To observation steps):
  the share of attention that modality m receives; ``sum_m w_m = 1``.
- observation-step importance ``s_t = sum_{j : step(j) = t} a_j`` (summed over modalities).

"Patterns differ across primitives" is measured as the accuracy of predicting the expert primitive
of a frame from its attention alone (the flattened matrix ``A``, L*L values; also from the N modality
importances), with a logistic regression cross-validated by demo (GroupKFold: no demo is in both
train and test), against chance (the majority class share) and against the same pipeline trained
on shuffled labels.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill.segment import io
from cmaskill_sim import names

IMPORTANCE_DERIVATION = (
    "A = last CMA layer attention averaged over heads (rows = queries, sum to 1); token importance "
    "a_j = mean_i A[i, j] (sums to 1); modality importance = sum of a_j over the obs steps of that "
    "modality; obs-step importance = sum of a_j over modalities"
)


@dataclass
class AttendConfig:
    """Settings of one ``cmaskill attend`` run (JSON-able)."""

    policy: str = helped(help="Trained policy: a `cmaskill train --out` run dir or its policy/.")
    data: str = helped(help="Demo file (HDF5) whose demos are run through the policy's CMA.")
    demos: str = helped("all", help="all, valid, train, or demo indices like 0,3,7.")
    out: str = helped("attention.h5", help="Attention file to write.")
    figures: str | None = helped(
        None, help="Folder for figures and tables (default: <out folder>/attention_report)."
    )
    batch_size: int = helped(64, help="Observation windows per forward pass.")
    max_heatmaps: int = 6  # per-demo heatmap figures written (the first demos)
    cv_folds: int = 5  # GroupKFold folds (by demo) for the primitive-from-attention accuracy
    cv_max_frames: int = 8000  # frames subsampled for the classifier (keeps it to seconds)
    seed: int = helped(0, help="Seed of the classifier's subsampling and label shuffling.")
    device: str = helped("cpu", help="Torch device: cpu or cuda.")
    untrained_control: bool = helped(
        True, help="Also score an untrained copy's attention (a second pass over the demos)."
    )

    def __post_init__(self) -> None:
        for name in ("batch_size", "cv_folds", "cv_max_frames"):
            if getattr(self, name) < 1 or (name == "cv_folds" and self.cv_folds < 2):
                raise UserError(f"AttendConfig.{name}={getattr(self, name)} is too small")
        if self.max_heatmaps < 0:
            raise UserError(f"AttendConfig.max_heatmaps={self.max_heatmaps} must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class AttendResults:
    """What ``attend`` wrote and the summary statistics."""

    out: str
    demos: list[str]
    modalities: list[str]
    per_primitive: dict[str, dict[str, float]]  # primitive -> modality -> mean importance
    classification: dict[str, Any]
    files: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---- inputs -------------------------------------------------------------------------------------


def select_demos(data_path: str | Path, demos: str) -> list[str]:
    """Demo names for ``demos`` = all | valid | train | "0,3,7" | "demo_0,demo_3" (file order)."""
    with h5py.File(data_path, "r") as f:
        if "data" not in f:
            raise UserError(f"{data_path} has no 'data' group; not a demo file from `cmaskill collect`")
        available = sorted(f["data"].keys(), key=lambda d: (len(d), d))
        if demos == "all":
            return available
        if demos in ("valid", "train"):
            if "mask" not in f or demos not in f["mask"]:
                raise UserError(f"{data_path} has no mask/{demos}; use --demos all or a list like 0,3,7")
            chosen = {v.decode() if isinstance(v, bytes) else str(v) for v in f["mask"][demos][()]}
            return [d for d in available if d in chosen]
    out = []
    for item in (s.strip() for s in demos.split(",")):
        if not item:
            continue
        name = f"demo_{item}" if item.isdigit() else item
        if name not in available:
            raise UserError(
                f"--demos: {item!r} is not a demo of {data_path} (it has {len(available)}: "
                f"{available[0] if available else '-'}..{available[-1] if available else '-'}); "
                "use all, valid, or indices like 0,3,7"
            )
        out.append(name)
    if not out:
        raise UserError(f"--demos {demos!r} selects no demo; use all, valid, or indices like 0,3,7")
    return out


def _policy_spec(policy: Any) -> tuple[list[str], int]:
    cfg = getattr(policy, "config", policy)
    return list(cfg.modalities), int(cfg.obs_steps)


def iter_windows(dataset: Any, demo: str, batch_size: int) -> Iterator[dict[str, Any]]:
    """Observation windows of every step of one demo, in step order and batches: {modality: (B, To, ...)}.

    dataset: a ``WindowDataset`` opened with ``mask=None`` (window t holds obs steps t-To+1..t,
    clamped at 0: the repeat-padding the policy's own observation queue uses at episode start).
    """
    from torch.utils.data import DataLoader, Subset  # torch: loaded only when attention is computed

    i = dataset.demo_keys.index(demo)
    idx = np.flatnonzero(dataset.steps[:, 0] == i)  # items of demo i, t ascending
    loader = DataLoader(Subset(dataset, idx.tolist()), batch_size=batch_size, shuffle=False, num_workers=0)
    for batch in loader:
        yield batch["obs"]


def _run_demo(
    policy: Any, dataset: Any, demo: str, batch_size: int
) -> tuple[np.ndarray, np.ndarray, tuple[list[str], list[int]]]:
    """All steps of one demo through ``policy.attention``: weights (T, L, L), flat embedding (T, L*D),
    and (token_modalities, token_steps)."""
    weights, embedding = [], []
    tokens_meta: tuple[list[str], list[int]] | None = None
    for window in iter_windows(dataset, demo, batch_size):
        att = policy.attention(window)
        w, e = _np(att.weights).astype(np.float32), _np(att.embedding).astype(np.float32)
        weights.append(w)
        embedding.append(e.reshape(len(e), -1))
        tokens_meta = (list(att.token_modalities), [int(s) for s in att.token_steps])
    assert tokens_meta is not None, f"{demo} has no steps"
    return np.concatenate(weights), np.concatenate(embedding), tokens_meta


def untrained_copy(policy: Any, seed: int = 0) -> Any:
    """The control for "attention differs across primitives": the same policy (architecture,
    normaliser, frozen pretrained trunk and buffers) with every trainable weight freshly initialised.
    If an untrained CMA's attention predicts the primitive as well, the pattern comes from the inputs
    alone, not from what the policy learned."""
    import copy  # (with torch below: loaded only when attention is computed)

    import torch

    from cmaskill.policy import PolicyNetwork

    fresh = copy.deepcopy(policy)
    torch.manual_seed(seed)
    net = PolicyNetwork(policy.config, policy.shape_meta).to(policy.device)
    trained = policy.ema_net.state_dict()
    trainable = {n for n, p in policy.net.named_parameters() if p.requires_grad}
    # keep what training never changes (frozen trunk parameters, buffers such as BN statistics)
    keep = {k: v for k, v in trained.items() if k not in trainable}
    net.load_state_dict(keep, strict=False)
    fresh.net = net
    fresh.ema_net = copy.deepcopy(net).requires_grad_(False).eval()
    return fresh.eval()


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def importance(
    weights: np.ndarray,
    token_modalities: Sequence[str],
    token_steps: Sequence[int],
    modalities: Sequence[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Token, modality and obs-step importance from attention weights (see module docstring).

    weights: (B, L, L), rows = queries summing to 1. Returns (B, L), (B, M), (B, To); each row sums to 1.
    """
    tok = weights.mean(axis=1)
    tm = np.asarray(token_modalities)
    ts = np.asarray(token_steps)
    mod = np.stack([tok[:, tm == m].sum(axis=1) for m in modalities], axis=1)
    steps = np.stack([tok[:, ts == s].sum(axis=1) for s in sorted(set(token_steps))], axis=1)
    return tok, mod, steps


# ---- main ---------------------------------------------------------------------------------------


def load_policy(path: str | Path, device: str = "cpu") -> Any:
    """Load a trained DiffusionPolicy from a checkpoint dir (UserError if it is not one)."""
    from cmaskill.policy import DiffusionPolicy  # torch: loaded only when attention is computed

    return DiffusionPolicy.load(path, device=device)


def run_attend(config: AttendConfig) -> AttendResults:
    """``cmaskill attend``: load the policy named in ``config`` and run :func:`attend`."""
    policy = load_policy(config.policy, config.device)
    control = untrained_copy(policy, config.seed) if config.untrained_control else None
    return attend(
        policy,
        config.data,
        demos=config.demos,
        out=config.out,
        figures_dir=config.figures,
        batch_size=config.batch_size,
        max_heatmaps=config.max_heatmaps,
        cv_folds=config.cv_folds,
        cv_max_frames=config.cv_max_frames,
        seed=config.seed,
        policy_name=str(config.policy),
        control_policy=control,
    )


def attend(
    policy: Any,
    data_path: str | Path,
    demos: str = "all",
    out: str | Path = "attention.h5",
    figures_dir: str | Path | None = None,
    *,
    batch_size: int = 64,
    max_heatmaps: int = 6,
    cv_folds: int = 5,
    cv_max_frames: int = 8000,
    seed: int = 0,
    policy_name: str = "",
    control_policy: Any | None = None,
) -> AttendResults:
    """Run every step of the chosen demos through ``policy.attention`` and write the attention file.

    policy: anything with ``config.modalities``, ``config.obs_steps`` and ``attention(obs_window)``
    returning weights (B, L, L), embedding (B, L, D), token_modalities, token_steps.
    Returns the summary; files: ``out`` (layout in cmaskill.segment.io), and in ``figures_dir``
    heatmaps, bar chart, CSV/Markdown tables, attention_summary.json. ``control_policy`` (e.g.
    :func:`untrained_copy`) is run over the same steps and its attention scored the same way.
    """
    t_start = time.perf_counter()
    data_path = Path(data_path)
    if not data_path.is_file():
        raise UserError(f"--data {str(data_path)!r} does not exist")
    chosen = select_demos(data_path, demos)
    modalities, obs_steps = _policy_spec(policy)
    figures = Path(figures_dir) if figures_dir else Path(out).parent / "attention_report"
    figures.mkdir(parents=True, exist_ok=True)
    with h5py.File(data_path, "r") as f:
        data = f["data"]
        env_args = data.attrs.get("env_args", "{}")
        prim_names = data.attrs.get("primitive_names")
        prim_names = json.loads(prim_names) if prim_names is not None else list(names.PRIMITIVES)
        meta: dict[str, Any] = {
            "source": str(data_path.resolve()),
            "source_fingerprint": io.dataset_fingerprint(data_path),
            "env_args": env_args.decode() if isinstance(env_args, bytes) else str(env_args),
            "policy": policy_name or type(policy).__name__,
            "modalities": modalities,
            "obs_steps": obs_steps,
            "primitive_names": prim_names,
            "demos": chosen,
            "importance": IMPORTANCE_DERIVATION,
        }
        writer = io.AttentionWriter(out, meta)
        per_demo: dict[str, dict[str, np.ndarray]] = {}
        try:
            from cmaskill.data.dataset import WindowDataset  # torch: loaded only when attention is computed

            dataset = WindowDataset(data_path, modalities, mask=None, obs_steps=obs_steps, horizon=obs_steps)
            for demo in chosen:
                weights, embedding, tokens_meta = _run_demo(policy, dataset, demo, batch_size)
                tok, mod, steps = importance(weights, *tokens_meta, modalities)
                g = data[demo]
                arrays = {
                    "attention": weights,
                    "token_importance": tok.astype(np.float32),
                    "modality_importance": mod.astype(np.float32),
                    "step_importance": steps.astype(np.float32),
                    "embedding": embedding,
                }
                if "primitive" in g:
                    arrays["primitive"] = g["primitive"][()].astype(np.int64)
                if names.PROPRIO in g["obs"]:
                    arrays["proprio"] = g["obs"][names.PROPRIO][()].astype(np.float32)
                writer.add(demo, arrays)
                per_demo[demo] = {k: v for k, v in arrays.items() if k != "embedding"}
            writer.set_attr("token_modalities", tokens_meta[0])
            writer.set_attr("token_steps", tokens_meta[1])
            summary = summarise(per_demo, modalities, prim_names, cv_folds, cv_max_frames, seed)
            if control_policy is not None and "accuracy_attention" in summary["classification"]:
                att_c, mod_c = [], []
                for demo in chosen:
                    w, _, meta_c = _run_demo(control_policy, dataset, demo, batch_size)
                    att_c.append(w.reshape(len(w), -1))
                    mod_c.append(importance(w, *meta_c, modalities)[1])
                c = classify_primitives(
                    np.concatenate(att_c),
                    np.concatenate(mod_c),
                    np.concatenate([per_demo[d]["primitive"] for d in chosen]),
                    np.concatenate([np.full(len(a), i) for i, a in enumerate(att_c)]),
                    cv_folds,
                    cv_max_frames,
                    seed,
                )
                summary["classification"]["accuracy_attention_untrained"] = c["accuracy_attention"]
                summary["classification"]["accuracy_modality_importance_untrained"] = c[
                    "accuracy_modality_importance"
                ]
            writer.set_attr("summary", summary)
        except BaseException:
            writer.abort()
            raise
        writer.close()

    files = {"attention": str(out)}
    files.update(write_attention_reports(per_demo, modalities, prim_names, summary, figures, max_heatmaps))
    results = AttendResults(
        str(out),
        chosen,
        modalities,
        summary["per_primitive"],
        summary["classification"],
        files,
        round(time.perf_counter() - t_start, 2),
    )
    (figures / "attention_summary.json").write_text(json.dumps(results.to_dict(), indent=2))
    files["summary"] = str(figures / "attention_summary.json")
    return results


# ---- statistics ---------------------------------------------------------------------------------


def summarise(
    per_demo: Mapping[str, Mapping[str, np.ndarray]],
    modalities: Sequence[str],
    prim_names: Sequence[str],
    cv_folds: int = 5,
    cv_max_frames: int = 8000,
    seed: int = 0,
) -> dict[str, Any]:
    """Per-primitive mean (and std) modality and obs-step importance, and the classification test."""
    demos = list(per_demo)
    mod = np.concatenate([per_demo[d]["modality_importance"] for d in demos])
    steps = np.concatenate([per_demo[d]["step_importance"] for d in demos])
    out: dict[str, Any] = {
        "per_primitive": {},
        "per_primitive_std": {},
        "per_primitive_steps": {},
        "frames": {},
    }
    if not all("primitive" in per_demo[d] for d in demos):
        out["classification"] = {"note": "the demo file has no primitive labels"}
        return out
    prim = np.concatenate([per_demo[d]["primitive"] for d in demos])
    for p in np.unique(prim):
        m = prim == p
        name = prim_names[p] if p < len(prim_names) else str(p)
        out["per_primitive"][name] = {mm: float(v) for mm, v in zip(modalities, mod[m].mean(0), strict=True)}
        out["per_primitive_std"][name] = {
            mm: float(v) for mm, v in zip(modalities, mod[m].std(0), strict=True)
        }
        out["per_primitive_steps"][name] = [float(v) for v in steps[m].mean(0)]
        out["frames"][name] = int(m.sum())
    att = np.concatenate([per_demo[d]["attention"].reshape(len(per_demo[d]["attention"]), -1) for d in demos])
    groups = np.concatenate([np.full(len(per_demo[d]["attention"]), i) for i, d in enumerate(demos)])
    out["classification"] = classify_primitives(att, mod, prim, groups, cv_folds, cv_max_frames, seed)
    return out


def classify_primitives(
    attention: np.ndarray,
    modality_importance: np.ndarray,
    primitive: np.ndarray,
    groups: np.ndarray,
    cv_folds: int = 5,
    max_frames: int = 8000,
    seed: int = 0,
) -> dict[str, Any]:
    """Grouped-CV accuracy of predicting the primitive from attention alone.

    attention: (N, L*L) flattened matrices; modality_importance: (N, M); primitive, groups (demo
    index): (N,). Reports accuracy from the matrix and from modality importance, the chance level
    (majority share) and the matrix pipeline trained on shuffled labels (permuted across frames).
    """
    # scikit-learn: slow to import, only the classifier needs it
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold, cross_val_score
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    n_groups = len(np.unique(groups))
    chance = float(np.bincount(primitive).max() / len(primitive))
    result: dict[str, Any] = {
        "chance_majority": round(chance, 4),
        "n_frames": int(len(primitive)),
        "n_demos": n_groups,
    }
    if n_groups < 2 or len(np.unique(primitive)) < 2:
        result["note"] = "needs at least 2 demos and 2 primitives for grouped cross-validation"
        return result
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(primitive), size=min(len(primitive), max_frames), replace=False))
    x_att, x_mod, y, g = attention[idx], modality_importance[idx], primitive[idx], groups[idx]
    cv = GroupKFold(n_splits=min(cv_folds, n_groups))

    def score(x: np.ndarray, labels: np.ndarray) -> float:
        model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=300))
        return float(np.mean(cross_val_score(model, x, labels, groups=g, cv=cv)))

    from threadpoolctl import threadpool_limits  # comes with scikit-learn, imported with it

    with threadpool_limits(1):  # small fits: one thread is faster than OpenMP/BLAS start-up on 2 cores
        result["accuracy_attention"] = round(score(x_att, y), 4)
        result["accuracy_modality_importance"] = round(score(x_mod, y), 4)
        result["accuracy_shuffled_labels"] = round(score(x_att, rng.permutation(y)), 4)
    result["features"] = {"attention": int(x_att.shape[1]), "modality_importance": int(x_mod.shape[1])}
    result["cv"] = (
        f"GroupKFold(n_splits={cv.get_n_splits()}) by demo, logistic regression on standardised features"
    )
    return result


# ---- figures and tables -------------------------------------------------------------------------


def _plt():  # noqa: ANN202 - matplotlib module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    return plt


def write_attention_reports(
    per_demo: Mapping[str, Mapping[str, np.ndarray]],
    modalities: Sequence[str],
    prim_names: Sequence[str],
    summary: Mapping[str, Any],
    figures: Path,
    max_heatmaps: int = 6,
) -> dict[str, str]:
    """Heatmaps (first ``max_heatmaps`` demos), per-primitive bar chart, CSV and Markdown tables."""
    plt = _plt()
    files: dict[str, str] = {}
    cmap = plt.get_cmap("tab10")
    for demo in list(per_demo)[:max_heatmaps]:
        mod = per_demo[demo]["modality_importance"]
        fig, (ax, band) = plt.subplots(
            2,
            1,
            figsize=(10, 0.45 * len(modalities) + 1.8),
            sharex=True,
            gridspec_kw={"height_ratios": [4, 1]},
            layout="constrained",
        )
        # colour range from the data (robust percentiles): importances often stay near 1/M
        lo, hi = np.percentile(mod, [1, 99])
        im = ax.imshow(
            mod.T, aspect="auto", interpolation="nearest", cmap="viridis", vmin=lo, vmax=max(hi, lo + 1e-6)
        )
        ax.set_yticks(range(len(modalities)), list(modalities))
        ax.set_title(f"{demo}: CMA attention received per modality (last layer, head mean)")
        fig.colorbar(im, ax=[ax, band], fraction=0.03, pad=0.01)
        if "primitive" in per_demo[demo]:
            prim = per_demo[demo]["primitive"]
            band.imshow(cmap(prim % 10)[None, :, :3], aspect="auto", interpolation="nearest")
            for p in np.unique(prim):
                ts = np.flatnonzero(prim == p)
                if len(ts) < 0.06 * len(prim):  # too narrow for its name
                    continue
                band.text(
                    ts.mean(),
                    0,
                    prim_names[p] if p < len(prim_names) else str(p),
                    ha="center",
                    va="center",
                    fontsize=7,
                )
        band.set_yticks([])
        band.set_xlabel("step")
        path = figures / f"heatmap_{demo}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files[f"heatmap_{demo}"] = str(path)

    per_prim = summary.get("per_primitive", {})
    if per_prim:
        prims = list(per_prim)
        fig, ax = plt.subplots(figsize=(1.4 * len(prims) + 2, 3.6))
        width = 0.8 / len(modalities)
        std = summary.get("per_primitive_std", {})
        for j, m in enumerate(modalities):
            vals = [per_prim[p][m] for p in prims]
            errs = [std.get(p, {}).get(m, 0.0) for p in prims]
            ax.bar(
                np.arange(len(prims)) + (j - (len(modalities) - 1) / 2) * width,
                vals,
                width,
                yerr=errs,
                label=m,
                capsize=2,
            )
        ax.set_xticks(range(len(prims)), prims, rotation=20, fontsize=8)
        ax.set_ylabel("mean attention received")
        ax.set_title("CMA attention per modality, by expert primitive")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = figures / "attention_per_primitive.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files["bar_chart"] = str(path)

        with open(figures / "attention_per_primitive.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["primitive", "frames", *modalities, *[f"{m}_std" for m in modalities]])
            for p in prims:
                w.writerow(
                    [
                        p,
                        summary["frames"][p],
                        *[f"{per_prim[p][m]:.4f}" for m in modalities],
                        *[f"{std[p][m]:.4f}" for m in modalities],
                    ]
                )
        files["table_csv"] = str(figures / "attention_per_primitive.csv")
        lines = [
            "# Mean CMA attention per modality, by expert primitive (mean ± std over frames)",
            "",
            "| primitive | frames | " + " | ".join(modalities) + " |",
            "|---|---|" + "---|" * len(modalities),
        ]
        for p in prims:
            cells = [f"{per_prim[p][m]:.3f} ± {std[p][m]:.3f}" for m in modalities]
            lines.append(f"| {p} | {summary['frames'][p]} | " + " | ".join(cells) + " |")
        c = summary.get("classification", {})
        if "accuracy_attention" in c:
            lines += [
                "",
                "## Does the attention pattern differ across primitives?",
                "",
                f"Accuracy of predicting the primitive from attention alone ({c['cv']}):",
                "",
                "| input | accuracy |",
                "|---|---|",
                f"| attention matrix ({c['features']['attention']} values) | {c['accuracy_attention']:.3f} |",
                f"| modality importance ({c['features']['modality_importance']} values) | {c['accuracy_modality_importance']:.3f} |",
                f"| attention matrix, shuffled labels | {c['accuracy_shuffled_labels']:.3f} |",
                *(
                    [
                        f"| attention matrix of the untrained policy | {c['accuracy_attention_untrained']:.3f} |",
                        "| modality importance of the untrained policy | "
                        f"{c['accuracy_modality_importance_untrained']:.3f} |",
                    ]
                    if "accuracy_attention_untrained" in c
                    else []
                ),
                f"| chance (majority class) | {c['chance_majority']:.3f} |",
            ]
        (figures / "attention_per_primitive.md").write_text("\n".join(lines) + "\n")
        files["table_md"] = str(figures / "attention_per_primitive.md")
    return files


def load_attention(path: str | Path, data_path: str | Path | None = None) -> io.AttentionFile:
    """Read an attention file without the (large) embeddings; ``.arrays['modality_importance'][demo]``
    is (T, M) in ``.modalities`` order. With ``data_path``, refuses a file of another dataset."""
    return io.read_attention(
        path,
        fields=(
            "attention",
            "token_importance",
            "modality_importance",
            "step_importance",
            "primitive",
            "proprio",
        ),
        data_path=data_path,
    )
