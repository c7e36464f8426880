"""``cmaskill importance``: which modalities each skill needs, measured by masking them in a policy
trained with modality dropout, beside what the CMA attention says and an untrained control.

Measures (per skill label, and over all frames; on the validation windows, mask/valid)
--------------------------------------------------------------------------------------
Let ``L(S)`` be the policy's diffusion loss (epsilon MSE of its EMA weights, ``compute_loss``) when only
the modalities in ``S`` are seen and the others are replaced by their learned absent tokens; every
coalition is scored on the same windows with the same noise and diffusion steps (the seeded
per-window losses of ``cmaskill.skills.compare``), so the differences between coalitions are paired.

- ``shapley``: the exact Shapley value of each modality in the game ``v(S) = L(none) - L(S)`` (the
  loss reduction the modalities in ``S`` bring), over all ``2^N`` coalitions (16 for four modalities):
  ``phi_m = sum_{S not containing m} |S|! (N - |S| - 1)! / N! * (v(S + m) - v(S))``. The values sum to
  ``v(all) = loss_none - loss_all`` (efficiency).
- ``masked_loss``: ``L(all - m)``, the loss with modality ``m`` alone masked (``loss_all`` = nothing
  masked, ``loss_none`` = everything masked).
- ``attention``: the CMA attention share of each modality, as ``cmaskill attend`` computes it
  (``cmaskill.attention.importance``), averaged over the skill's windows, nothing masked.
- ``control``: the same for an untrained copy of the network (``cmaskill.attention.untrained_copy``):
  a measure that reads what the policy learned should give it no structure (the model-randomisation
  test).
- ``kendall_tau``: rank agreement between the measures over the modalities, per skill.

"All frames" is the validation-frame-weighted mean of the skills' values (every measure is linear in
the per-skill losses), so it stands for every validation frame even where a skill's windows are capped.

Training never drops every modality (dropout redraws such a window), so ``loss_none`` is an input the
policy never saw; it enters the Shapley values only through the singletons' marginal ``v({m}) - v({})``.
A policy trained without modality dropout has no absent tokens: it is refused (the masked loss of
such a policy would be out of distribution everywhere), with a line naming ``--modality-dropout``.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill_sim import names

ALL = "all"  # the entry over all frames, beside the skills
MEASURES: tuple[str, ...] = ("shapley", "masked_loss", "attention")
# the pairs whose rank agreement is reported per skill (masked_loss ranks like its increase over loss_all)
TAU_PAIRS: tuple[tuple[str, str], ...] = (
    ("shapley", "masked_loss"),
    ("shapley", "attention"),
    ("masked_loss", "attention"),
    ("shapley", "control_shapley"),
    ("attention", "control_attention"),
)


@dataclass
class ImportanceConfig:
    """Settings of one ``cmaskill importance`` run (JSON-able)."""

    policy: str = helped(
        help="Policy trained with --modality-dropout: a `cmaskill train --out` run dir (or its policy/), "
        "or a train-skills run whose skills were (each skill scored with its own policy)."
    )
    data: str = helped(help="Demo file (HDF5) whose validation windows (mask/valid) are scored.")
    labels: str = helped(
        "expert", help="Skill labels: 'expert' (the expert's primitives) or a segments.h5 of the same data."
    )
    json_path: str = helped("importance.json", help="Where to write the results (JSON).")
    figures: str | None = helped(
        None, help="Folder for the figure and the Markdown table (default: beside --json)."
    )
    windows: int = helped(256, help="At most this many validation windows per skill (evenly spaced).")
    draws: int = helped(2, help="Noise draws per window (the same draws for every coalition).")
    seed: int = helped(0, help="Seed of the noise draws and of the untrained control's weights.")
    device: str = helped("cpu", help="Torch device: cpu or cuda.")
    untrained_control: bool = helped(True, help="Also score an untrained copy of the network (the control).")

    def __post_init__(self) -> None:
        for name in ("windows", "draws"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UserError(f"--{name} {value!r} must be a positive integer")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise UserError(f"--seed {self.seed!r} must be a non-negative integer")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---- the game ------------------------------------------------------------------------------------


def coalitions(players: Sequence[str]) -> list[tuple[str, ...]]:
    """Every subset of ``players`` (in their order), smallest first: 2^N tuples."""
    players = list(players)
    return [c for k in range(len(players) + 1) for c in itertools.combinations(players, k)]


def shapley_values(value: Callable[[frozenset[str]], float], players: Sequence[str]) -> dict[str, float]:
    """Exact Shapley values of the game ``value`` (a function of a coalition, ``value(empty)`` taken
    as is) over ``players``: phi_i = sum over S without i of |S|! (n-|S|-1)! / n! (v(S+i) - v(S))."""
    players = list(players)
    n = len(players)
    if n == 0:
        return {}
    cache = {frozenset(c): float(value(frozenset(c))) for c in coalitions(players)}
    out = {}
    for i in players:
        others = [p for p in players if p != i]
        total = 0.0
        for s in coalitions(others):
            weight = math.factorial(len(s)) * math.factorial(n - len(s) - 1) / math.factorial(n)
            total += weight * (cache[frozenset(s) | {i}] - cache[frozenset(s)])
        out[i] = total
    return out


def coalition_name(present: Sequence[str]) -> str:
    """The JSON key of a coalition: its modalities joined by '+', or 'none'."""
    return "+".join(present) if present else "none"


def measures_from_losses(
    losses: Mapping[str, float], attention: Mapping[str, float], modalities: Sequence[str]
) -> dict[str, Any]:
    """One skill's entry from its mean loss per coalition (keyed by ``coalition_name``, modalities in
    ``modalities`` order) and its attention shares: {shapley, masked_loss, attention, loss_all,
    loss_none}."""
    mods = list(modalities)

    def loss(present: frozenset[str]) -> float:
        return float(losses[coalition_name([m for m in mods if m in present])])

    none = loss(frozenset())
    shapley = shapley_values(lambda s: none - loss(s), mods)
    return {
        "shapley": shapley,
        "masked_loss": {m: loss(frozenset(mods) - {m}) for m in mods},
        "attention": {m: float(attention[m]) for m in mods},
        "loss_all": loss(frozenset(mods)),
        "loss_none": none,
    }


def kendall_tau(a: Mapping[str, float], b: Mapping[str, float]) -> float | None:
    """Kendall's tau-b between two measures over the same modalities (None where one is constant)."""
    from scipy.stats import kendalltau  # scipy.stats is slow to import; only this needs it

    keys = list(a)
    tau = kendalltau([a[k] for k in keys], [b[k] for k in keys]).statistic
    return None if tau is None or not math.isfinite(float(tau)) else float(tau)


