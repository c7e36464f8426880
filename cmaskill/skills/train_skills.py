"""``train-skills``: one diffusion policy per skill label, the skill selector, a manifest, and the
paper's comparison of per-skill policies against the whole-trajectory policy at equal total budget.

Output directory layout::

    out/
      train_skills.json      the TrainSkillsConfig of this run
      skill_<i>_<name>/      one ``cmaskill train`` run per skill (its config records the modalities)
      selector/              selector.safetensors + selector.json (validation accuracy in it)
      comparison.csv/.md     per-primitive validation loss: skill policies vs the baseline
      comparison.png         validation-loss curves over the share of the budget spent
      skills.json            the manifest HierarchicalPolicy.load reads; written last ("complete")
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.errors import UserError
from cmaskill.importance import read_importance
from cmaskill.policy import read_policy_config, resolve_policy_dir
from cmaskill.segment.io import dataset_fingerprint, read_attention
from cmaskill.skills.budget import matched_exposure, split_budget
from cmaskill.skills.compare import compare_with_baseline
from cmaskill.skills.config import TrainSkillsConfig
from cmaskill.skills.hierarchical import MANIFEST_FILE, MANIFEST_VERSION
from cmaskill.skills.labels import (
    SkillLabels,
    demo_names,
    frames_per_skill,
    mask,
    open_demo_file,
    read_arrays,
    resolve_labels,
)
from cmaskill.skills.selection import (
    SelectionRule,
    SkillSelection,
    select_from_importance,
    select_modalities,
)
from cmaskill.skills.selector import train_selector
from cmaskill.train import TrainConfig, lr_at, train
from cmaskill.train_config import PRESETS, preset_steps
from cmaskill_sim import names

CONFIG_FILE = "train_skills.json"
SKILL_FILE = "skill.json"  # in each skill dir: its plan (labels id, steps, modalities, selection)
SELECTION_RULE = (
    "keep modalities whose mean attention importance within the skill >= threshold "
    "(default 1/(2N)); see cmaskill.skills.selection"
)
IMPORTANCE_RULE = (
    "keep a modality unless masking it (in a modality-dropout policy) costs less than the tolerance of the "
    "skill's loss, and the dropped ones together too (default 0.02); see cmaskill.skills.selection"
)


def selection_rule(mode: str) -> str:
    """The rule a ``--modalities`` mode selects with, as saved in the manifest and each skill's file."""
    return IMPORTANCE_RULE if mode == "importance" else SELECTION_RULE


@dataclass
class SkillPlan:
    """What one skill policy is trained on."""

    index: int
    name: str
    dir: str
    modalities: list[str]
    steps: int
    train_frames: int
    valid_frames: int
    selection: dict | None = None


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in name)


def _file_modalities(f) -> list[str]:
    d0 = demo_names(f)[0]
    obs = f["data"][d0]["obs"]
    return [m for m in names.MODALITIES if m in obs]


def _check_baseline(cfg: TrainSkillsConfig) -> None:
    """The baseline must be a finished policy checkpoint; warn when it was trained on another file."""
    doc = read_policy_config(cfg.baseline)
    trained_on = doc.get("metadata", {}).get("data")
    if trained_on and Path(trained_on).resolve() != Path(cfg.data).resolve():
        print(f"warning: baseline {cfg.baseline} was trained on {trained_on}, not {cfg.data}")


def _baseline_steps(baseline: str) -> int:
    doc = read_policy_config(baseline)
    meta = doc.get("metadata", {})
    for key in ("steps_trained", "steps", "step"):
        if isinstance(meta.get(key), int) and meta[key] > 0:
            return int(meta[key])
    cfg_path = Path(baseline) / "config.json"
    if cfg_path.is_file():
        run = json.loads(cfg_path.read_text())
        for key in ("steps", "total_steps"):
            v = run.get(key) if isinstance(run, dict) else None
            if isinstance(v, int) and v > 0:
                return v
    raise UserError(f"cannot read the training steps of baseline {baseline}; pass --total-steps")


