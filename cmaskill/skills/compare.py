"""The paper's comparison: per-primitive validation loss of the skill policies against the
whole-trajectory (baseline) policy on the SAME validation windows with the SAME diffusion noise.

For every validation window (one per demo step, mask/valid) we know its expert primitive p and its
skill label l (equal to p with expert labels). The skill side of the comparison is the policy of skill l
(the policy a perfect selector would run there), the baseline side is the one flat policy. Windows are
grouped by (p, l) and batched identically for both; each batch and noise draw has its own seeded
generator (``window_losses``), so both policies are scored on identical noisy inputs. The EMA
weights (the ones used at inference) are scored. At most ``compare_windows`` windows are
used per (primitive, skill) group, evenly spaced, each scored with ``compare_draws`` noise draws
(the diffusion loss of one window varies a lot with its noise and step; several draws make the
per-primitive figures precise enough to tell differences of a few per cent). Each ratio comes with a
95 % interval from the paired per-window differences, the validation demos taken as the independent
units.

Outputs: ``comparison.csv`` / ``comparison.md`` (per primitive, and per skill label when the labels are
not the expert's) and ``comparison.png`` (validation-loss curves over the share of each policy's
budget spent, from the runs' metrics.csv; at share 1 the skills together have used the same total
steps as the baseline).

Runs trained with ``--deliberate skip`` never imitate the steps of a deliberate mistake
(collect --recovery): when either side was, the windows whose executed actions include such a step
are left out of the comparison for both (``deliberate_skip_steps``), so it scores only windows both
sides were trained to imitate.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import t as student_t
from torch.utils.data import DataLoader, Subset

from cmaskill.data.dataset import WindowDataset
from cmaskill.errors import UserError
from cmaskill.policy import DiffusionPolicy, read_policy_config, resolve_policy_dir
from cmaskill.skills.labels import SkillLabels, mask, open_demo_file
from cmaskill_sim import names

BATCH = 64


def _groups(data: str, lab: SkillLabels) -> tuple[list[tuple[int, int]], list[str]]:
    """(expert primitive, skill label) pairs present in the validation demos, and primitive names."""
    with open_demo_file(data) as f:
        valid = mask(f, "valid")
        raw = f["data"].attrs.get("primitive_names")
        prim_names = list(json.loads(raw)) if raw is not None else list(names.PRIMITIVES)
        pairs = set()
        for d in valid:
            prim = f["data"][d]["primitive"][()].astype(np.int64)
            pairs |= set(zip(prim.tolist(), lab.labels[d].tolist(), strict=True))
    if not valid or not pairs:
        raise UserError(f"{data} has no validation demos (mask/valid); the comparison needs some")
    return sorted(pairs), prim_names


def spaced_batches(ds, at_most: int) -> list[dict]:
    """At most ``at_most`` evenly spaced windows of ``ds``, in order, as batches of ``BATCH`` (also the
    windows of ``cmaskill importance``)."""
    idx = sorted(set(np.linspace(0, len(ds) - 1, min(at_most, len(ds))).round().astype(int).tolist()))
    return list(DataLoader(Subset(ds, idx), batch_size=BATCH, shuffle=False, num_workers=0))


@torch.no_grad()
def window_losses(policy, batches: Sequence[dict], seed: int, draws: int) -> np.ndarray:
    """Loss of every window, averaged over ``draws`` noise draws; draw r of batch b is seeded
    ``seed + r * len(batches) + b`` so two policies (or one policy under two masks) given the same
    seed see identical noise."""
    out = np.zeros(sum(len(b["action"]) for b in batches))
    for r in range(draws):
        at = 0
        for b, batch in enumerate(batches):
            gen = torch.Generator(device=policy.device).manual_seed(seed + r * len(batches) + b)
            loss, _ = policy.compute_loss(batch, net=policy.ema_net, generator=gen, reduction="none")
            out[at : at + len(loss)] += loss.double().cpu().numpy()
            at += len(loss)
    return out / draws


def paired_difference(skill: np.ndarray, base: np.ndarray, demo: np.ndarray) -> dict[str, float]:
    """Mean of skill - baseline over windows, with a 95 % interval that treats the validation demos
    as the independent units (windows of one demo overlap and are correlated): cluster-robust
    standard error, Student t with (demos - 1) degrees of freedom. NaN bounds with fewer than 2 demos."""
    d = np.asarray(skill, float) - np.asarray(base, float)
    n, mean = len(d), float(d.mean())
    ids = np.unique(demo)
    g = len(ids)
    if g < 2:
        return {"diff": mean, "diff_low": math.nan, "diff_high": math.nan, "demos": g}
    resid = np.array([(d[demo == i] - mean).sum() for i in ids])
    se = math.sqrt(g / (g - 1) * float((resid**2).sum())) / n
    half = float(student_t.ppf(0.975, g - 1)) * se
    return {"diff": mean, "diff_low": mean - half, "diff_high": mean + half, "demos": g}


def score_policies(
    data: str,
    lab: SkillLabels,
    baseline,
    skill_policies: Sequence,
    per_group: int = 256,
    seed: int = 0,
    dataset_factory=None,
    draws: int = 1,
    skip_deliberate: int = 0,
) -> dict[str, Any]:
    """Losses of the baseline and the routed skill policies on identical windows and noise.

    Windows of each (expert primitive p, skill label l) group of mask/valid, at most ``per_group``
    evenly spaced ones, each scored with ``draws`` noise draws. Returns {"primitives": [row per
    expert primitive], "skills": [row per skill label]}, a row being {name, windows, demos,
    baseline_loss, skills_loss, ratio, ratio_low, ratio_high} (the ratio's 95 % interval from the
    paired per-window differences, see ``paired_difference``). ``skip_deliberate`` = k > 0 leaves out
    the windows whose first k actions include a deliberate-mistake step (WindowDataset's option).
    """
    if dataset_factory is None:
        dataset_factory = WindowDataset

    cfgs = [baseline.config, *[p.config for p in skill_policies]]
    if len({(c.obs_steps, c.horizon) for c in cfgs}) != 1:
        raise UserError("the baseline and skill policies use different obs_steps/horizon; cannot compare")
    mods = [m for m in names.MODALITIES if any(m in c.modalities for c in cfgs)]
    pairs, prim_names = _groups(data, lab)
    acc: dict[str, list] = defaultdict(list)  # name -> [(baseline losses, skill losses, demo ids)]
    batch_seed = seed
    # passed only when used, so a dataset_factory without the option (the tests' fakes) still works
    only = {"skip_deliberate": int(skip_deliberate)} if skip_deliberate else {}
    for p, lbl in pairs:
        ds = dataset_factory(
            path=data,
            modalities=mods,
            mask="valid",
            obs_steps=cfgs[0].obs_steps,
            horizon=cfgs[0].horizon,
            primitives=[p],
            labels=None if lab.is_expert else lab.labels,
            label_subset=[lbl],
            **only,
        )
        if len(ds) == 0:
            continue
        batches = spaced_batches(ds, per_group)
        demo = np.concatenate([np.asarray(b["demo_index"]) for b in batches])
        base = window_losses(baseline, batches, batch_seed, draws)
        skill = window_losses(skill_policies[lbl], batches, batch_seed, draws)
        batch_seed += len(batches) * draws
        for key in (f"p:{prim_names[p]}", f"s:{lab.skill_names[lbl]}"):
            acc[key].append((base, skill, demo))

    def row(key: str, name: str) -> dict[str, Any]:
        base, skill, demo = (np.concatenate(parts) for parts in zip(*acc[key], strict=True))
        b, k = float(base.mean()), float(skill.mean())
        ci = paired_difference(skill, base, demo)
        return {
            "name": name,
            "windows": len(base),
            "demos": ci["demos"],
            "baseline_loss": b,
            "skills_loss": k,
            "ratio": k / b if b > 0 else math.nan,
            "ratio_low": 1 + ci["diff_low"] / b if b > 0 else math.nan,
            "ratio_high": 1 + ci["diff_high"] / b if b > 0 else math.nan,
        }

    prims = [row(f"p:{n}", n) for n in prim_names if f"p:{n}" in acc]
    skills = [row(f"s:{n}", n) for n in lab.skill_names if f"s:{n}" in acc]
    return {"primitives": prims, "skills": skills, "draws": draws, "skip_deliberate": int(skip_deliberate)}


def deliberate_skip_steps(*policies) -> int:
    """The k for ``score_policies(skip_deliberate=k)``: 0 when every policy imitated the deliberate
    mistakes' steps (``--deliberate keep``, the default), else the largest n_action_steps (a window is
    left out when the executed actions of any side include a marked step)."""
    skipping = [p for p in policies if p.metadata.get("train_config", {}).get("deliberate") == "skip"]
    return max((int(p.config.n_action_steps) for p in policies), default=0) if skipping else 0


def write_tables(result: dict[str, Any], out: Path, expert: bool) -> None:
    """comparison.csv and comparison.md."""
    rows = [("primitive", r) for r in result["primitives"]]
    if not expert:
        rows += [("skill", r) for r in result["skills"]]
    with open(out / "comparison.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "group",
                "name",
                "windows",
                "demos",
                "baseline_loss",
                "skills_loss",
                "ratio",
                "ratio_low",
                "ratio_high",
                "skills_better",
            ]
        )
        for g, r in rows:
            w.writerow(
                [
                    g,
                    r["name"],
                    r["windows"],
                    r["demos"],
                    f"{r['baseline_loss']:.6f}",
                    f"{r['skills_loss']:.6f}",
                    f"{r['ratio']:.4f}",
                    f"{r['ratio_low']:.4f}",
                    f"{r['ratio_high']:.4f}",
                    int(r["skills_loss"] < r["baseline_loss"]),
                ]
            )
    prims = result["primitives"]
    wins = sum(r["skills_loss"] < r["baseline_loss"] for r in prims)
    sure_lower = sum(r["ratio_high"] < 1 for r in prims)
    sure_higher = sum(r["ratio_low"] > 1 for r in prims)
    lines = [
        "| group | name | windows | demos | baseline loss | skill loss | skill/baseline | 95 % interval |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for g, r in rows:
        lines.append(
            f"| {g} | {r['name']} | {r['windows']} | {r['demos']} | {r['baseline_loss']:.4f} | "
            f"{r['skills_loss']:.4f} | {r['ratio']:.3f} | {r['ratio_low']:.3f}–{r['ratio_high']:.3f} |"
        )
    lines.append("")
    lines.append(
        f"Skill policies lower on {wins} of {len(prims)} primitives; the 95 % interval of the ratio lies "
        f"below 1 on {sure_lower} and above 1 on {sure_higher}."
    )
    lines.append(
        f"Every window is scored with {result.get('draws', 1)} noise draw(s), the same for both sides; the "
        "interval comes from the paired per-window differences with the validation demos as the "
        "independent units (cluster-robust standard error, t with demos - 1 degrees of freedom)."
    )
    if result.get("skip_deliberate"):
        lines.append(
            f"Windows whose first {result['skip_deliberate']} actions include a step of a deliberate mistake "
            "(collect --recovery) are left out: a side was trained with --deliberate skip, so only windows "
            "both sides were trained to imitate are scored."
        )
    (out / "comparison.md").write_text("\n".join(lines) + "\n")


def _read_curve(run_dir: Path, column: str = "val_loss") -> tuple[np.ndarray, np.ndarray]:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        return np.zeros(0), np.zeros(0)
    steps, vals = [], []
    with open(path) as fh:
        for r in csv.DictReader(fh):
            v = r.get(column)
            if v not in (None, "", "nan"):
                steps.append(float(r["step"]))
                vals.append(float(v))
    return np.asarray(steps), np.asarray(vals)


def plot_curves(
    baseline_dir: Path | None,
    skill_dirs: Sequence[Path],
    skill_names: Sequence[str],
    skill_steps: Sequence[int],
    baseline_steps: int | None,
    out: Path,
    result: dict[str, Any] | None = None,
    column: str = "val_loss",
    init_steps: int = 0,
) -> Path:
    """comparison.png. Left: validation loss against total steps spent: a skill's step s is drawn at
    s / its_steps x total (all skills progress together, so at the right end the skill set has used
    the same total as the baseline); each skill on its own validation frames, the baseline on all.
    Skills started from an ``init_steps``-step run (``--init-from``) begin at that x.
    Right: the final per-primitive losses on identical windows and noise (``result``)."""
    import matplotlib  # heavy, and only the figure needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    total = baseline_steps or init_steps + int(sum(skill_steps))
    fig, axes = plt.subplots(1, 2 if result else 1, figsize=(12 if result else 7, 4.5), squeeze=False)
    ax = axes[0, 0]
    for d, n, s in zip(skill_dirs, skill_names, skill_steps, strict=True):
        x, y = _read_curve(d, column)
        if len(x):
            ax.plot(init_steps + x / s * (total - init_steps), y, marker=".", label=f"skill {n} (own frames)")
    if baseline_dir is not None:
        x, y = _read_curve(baseline_dir, column)
        if len(x):
            ax.plot(x, y, "k--", marker="o", lw=2, label="whole trajectory (all frames)")
    ax.set_xlabel("total optimiser steps spent (skills: their share of the budget x total)")
    ax.set_ylabel(f"validation loss ({column}, fixed noise)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    title = "learning curves at equal total budget"
    if init_steps:
        title += f" (skills start from the {init_steps}-step run)"
    ax.set_title(title, fontsize=10)
    if result:
        ax = axes[0, 1]
        rows = result["primitives"]
        x = np.arange(len(rows))
        ax.bar(x - 0.2, [r["baseline_loss"] for r in rows], 0.4, color="0.5", label="whole trajectory")
        # the ratio's 95 % interval drawn on the skill bar (baseline x [low, high])
        err = None
        if all(np.isfinite(r.get("ratio_low", math.nan)) for r in rows):
            err = np.array(
                [
                    [r["skills_loss"] - r["baseline_loss"] * r["ratio_low"] for r in rows],
                    [r["baseline_loss"] * r["ratio_high"] - r["skills_loss"] for r in rows],
                ]
            )
        ax.bar(
            x + 0.2,
            [r["skills_loss"] for r in rows],
            0.4,
            yerr=err,
            capsize=3,
            color="tab:blue",
            label="skill policies" + (" (95 % interval of the paired difference)" if err is not None else ""),
        )
        ax.set_xticks(x, [r["name"] for r in rows], rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("validation loss (same windows and noise)")
        ax.set_title("final validation loss per primitive", fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "comparison.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def compare_with_baseline(
    cfg, plans, lab: SkillLabels, out: Path, progress: bool = True, init_steps: int = 0
) -> dict[str, Any]:
    """Load the baseline and the trained skill policies, score them, write tables and the figure
    (``init_steps``: the steps of the run the skills started from, 0 for none)."""
    baseline = DiffusionPolicy.load(cfg.baseline, "cpu")
    skills = [DiffusionPolicy.load(out / p.dir, "cpu") for p in plans]
    result = score_policies(
        cfg.data,
        lab,
        baseline,
        skills,
        per_group=cfg.compare_windows,
        seed=cfg.seed,
        draws=cfg.compare_draws,
        skip_deliberate=deliberate_skip_steps(baseline, *skills),
    )
    write_tables(result, out, lab.is_expert)
    meta = read_policy_config(cfg.baseline).get("metadata", {})
    base_dir = (
        resolve_policy_dir(cfg.baseline).parent
        if (Path(cfg.baseline) / "policy").is_dir()
        else Path(cfg.baseline)
    )
    plot_curves(
        base_dir,
        [out / p.dir for p in plans],
        [p.name for p in plans],
        [p.steps for p in plans],
        int(meta.get("steps_trained") or 0) or None,
        out,
        result,
        init_steps=init_steps,
    )
    if progress:
        print((out / "comparison.md").read_text())
    return result