def rank_agreement(entry: Mapping[str, Any], control: Mapping[str, Any] | None) -> dict[str, float | None]:
    """The ``TAU_PAIRS`` of one skill (the control's only when there is one)."""
    measures = {k: entry[k] for k in MEASURES}
    if control is not None:
        measures.update({f"control_{k}": control[k] for k in MEASURES})
    return {f"{a}~{b}": kendall_tau(measures[a], measures[b]) for a, b in TAU_PAIRS if b in measures}


# ---- scoring a policy ----------------------------------------------------------------------------


def _check_policy(policy: Any, path: str) -> None:
    if not policy.config.mask_tokens:
        raise UserError(
            f"--policy {path} was trained without modality dropout: it has no absent tokens, so masking "
            "a modality would feed it inputs it never saw; train it with --modality-dropout 0.25 (or "
            "train-skills --train-options '{\"modality_dropout\": 0.25}')"
        )
    if len(policy.config.modalities) < 2:
        raise UserError(f"--policy {path} sees one modality only; there is nothing to rank")


def score_coalitions(policy: Any, batches: Sequence[dict], seed: int, draws: int) -> np.ndarray:
    """(windows, 2^N) per-window loss of ``policy`` under every coalition (``coalitions`` order of its
    modalities: column c sees coalition c, the rest masked), each with the same noise draws; the
    policy's own mask is restored afterwards."""
    from cmaskill.skills.compare import window_losses  # torch: loaded only when losses are computed

    mods = list(policy.config.modalities)
    before = policy.mask
    columns = []
    try:
        for present in coalitions(mods):
            policy.set_mask([m for m in mods if m not in present], allow_all=True)
            columns.append(window_losses(policy, batches, seed, draws))
    finally:
        policy.set_mask(before)
    return np.stack(columns, axis=1)