def flat_primitive_balance(cfg: TrainSkillsConfig) -> float:
    """The whole-trajectory run's primitive balance (``--budget matched``): the --baseline run's, else
    the --init-from run's, else the preset's."""
    for run in (cfg.baseline, cfg.init_from):
        if not run:
            continue
        doc_path = resolve_policy_dir(run).parent / "config.json"
        try:
            value = json.loads(doc_path.read_text())["resolved"]["primitive_balance"]
        except (OSError, ValueError, KeyError, TypeError):
            raise UserError(
                f"{doc_path} does not record the run's primitive balance (a `cmaskill train` run dir "
                "has it); --budget matched needs it, or use --budget equal"
            ) from None
        return float(value)
    return float(PRESETS[cfg.preset]["primitive_balance"])


def init_run_steps(cfg: TrainSkillsConfig) -> int:
    """Steps the --init-from run was trained for (0 without one)."""
    if not cfg.init_from:
        return 0
    steps = read_policy_config(cfg.init_from).get("metadata", {}).get("steps_trained")
    if not isinstance(steps, int) or steps < 1:
        raise UserError(
            f"--init-from {cfg.init_from} does not record its training steps; use a `cmaskill train` run"
        )
    return steps


def _plan(
    cfg: TrainSkillsConfig, f, lab: SkillLabels
) -> tuple[list[SkillPlan], int, list[SkillSelection] | None]:
    """Budget, modalities and frame counts per skill; every bad input is caught here, before training."""
    train_demos, valid_demos = mask(f, "train"), mask(f, "valid")
    train_frames = frames_per_skill(lab.labels, train_demos, lab.k)
    valid_frames = frames_per_skill(lab.labels, valid_demos, lab.k)
    empty = [f"{i} ({lab.skill_names[i]})" for i, n in enumerate(train_frames) if n == 0]
    if empty:
        raise UserError(
            f"skills {', '.join(empty)} have no training frames in mask/train; use other labels or more demos"
        )
    if cfg.baseline:
        _check_baseline(cfg)  # fail now, not after hours of training
    init_steps = init_run_steps(cfg)
    if cfg.total_steps is not None:
        total = int(cfg.total_steps)
    elif cfg.baseline:
        # equal budget: the init run's steps were spent on every skill's behalf
        total = _baseline_steps(cfg.baseline) - init_steps
        if total < 1:
            raise UserError(
                f"baseline {cfg.baseline} trained {total + init_steps} steps, no more than --init-from "
                f"{cfg.init_from} ({init_steps}): nothing is left for the skills; pass --total-steps"
            )
    elif init_steps:
        total = init_steps // 2  # the study's recipe: half the init run's steps again
    else:
        total = preset_steps(cfg.preset)
    if cfg.budget == "matched":
        exposure = matched_exposure(
            # a file without the expert's primitives was trained unbalanced (-1 = unknown)
            [
                f["data"][d]["primitive"][()]
                if "primitive" in f["data"][d]
                else np.full(len(lab.labels[d]), -1)
                for d in train_demos
            ],
            [lab.labels[d] for d in train_demos],
            lab.k,
            flat_primitive_balance(cfg),
        )
        steps = split_budget(total, exposure, "matched")
    else:
        steps = split_budget(total, train_frames, cfg.budget)
    have = _file_modalities(f)
    selections = None
    if cfg.modalities == "all":
        per_skill = [have] * lab.k
    elif cfg.modalities == "attention":
        selections = _select_from_attention(cfg, lab)
        per_skill = [s.modalities for s in selections]
    elif cfg.modalities == "importance":
        selections = _select_from_importance(cfg, lab)
        per_skill = [s.modalities for s in selections]
    else:
        per_skill = [[m for m in names.MODALITIES if m in cfg.modalities.split(",")]] * lab.k
    if cfg.init_from:
        init_mods = read_policy_config(cfg.init_from)["policy"].get("modalities")
        # a skill may see a subset of the init run's modalities (the others' weights are dropped)
        other = [lab.skill_names[i] for i, mods in enumerate(per_skill) if not set(mods) <= set(init_mods)]
        if other:
            raise UserError(
                f"--init-from {cfg.init_from} was trained on {init_mods}, but skills {other} would use "
                "modalities it lacks; pass --modalities within the init run's or drop --init-from"
            )
    for i, mods in enumerate(per_skill):
        lacking = [m for m in mods if m not in have]
        if lacking:
            raise UserError(
                f"skill {lab.skill_names[i]} needs modalities {lacking} that {cfg.data} lacks; it has {have}"
            )
    plans = [
        SkillPlan(
            index=i,
            name=lab.skill_names[i],
            dir=f"skill_{i}_{_safe_name(lab.skill_names[i])}",
            modalities=list(per_skill[i]),
            steps=steps[i],
            train_frames=train_frames[i],
            valid_frames=valid_frames[i],
            selection=None if selections is None else selections[i].to_dict(),
        )
        for i in range(lab.k)
    ]
    return plans, total, selections