def attention_shares(policy: Any, batches: Sequence[dict]) -> np.ndarray:
    """(windows, N) CMA attention share per modality of every window (nothing masked), as
    ``cmaskill attend`` computes it."""
    from cmaskill.attention import importance  # (with torch) loaded only when attention is computed

    mods = list(policy.config.modalities)
    before = policy.mask
    policy.set_mask(())
    try:
        rows = []
        for batch in batches:
            att = policy.attention(batch["obs"])
            w = att.weights.detach().cpu().numpy()
            rows.append(importance(w, att.token_modalities, att.token_steps, mods)[1])
    finally:
        policy.set_mask(before)
    return np.concatenate(rows).astype(np.float64)


@dataclass
class _Skill:
    """One skill's validation windows, as batches, and its share of the validation frames."""

    name: str
    batches: list[dict]
    seed: int
    frames: int


def _skill_windows(
    cfg: ImportanceConfig, policies: Sequence[Any], run_skills: Sequence[str] | None = None
) -> tuple[list[_Skill], dict[str, Any]]:
    """Per skill label: at most ``cfg.windows`` evenly spaced validation windows (label = the skill at
    the window's step), batched, holding every modality one of ``policies`` reads; the skills without
    validation windows are listed apart. ``run_skills``: the skills of a train-skills run, which the
    labels must name."""
    from torch.utils.data import Subset  # torch: loaded only when losses are computed

    from cmaskill.data.dataset import WindowDataset
    from cmaskill.segment.io import dataset_fingerprint
    from cmaskill.skills.compare import deliberate_skip_steps, spaced_batches
    from cmaskill.skills.labels import open_demo_file, resolve_labels

    if not Path(cfg.data).is_file():
        raise UserError(f"--data {cfg.data}: file not found")
    with open_demo_file(cfg.data) as f:
        lab = resolve_labels(cfg.labels, f)  # UserError for labels of other data
    if run_skills is not None and list(run_skills) != list(lab.skill_names):
        raise UserError(
            f"--labels {cfg.labels} name the skills {lab.skill_names}, but {cfg.policy} was trained on "
            f"{list(run_skills)}; pass the --labels the run was trained with"
        )
    if len({(p.config.obs_steps, p.config.horizon) for p in policies}) != 1:
        raise UserError(
            f"the skill policies of {cfg.policy} differ in obs_steps/horizon; cannot share windows"
        )
    first = policies[0].config
    skip = deliberate_skip_steps(*policies)  # windows a policy was never trained to imitate
    mods = [m for m in names.MODALITIES if any(m in p.config.modalities for p in policies)]
    ds = WindowDataset(
        path=cfg.data,
        modalities=mods,
        mask="valid",
        obs_steps=first.obs_steps,
        horizon=first.horizon,
        labels=None if lab.is_expert else lab.labels,
        **({"skip_deliberate": skip} if skip else {}),
    )
    labels = ds.window_labels()
    skills, empty, seed = [], [], cfg.seed
    for i, name in enumerate(lab.skill_names):
        idx = np.flatnonzero(labels == i).tolist()
        if not idx:
            empty.append(name)
            continue
        batches = spaced_batches(Subset(ds, idx), cfg.windows)
        skills.append(_Skill(str(name), batches, seed, len(idx)))
        seed += len(batches) * cfg.draws  # each skill its own noise, every coalition the same
    if not skills:
        raise UserError(f"{cfg.data} has no validation windows with a skill label; it needs mask/valid demos")
    info = {
        "data": str(Path(cfg.data).resolve()),
        "data_fingerprint": dataset_fingerprint(cfg.data),  # demos and env settings of the file
        "labels": lab.source,
        "label_method": lab.method,
        "skills_without_validation_windows": empty,
        "deliberate_skip_steps": skip,
    }
    return skills, info


def _entries(
    policies: Mapping[str, Any], skills: Sequence[_Skill], draws: int
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, float]], dict[str, dict[str, list[float]]]]:
    """The measures per skill (each scored with ``policies[skill]``) and over all frames (when every
    skill's policy has the same modalities), the mean loss per coalition, and per skill the 95 %
    interval of each single-modality mask's loss increase."""
    from cmaskill.skills.compare import paired_difference  # scipy: loaded only when losses are computed

    per_skill, losses, intervals = {}, {}, {}
    weights = np.array([s.frames for s in skills], dtype=np.float64)
    weights /= weights.sum()
    loss_rows, att_rows = [], []
    for s in skills:
        policy = policies[s.name]
        mods = list(policy.config.modalities)
        groups = coalitions(mods)
        names_ = [coalition_name(c) for c in groups]
        full = groups.index(tuple(mods))
        table = score_coalitions(policy, s.batches, s.seed, draws)  # (windows, coalitions)
        demo = np.concatenate([np.asarray(b["demo_index"]) for b in s.batches])
        loss = table.mean(axis=0)
        att = attention_shares(policy, s.batches).mean(axis=0)
        loss_rows.append(loss)
        att_rows.append(att)
        losses[s.name] = dict(zip(names_, map(float, loss), strict=True))
        per_skill[s.name] = measures_from_losses(losses[s.name], dict(zip(mods, att, strict=True)), mods)
        intervals[s.name] = {}
        for m in mods:
            without = groups.index(tuple(x for x in mods if x != m))
            ci = paired_difference(table[:, without], table[:, full], demo)
            intervals[s.name][m] = [_finite(ci["diff_low"]), _finite(ci["diff_high"])]
    if len({tuple(policies[s.name].config.modalities) for s in skills}) > 1:
        return per_skill, losses, intervals  # no common coalitions: no entry over all frames
    # over all frames: each skill weighted by its share of the validation windows
    all_loss = weights @ np.stack(loss_rows)
    all_att = weights @ np.stack(att_rows)
    losses[ALL] = dict(zip(names_, map(float, all_loss), strict=True))
    per_skill[ALL] = measures_from_losses(losses[ALL], dict(zip(mods, all_att, strict=True)), mods)
    return per_skill, losses, intervals


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def measure_importance(
    policy: Any, cfg: ImportanceConfig, control: Any | None = None, progress: bool = False
) -> dict[str, Any]:
    """The importance document (see the module docstring) of a loaded ``policy`` on ``cfg.data``:
    {"skills": {name: entry}, "control": {name: entry}, "kendall_tau": {name: {pair: tau}},
    "windows", "coalition_loss", "masked_increase_ci95", "settings"}, with entry = {shapley,
    masked_loss, attention, loss_all, loss_none}. ``policy``: one policy for every skill, or {skill
    name: policy} (a train-skills run: each skill scored with its own policy). ``control`` (e.g.
    ``untrained_copy``), of the same form, is scored the same way."""
    t0 = time.perf_counter()
    per_skill = isinstance(policy, Mapping)
    pool = list(policy.values()) if per_skill else [policy]
    for p in pool:
        _check_policy(p, cfg.policy)
    skills, info = _skill_windows(cfg, pool, list(policy) if per_skill else None)

    def each(p: Any) -> dict[str, Any]:
        return dict(p) if isinstance(p, Mapping) else {s.name: p for s in skills}

    if progress:
        n = sum(len(b["action"]) for s in skills for b in s.batches)
        print(
            f"importance: {len(skills)} skills, {n} windows, {2 ** len(pool[0].config.modalities)} coalitions"
        )
    entries, losses, intervals = _entries(each(policy), skills, cfg.draws)
    control_entries, control_losses, _ = (
        _entries(each(control), skills, cfg.draws) if control is not None else ({}, {}, {})
    )
    train_cfg = pool[0].metadata.get("train_config", {})
    mods = {s.name: list(each(policy)[s.name].config.modalities) for s in skills}
    doc = {
        "skills": entries,
        "control": control_entries,
        "kendall_tau": {name: rank_agreement(e, control_entries.get(name)) for name, e in entries.items()},
        "windows": {
            **{s.name: sum(len(b["action"]) for b in s.batches) for s in skills},
            **({ALL: sum(len(b["action"]) for s in skills for b in s.batches)} if ALL in entries else {}),
        },
        "coalition_loss": {"policy": losses, "control": control_losses},
        # per skill and modality: 95 % interval of masked_loss - loss_all (paired over windows, the
        # validation demos as independent units; NaN with fewer than 2 demos)
        "masked_increase_ci95": intervals,
        "settings": {
            **cfg.to_dict(),
            **info,
            # the policy's modalities, or per skill where the skills' policies differ
            "modalities": next(iter(mods.values())) if ALL in entries else mods,
            "per_skill_policies": per_skill,
            "policy_modality_dropout": train_cfg.get("modality_dropout"),
            "validation_frames": {s.name: s.frames for s in skills},
            "all": "validation-frame-weighted mean over the skills",
            "note": "loss_none masks every modality, which training never does (out of distribution); "
            "it enters the Shapley values through v({m}) - v({}) only",
            "seconds": round(time.perf_counter() - t0, 2),
        },
    }
    return doc