def continuing_lr(init_from: str, init_steps: int, total_steps: int) -> float:
    """The learning rate the --init-from run's schedule reaches at its last step when stretched to
    ``init_steps + total_steps``: what the flat run trained on to the same total (`train --steps
    TOTAL --resume`) continues at, so both arms of the study's comparison specialise at the same rate."""
    doc_path = resolve_policy_dir(init_from).parent / "config.json"
    try:
        resolved = json.loads(doc_path.read_text())["resolved"]
        base_lr, warmup = float(resolved["lr"]), int(resolved["warmup_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        raise UserError(
            f"{doc_path} does not record the run's learning rate (a `cmaskill train` run dir has it); "
            "pass --train-options '{\"lr\": LR}'"
        ) from None
    return lr_at(init_steps, base_lr, warmup, init_steps + total_steps)


def skill_lr(cfg: TrainSkillsConfig, total: int) -> float | None:
    """Each skill's peak learning rate: --train-options lr, else with --init-from the continuing rate,
    else None (the preset's)."""
    if "lr" in cfg.train_options:
        return float(cfg.train_options["lr"])
    if cfg.init_from:
        return continuing_lr(cfg.init_from, init_run_steps(cfg), total)
    return None


def _train_skill(
    cfg: TrainSkillsConfig, plan: SkillPlan, labels, out_dir: Path, progress: bool, lr: float | None
) -> dict:
    """One ``cmaskill train`` run on the skill's windows (label_subset = its id)."""
    options = dict(cfg.train_options)
    options["lr"] = lr
    # about 10 validation points per skill, so its curve can be drawn beside the baseline's
    options.setdefault("eval_every", max(1, plan.steps // 10))
    tcfg = TrainConfig(
        data=cfg.data,
        modalities=tuple(plan.modalities),
        preset=cfg.preset,
        steps=plan.steps,
        batch_size=cfg.batch_size,
        image_encoder=cfg.image_encoder,
        r3m_weights=cfg.r3m_weights,
        device=cfg.device,
        seed=cfg.seed,
        init_from=cfg.init_from,
        out=str(out_dir),
        resume=cfg.resume,
        label_subset=(plan.index,),
        name=f"skill {plan.index} {plan.name}",
        **options,
    )
    result = train(tcfg, progress=progress, labels=labels)
    return result.to_dict()


def plan_skills(cfg: TrainSkillsConfig) -> tuple[list[SkillPlan], int, SkillLabels]:
    """Check every input and plan the run without training: (plans, total steps, labels)."""
    with open_demo_file(cfg.data) as f:
        lab = resolve_labels(cfg.labels, f)
        plans, total, _ = _plan(cfg, f, lab)
    return plans, total, lab


def format_plan(plans: Sequence[SkillPlan], total: int, init_steps: int = 0) -> str:
    """The plan of a train-skills run as a table: steps, frames, mean attention importance, modalities."""
    mods = names.MODALITIES
    after = f", each skill starting from the --init-from run's {init_steps} steps" if init_steps else ""
    lines = [f"plan: {len(plans)} skills, {total} steps in total{after}"]
    lines.append(
        f"  {'skill':<18} {'steps':>7} {'train':>6} {'valid':>6}  "
        + " ".join(f"{m:>9}" for m in mods)
        + "  modalities"
    )
    for p in plans:
        imp = (p.selection or {}).get("mean_importance", {})
        cells = " ".join(f"{imp[m]:>9.3f}" if m in imp else f"{'-':>9}" for m in mods)
        lines.append(
            f"  {p.index} {p.name:<16} {p.steps:>7} {p.train_frames:>6} {p.valid_frames:>6}  {cells}  "
            + ",".join(p.modalities)
        )
    chosen = next((p.selection for p in plans if p.selection), None)
    if chosen is not None and chosen.get("measure") == "importance":
        lines.append(
            f"shown: loss increase with the modality alone masked, as a fraction of the skill's loss; kept "
            f"unless < {chosen['threshold']:.3f} (importance)"
        )
    elif chosen is not None:
        lines.append(f"kept: mean importance >= {chosen['threshold']:.3f} within the skill (attention)")
    return "\n".join(lines)


def format_report(manifest: Mapping[str, Any]) -> str:
    """A short human-readable summary of a finished train-skills run."""
    lines = [f"skills run: {len(manifest['skills'])} skills, {manifest['total_steps']} steps in total"]
    if manifest.get("init_from"):
        lines[0] += f", each started from {manifest['init_from']} ({manifest['init_steps']} steps)"
    for s in manifest["skills"]:
        lines.append(f"  {s['index']} {s['name']:<16} {s['steps']:>8} steps  {','.join(s['modalities'])}")
    m = manifest.get("selector_metrics") or {}
    if "valid_accuracy" in m:
        lines.append(
            f"selector: valid accuracy {m['valid_accuracy']:.3f}, after switching "
            f"{m['valid_accuracy_switched']:.3f} (chance {m['chance_accuracy']:.3f}), "
            f"{m['valid_switches_per_demo']:.1f} switches/demo (true {m['valid_true_switches_per_demo']:.1f})"
        )
    comp = manifest.get("comparison")
    if comp:
        rows = comp["primitives"]
        wins = sum(r["skills_loss"] < r["baseline_loss"] for r in rows)
        left_out = " (windows of deliberate mistakes left out)" if comp.get("skip_deliberate") else ""
        lines.append(
            f"validation loss, skills vs whole trajectory: lower on {wins}/{len(rows)} primitives{left_out}"
        )
        for r in rows:
            ci = (
                f"  ratio {r['ratio']:.3f} (95 % {r['ratio_low']:.3f}–{r['ratio_high']:.3f})"
                if "ratio_low" in r
                else ""
            )
            lines.append(f"  {r['name']:<16} {r['skills_loss']:.4f} vs {r['baseline_loss']:.4f}{ci}")
    return "\n".join(lines)


def _select_from_attention(cfg: TrainSkillsConfig, lab: SkillLabels) -> list[SkillSelection]:
    att = read_attention(cfg.attention, fields=("modality_importance",), data_path=cfg.data)
    if "modality_importance" not in att.arrays:
        raise UserError(
            f"attention file {cfg.attention} holds no modality_importance; re-run `cmaskill attend`"
        )
    importance = att.arrays["modality_importance"]
    # attend may have covered only some demos (--demos valid): the selection uses those it covers
    return select_modalities(
        importance, lab.labels, att.modalities, lab.skill_names, SelectionRule(cfg.threshold)
    )


def _select_from_importance(cfg: TrainSkillsConfig, lab: SkillLabels) -> list[SkillSelection]:
    """The importance rule on ``cfg.importance``, which must come from the same data and labels."""
    doc = read_importance(cfg.importance)
    settings = doc.get("settings", {})
    if settings.get("data_fingerprint") != dataset_fingerprint(cfg.data):
        raise UserError(
            f"--importance {cfg.importance} was measured on {settings.get('data')}, not on {cfg.data} "
            "(other demos or env settings); run `cmaskill importance --data` on the training data"
        )
    if settings.get("labels") not in (None, lab.source):
        raise UserError(
            f"--importance {cfg.importance} was measured per {settings['labels']} labels, but this run's "
            f"labels are {lab.source}; use the same --labels"
        )
    return select_from_importance(doc, lab.skill_names, cfg.tolerance)


def _selector_data(f, lab: SkillLabels, demos: Sequence[str], features: Sequence[str]) -> list:
    return [(read_arrays(f, d, features), lab.labels[d]) for d in demos]


def train_skills(cfg: TrainSkillsConfig, progress: bool = True) -> dict[str, Any]:
    """Train every skill policy and the selector, compare with the baseline, write the manifest.

    Returns the manifest dict (also written to ``out/skills.json``).
    """
    t0 = time.perf_counter()
    out = Path(cfg.out)
    with open_demo_file(cfg.data) as f:
        lab = resolve_labels(cfg.labels, f)
        plans, total, _ = _plan(cfg, f, lab)
        train_demos, valid_demos = mask(f, "train"), mask(f, "valid")
        env_args = f["data"].attrs.get("env_args")
        env_args = json.loads(env_args) if env_args is not None else {}
        sel_train = _selector_data(f, lab, train_demos, cfg.selector.features)
        sel_valid = _selector_data(f, lab, valid_demos, cfg.selector.features)
    if out.exists() and (out / MANIFEST_FILE).exists() and not cfg.resume:
        raise UserError(
            f"{out} already holds a finished train-skills run; choose another --out or pass --resume"
        )
    # Under torchrun every rank trains each skill with DDP (inside train()); only rank 0 writes the
    # config, the selector, the comparison and the manifest.
    is_main = int(os.environ.get("RANK", "0")) == 0
    progress = progress and is_main
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG_FILE).write_text(json.dumps(cfg.to_dict(), indent=2))
    if progress and not cfg.init_from:
        print(
            "note: the skill policies start from random weights; the recipe that assembles best starts "
            "them from a finished `cmaskill train` run (--init-from RUN)"
        )
    if progress:
        for p in plans:
            print(
                f"skill {p.index} {p.name}: {p.steps} steps, {p.train_frames} train frames, modalities {p.modalities}"
            )

    # ---- one policy per skill ------------------------------------------------------------------
    labels_arg = None if lab.is_expert else lab.labels
    lr = skill_lr(cfg, total)
    if progress and lr is not None:
        print(f"skills' peak learning rate {lr:.4g}")
    results = []
    for p in plans:
        if progress:
            print(f"== skill {p.index}/{len(plans)} {p.name}")
        results.append(_train_skill(cfg, p, labels_arg, out / p.dir, progress, lr))
        if is_main:  # the skill's own record of what it was trained on (after train(): it wants an empty dir)
            record = {**asdict(p), "rule": selection_rule(cfg.modalities)}
            (out / p.dir / SKILL_FILE).write_text(json.dumps(record, indent=2))

    if not is_main:
        return {"skills": [asdict(p) for p in plans], "rank": int(os.environ["RANK"])}

    # ---- the selector ----------------------------------------------------------------------------
    selector = train_selector(sel_train, sel_valid, lab.skill_names, cfg.selector, progress=False)
    selector.save(out / "selector")
    if progress:
        m = selector.metrics
        print(
            f"selector: valid accuracy {m.get('valid_accuracy', float('nan')):.3f} "
            f"(after switching {m.get('valid_accuracy_switched', float('nan')):.3f}, chance {m['chance_accuracy']:.3f})"
        )

    # ---- the comparison with the whole-trajectory policy -------------------------------------------
    comparison = None
    if cfg.baseline:
        comparison = compare_with_baseline(
            cfg, plans, lab, out, progress=progress, init_steps=init_run_steps(cfg)
        )

    manifest = {
        "format": MANIFEST_VERSION,
        "kind": "cmaskill.skills",
        "complete": True,
        "data": str(cfg.data),
        "labels": lab.source,
        "label_method": lab.method,
        "total_steps": total,
        "init_from": cfg.init_from,
        "init_steps": init_run_steps(cfg),
        "skill_lr": lr,
        "budget": cfg.budget,
        "budget_primitive_balance": flat_primitive_balance(cfg) if cfg.budget == "matched" else None,
        "modalities_mode": cfg.modalities,
        "selection_rule": selection_rule(cfg.modalities),
        "skills": [asdict(p) for p in plans],
        "selector": "selector",
        "selector_metrics": selector.metrics,
        "switch": cfg.selector.switch.to_dict(),
        "env_args": env_args,
        "baseline": cfg.baseline,
        "comparison": comparison,
        "skill_results": results,
        "wall_s": time.perf_counter() - t0,
    }
    tmp = out / (MANIFEST_FILE + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, default=_json_default))
    tmp.replace(out / MANIFEST_FILE)
    return manifest


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