def run_importance(cfg: ImportanceConfig, progress: bool = True) -> dict[str, Any]:
    """``cmaskill importance``: load the policy, measure, write the JSON, the figure and the table."""
    from cmaskill.attention import load_policy, untrained_copy  # torch: loaded when a policy is
    from cmaskill.skills.hierarchical import MANIFEST_FILE, read_manifest

    root = Path(cfg.policy)
    if (root / MANIFEST_FILE).is_file():  # a train-skills run: each skill scored with its own policy
        manifest = read_manifest(root)
        policy: Any = {s["name"]: load_policy(root / s["dir"], cfg.device) for s in manifest["skills"]}
        for name, p in policy.items():
            _check_policy(p, f"{cfg.policy} (skill {name})")  # before the (slower) data and control
        control = (
            {n: untrained_copy(p, cfg.seed) for n, p in policy.items()} if cfg.untrained_control else None
        )
    else:
        policy = load_policy(cfg.policy, cfg.device)
        _check_policy(policy, cfg.policy)  # before the (slower) data and the control
        control = untrained_copy(policy, cfg.seed) if cfg.untrained_control else None
    doc = measure_importance(policy, cfg, control, progress)
    out = Path(cfg.json_path)
    figures = Path(cfg.figures) if cfg.figures else out.parent
    figures.mkdir(parents=True, exist_ok=True)
    doc["files"] = {
        "figure": str(plot_importance(doc, figures / "importance.png")),
        "table": str(figures / "importance.md"),
        "json": str(out),
    }
    (figures / "importance.md").write_text(importance_table(doc) + "\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out)  # a failed write never leaves half a file in place of an old one
    return doc


# ---- reading it ----------------------------------------------------------------------------------


def read_importance(path: str | Path) -> dict[str, Any]:
    """An importance JSON (``cmaskill importance --json``), checked for the keys its readers use."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"cannot read importance file {path}: {exc}") from None
    skills = doc.get("skills") if isinstance(doc, dict) else None
    if not isinstance(skills, dict) or not skills:
        raise UserError(f"{path} is not an importance file from `cmaskill importance` (no skills)")
    for name, entry in skills.items():
        missing = [k for k in (*MEASURES, "loss_all", "loss_none") if k not in entry]
        if missing:
            raise UserError(f"{path}: skill {name} lacks {missing}; re-run `cmaskill importance`")
    return doc


def _percent_of(values: Mapping[str, float], base: float) -> dict[str, float]:
    """Each value as a percentage of ``base`` (the skill's loss with every modality)."""
    return {k: (100.0 * v / base if base else math.nan) for k, v in values.items()}


def _shapley_pct(e: Mapping[str, Any]) -> dict[str, float]:
    return _percent_of(e["shapley"], e["loss_all"])


def _masked_pct(e: Mapping[str, Any]) -> dict[str, float]:
    return _percent_of({m: v - e["loss_all"] for m, v in e["masked_loss"].items()}, e["loss_all"])


def _modalities(entries: Mapping[str, Any]) -> list[str]:
    """Every modality of the entries, in canonical order (skills' policies may see different ones)."""
    return [m for m in names.MODALITIES if any(m in e["attention"] for e in entries.values())]


def _fmt(x: float | None, spec: str = "+.2f") -> str:
    return "–" if x is None or not math.isfinite(x) else format(x, spec)


def importance_table(doc: Mapping[str, Any]) -> str:
    """Markdown: per skill and modality, the attention share beside the measured importance (the
    Shapley value and the loss increase with the modality alone masked, both in % of the skill's loss
    with every modality), the rank agreement, and the untrained control: the section "attention vs
    measured importance per skill"."""
    skills = doc["skills"]
    mods = _modalities(skills)
    control = doc.get("control") or {}
    taus = doc.get("kendall_tau") or {}
    lines = [
        "Per skill and modality: CMA attention share / Shapley value of the loss reduction / loss "
        "increase with that modality alone masked, the last two in % of the skill's loss with every "
        "modality (a policy trained with modality dropout, on validation windows, the same noise for "
        "every coalition of masked modalities).",
        "",
        "| skill | " + " | ".join(mods) + " | loss all → none | τ(Shapley, attention) | τ(Shapley, masked) |",
        "|---|" + "---|" * len(mods) + "---|---|---|",
    ]
    for name, e in skills.items():
        phi, masked = _shapley_pct(e), _masked_pct(e)
        cells = [
            f"{e['attention'][m]:.2f} / {_fmt(phi[m], '+.1f')} / {_fmt(masked[m], '+.1f')} %"
            if m in e["attention"]
            else "–"
            for m in mods
        ]
        tau = taus.get(name, {})
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {e['loss_all']:.4f} → {e['loss_none']:.4f} | "
            f"{_fmt(tau.get('shapley~attention'))} | {_fmt(tau.get('shapley~masked_loss'))} |"
        )
    if control:
        lines += [
            "",
            "Untrained control (the same network, fresh weights): Shapley value of each modality in % of "
            "its loss with every modality, and the rank agreement of its measures with the trained policy's.",
            "",
            "| skill | "
            + " | ".join(mods)
            + " | τ(control Shapley, Shapley) | τ(control attention, attention) |",
            "|---|" + "---|" * len(mods) + "---|---|",
        ]
        for name, e in control.items():
            tau = taus.get(name, {})
            phi = _shapley_pct(e)
            lines.append(
                f"| {name} | "
                + " | ".join(f"{_fmt(phi[m], '+.2f')} %" if m in phi else "–" for m in mods)
                + f" | {_fmt(tau.get('shapley~control_shapley'))} | {_fmt(tau.get('attention~control_attention'))} |"
            )
    return "\n".join(lines)


# ---- validation against retraining ---------------------------------------------------------------


def retrained_cost(full_run: str | Path, ablated_run: str | Path) -> dict[str, float]:
    """What retraining without some modalities costs, as a fraction of the loss with all of them:
    for two ``train-skills`` runs compared with the same ``--baseline`` (the same windows and noise),
    per skill ``skills_loss(ablated) / skills_loss(full) - 1`` from their ``skills.json``; for two
    ``cmaskill train`` runs, ``{"all": val_loss(ablated) / val_loss(full) - 1}`` from their
    ``done.json`` (validation loss at fixed noise seeds)."""

    def losses(run: Path) -> dict[str, float]:
        manifest, done = run / "skills.json", run / "done.json"
        if manifest.is_file():
            comp = json.loads(manifest.read_text()).get("comparison") or {}
            rows = comp.get("skills") or comp.get("primitives") or []
            if not rows:
                raise UserError(f"{manifest} holds no comparison; train the skills with --baseline")
            return {r["name"]: float(r["skills_loss"]) for r in rows}
        if done.is_file():
            val = json.loads(done.read_text()).get("val_loss")
            if val is None:
                raise UserError(f"{done} records no validation loss (the data had no mask/valid)")
            return {ALL: float(val)}
        raise UserError(f"{run} is neither a finished train-skills run nor a finished train run")

    full, ablated = losses(Path(full_run)), losses(Path(ablated_run))
    common = [k for k in full if k in ablated]
    if not common:
        raise UserError(f"{full_run} and {ablated_run} share no skill; compare runs of the same labels")
    return {k: ablated[k] / full[k] - 1.0 for k in common}


def group_measures(doc: Mapping[str, Any], skill: str, group: Sequence[str]) -> dict[str, float]:
    """The importance file's measures of a group of modalities in one skill, in the units of
    ``retrained_cost``: the loss increase with the group masked (``masked``; from the coalition
    losses), the group's Shapley value (``shapley``) and the control's, both as fractions of the
    loss with every modality, and its attention share (``attention``)."""
    e = doc["skills"][skill]
    mods = list(e["attention"])
    unknown = [m for m in group if m not in mods]
    if unknown or not group:
        raise UserError(f"group {list(group)} is not a non-empty set of the file's modalities {mods}")
    kept = coalition_name([m for m in mods if m not in group])
    table = doc.get("coalition_loss", {}).get("policy", {}).get(skill, {})
    out = {
        "masked": table[kept] / e["loss_all"] - 1.0 if kept in table else math.nan,
        "shapley": sum(e["shapley"][m] for m in group) / e["loss_all"],
        "attention": sum(e["attention"][m] for m in group),
    }
    control = (doc.get("control") or {}).get(skill)
    if control:
        out["control_shapley"] = sum(control["shapley"][m] for m in group) / control["loss_all"]
    return out


def retraining_agreement(
    doc: Mapping[str, Any], retrained: Mapping[str, Mapping[str, float]], groups: Mapping[str, Sequence[str]]
) -> dict[str, Any]:
    """Kendall tau between each measure of the importance file and the retrained ablations: over the
    skills for each group, and pooled over every (skill, group) pair that was retrained.
    ``retrained``: {group name: {skill: cost}} (``retrained_cost``); ``groups``: {group name:
    modalities}, e.g. {"cameras": ["front_rgb", "wrist_rgb"]}."""
    pairs = []  # (group, skill, retrained cost, measures)
    for g, costs in retrained.items():
        if g not in groups:
            raise UserError(f"retrained group {g!r} is not among the groups {sorted(groups)}")
        for skill, cost in costs.items():
            if skill in doc["skills"]:
                pairs.append((g, skill, float(cost), group_measures(doc, skill, groups[g])))
    if not pairs:
        raise UserError("no retrained skill is in the importance file; use the same labels")
    measures = list(pairs[0][3])

    def tau(rows: list) -> dict[str, float | None]:
        truth = {i: r[2] for i, r in enumerate(rows)}
        return {m: kendall_tau({i: r[3][m] for i, r in enumerate(rows)}, truth) for m in measures}

    per_group = {
        g: tau([r for r in pairs if r[0] == g]) for g in retrained if sum(r[0] == g for r in pairs) >= 3
    }
    return {
        "pooled": tau(pairs),
        "per_group": per_group,
        "pairs": [{"group": g, "skill": s, "retrained": c, **m} for g, s, c, m in pairs],
    }


def plot_importance(doc: Mapping[str, Any], path: Path) -> Path:
    """importance.png: one heatmap (skills x modalities) per measure: the attention share, the Shapley
    value and the loss increase with the modality alone masked (both in % of the skill's loss with
    every modality), and the control's Shapley values (same units)."""
    import matplotlib  # heavy, and only the figure needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    skills = doc["skills"]
    names_ = list(skills)
    mods = _modalities(skills)

    def grid(part: Mapping[str, Any], measure: Callable[[Mapping[str, Any]], Mapping[str, float]]) -> list:
        return [[measure(part[s]).get(m, math.nan) for m in mods] for s in names_]

    panels = [
        ("CMA attention share", grid(skills, lambda e: e["attention"]), False),
        ("Shapley value (% of loss)", grid(skills, _shapley_pct), True),
        ("loss increase, modality alone masked (%)", grid(skills, _masked_pct), True),
    ]
    control = doc.get("control") or {}
    if control:
        panels.append(("untrained control: Shapley (% of loss)", grid(control, _shapley_pct), True))
    fig, axes = plt.subplots(
        1, len(panels), figsize=(3.3 * len(panels) + 1, 0.45 * len(names_) + 1.8), squeeze=False
    )
    for ax, (title, values, signed) in zip(axes[0], panels, strict=True):
        arr = np.asarray(values, dtype=np.float64)
        if signed:  # a diverging scale centred on 0: the sign is the finding
            lim = float(np.nanmax(np.abs(arr))) if np.isfinite(arr).any() else 1.0
            im = ax.imshow(arr, aspect="auto", cmap="RdBu_r", vmin=-lim or -1, vmax=lim or 1)
        else:
            im = ax.imshow(arr, aspect="auto", cmap="viridis")
        for (i, j), v in np.ndenumerate(arr):
            text = "–" if not np.isfinite(v) else f"{v:+.1f}" if signed else f"{v:.2f}"
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(mods)), mods, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(names_)), names_, fontsize=8)
        ax.set_title(title, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
