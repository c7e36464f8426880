"""Compare policies evaluated on the same seeds (`cmaskill compare`), from their rollout JSON files.

Two policies run on the same env seeds start from the same initial states, so their results pair up
seed by seed. The paired test is McNemar's: only the seeds where exactly one policy succeeds carry
information about which is better, and under "no difference" each of those is a fair coin. Its exact
two-sided p-value is the binomial test of the discordant counts; with 50 episodes a 10-point gap is
often not significant, which is the point of printing it beside the success rates.

A policy may be given as several files (e.g. seeds 100000-49 and 100050-99), merged into one record set.

Several training draws of one recipe (the same commands with another training seed, or on another
machine) are given as several policies under one label. Besides the per-draw rows, each recipe is then
paired with the reference recipe draw by draw (draw i against the reference's draw i), and the seeds
only one side solves are summed over the draws: one paired test of the recipe rather than of one
training run, whose closed-loop success moves by several points from draw to draw. The test counts each
(draw, seed) pair as one unit, as if the draws' episodes were independent.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from scipy.stats import binomtest

from cmaskill.errors import UserError
from cmaskill.rollout import CATCH_RADIUS_MM, summarize
from cmaskill_sim import names

# per-episode fields that summarize() reads; a file without them is not a rollout result
_RECORD_FIELDS = ("seed", "success", "steps", "stage", "policy_ms_per_step")


def _read_result(path: Path) -> dict[str, Any]:
    hint = "write one with `cmaskill rollout ... --json FILE`"
    if not path.is_file():
        raise UserError(f"rollout result {path} does not exist; {hint}")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path} is not JSON ({exc}); {hint}") from exc
    records = doc.get("per_episode") if isinstance(doc, dict) else None
    if not isinstance(records, list) or not records:
        raise UserError(f"{path} is not a rollout result (no per_episode records); {hint}")
    for r in records:
        missing = [k for k in _RECORD_FIELDS if not isinstance(r, dict) or k not in r]
        if missing:
            raise UserError(f"{path}: an episode record lacks {', '.join(missing)}; {hint}")
    return doc


def _conditions(doc: Mapping[str, Any]) -> dict[str, Any]:
    """The settings that decide what a seed means: randomness and the env's own settings."""
    settings = doc.get("settings") or {}
    env = dict(settings.get("env_kwargs") or {})
    env.setdefault("randomness", settings.get("randomness"))
    return env


def _require_same_randomness(
    this: Mapping[str, Any], this_name: object, ref: Mapping[str, Any], ref_name: object, fix: str
) -> None:
    """A seed names an initial state only at one --randomness: refuse to pair or merge across two."""
    if this.get("randomness") != ref.get("randomness"):
        raise UserError(
            f"{this_name} ran at randomness {this.get('randomness')!r} but {ref_name} at "
            f"{ref.get('randomness')!r}: the same seed is another initial state; {fix}"
        )


def load_group(paths: Sequence[str | Path], label: str | None = None) -> dict[str, Any]:
    """One policy's episodes from one or more rollout JSON files, merged and sorted by seed."""
    paths = [Path(p) for p in paths]
    records: list[dict[str, Any]] = []
    seen: dict[int, Path] = {}
    conditions: dict[str, Any] | None = None
    policy_paths: list[str] = []
    for path in paths:
        doc = _read_result(path)
        cond = _conditions(doc)
        if conditions is None:
            conditions = cond
        _require_same_randomness(cond, path, conditions, paths[0], "merge only files of the same settings")
        for r in doc["per_episode"]:
            seed = int(r["seed"])
            if seed in seen:
                raise UserError(
                    f"seed {seed} is in both {seen[seed]} and {path}; merge files of disjoint seeds"
                )
            seen[seed] = path
            records.append(r)
        pol = ((doc.get("settings") or {}).get("policy") or {}).get("path")
        if pol and pol not in policy_paths:
            policy_paths.append(str(pol))
    records.sort(key=lambda r: int(r["seed"]))
    name = label or "+".join(p.stem for p in paths)
    return {
        "name": name,
        "files": [str(p) for p in paths],
        "policy": policy_paths,
        "conditions": conditions or {},
        "records": records,
    }


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts (1.0 when there are none)."""
    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)


def paired(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """Seed-by-seed comparison of group ``b`` against group ``a`` on the seeds both ran."""
    sa = {int(r["seed"]): bool(r["success"]) for r in a["records"]}
    sb = {int(r["seed"]): bool(r["success"]) for r in b["records"]}
    common = sorted(set(sa) & set(sb))
    if not common:
        raise UserError(
            f"{b['name']} and {a['name']} share no seed; run both with the same --seed and --episodes"
        )
    both = sum(sa[s] and sb[s] for s in common)
    only_a = sum(sa[s] and not sb[s] for s in common)
    only_b = sum(sb[s] and not sa[s] for s in common)
    n = len(common)
    return {
        "against": a["name"],
        "seeds": n,
        "seeds_only_in_one": len(set(sa) ^ set(sb)),
        "both": both,
        "only_reference": only_a,
        "only_this": only_b,
        "neither": n - both - only_a - only_b,
        "success_reference": (both + only_a) / n,
        "success_this": (both + only_b) / n,
        "difference_points": 100.0 * (only_b - only_a) / n,
        "mcnemar_p": mcnemar_exact(only_a, only_b),
    }


def compare(groups: Sequence[Mapping[str, Any]], common_seeds: bool = False) -> dict[str, Any]:
    """Each group's summary, and every group after the first paired against the first.
    ``common_seeds``: summarise every group on the seeds all of them ran (else each on its own)."""
    if len(groups) < 2:
        raise UserError("give at least two rollout results to compare (one per policy)")
    if common_seeds:
        shared = set.intersection(*({int(r["seed"]) for r in g["records"]} for g in groups))
        if not shared:
            raise UserError("the rollout results share no seed; drop --common-seeds or run the same seeds")
        groups = [{**g, "records": [r for r in g["records"] if int(r["seed"]) in shared]} for g in groups]
    ref = groups[0]
    for g in groups[1:]:
        _require_same_randomness(
            g["conditions"],
            g["name"],
            ref["conditions"],
            ref["name"],
            "compare rollouts of the same --randomness",
        )
    rows = []
    for i, g in enumerate(groups):
        s = summarize(g["records"])
        row = {
            "name": g["name"],
            "files": g["files"],
            "policy": g["policy"],
            "episodes": s["episodes"],
            "successes": s["successes"],
            "success_rate": s["success_rate"],
            "success_ci95": s["success_ci95"],
            "stage_reached": s["stage_reached"],
            "insertion": s["insertion"],
            "seed_range": [s["seeds"][0], s["seeds"][-1]],
        }
        if i > 0:
            row["paired"] = paired(ref, g)
        rows.append(row)
    env_differs = {
        k
        for g in groups[1:]
        for k in set(g["conditions"]) | set(ref["conditions"])
        if g["conditions"].get(k) != ref["conditions"].get(k)
    }
    return {
        "reference": ref["name"],
        "policies": rows,
        "pooled": pooled_over_draws(groups),
        "env_settings_differ": sorted(env_differs),
        "common_seeds": common_seeds,
    }


def pooled_over_draws(groups: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Recipes given as several groups of one ``recipe`` label, each paired with the reference recipe
    draw by draw and the paired counts summed; empty when no label names more than one draw."""
    recipes: dict[str, list[Mapping[str, Any]]] = {}
    for g in groups:
        recipes.setdefault(g.get("recipe") or g["name"], []).append(g)
    if all(len(draws) == 1 for draws in recipes.values()):
        return []
    ref_name, ref_draws = next(iter(recipes.items()))
    pooled = []
    for name, draws in recipes.items():
        entry: dict[str, Any] = {
            "name": name,
            "draws": len(draws),
            "episodes": sum(len(g["records"]) for g in draws),
            "successes": sum(bool(r["success"]) for g in draws for r in g["records"]),
        }
        if name != ref_name:
            if len(draws) != len(ref_draws):
                raise UserError(
                    f"{name} has {len(draws)} training draws but the reference {ref_name} has "
                    f"{len(ref_draws)}; give every label the same number of draws to pool them"
                )
            pairs = [paired(a, b) for a, b in zip(ref_draws, draws, strict=True)]
            counts = {k: sum(p[k] for p in pairs) for k in ("both", "only_reference", "only_this", "neither")}
            n = sum(p["seeds"] for p in pairs)
            entry["paired"] = {
                "against": ref_name,
                "units": n,
                **counts,
                "difference_points": 100.0 * (counts["only_this"] - counts["only_reference"]) / n,
                "mcnemar_p": mcnemar_exact(counts["only_reference"], counts["only_this"]),
                "per_draw_points": [p["difference_points"] for p in pairs],
            }
        pooled.append(entry)
    return pooled


def _p_value(p: float) -> str:
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def format_comparison(result: Mapping[str, Any]) -> str:
    """The comparison as a plain-text table: one row per policy, then the paired tests."""
    rows = result["policies"]
    width = max(len(r["name"]) for r in rows)
    stages = [s for s in names.STAGES if any(r["stage_reached"].get(s) for r in rows)]
    lines = [
        f"{'policy':<{width}}  episodes  success (95 % CI)       furthest stage: " + " / ".join(stages),
    ]
    for r in rows:
        lo, hi = r["success_ci95"]
        succ = f"{r['successes']}/{r['episodes']} = {100 * r['success_rate']:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})"
        lines.append(
            f"{r['name']:<{width}}  {r['episodes']:>8}  {succ:<22}  "
            + " / ".join(str(r["stage_reached"].get(s, 0)) for s in stages)
        )
    if any(r["insertion"].get("came_down") for r in rows):
        lines.append("")
        lines.append(
            f"{'insertion':<{width}}  first came down within {CATCH_RADIUS_MM:g} mm of the sleeve axis / "
            "came down at all; retried (of them assembled)"
        )
        for r in rows:
            ins = r["insertion"]
            lines.append(
                f"{r['name']:<{width}}  {ins.get('first_within_catch', 0)} / {ins.get('came_down', 0)}; "
                f"{ins.get('retried', 0)} ({ins.get('retried_success', 0)})"
            )
    lines.append("")
    lines.append(
        f"paired by seed against {result['reference']} (exact McNemar test on the seeds only one solves):"
    )
    for r in rows[1:]:
        p = r["paired"]
        extra = f"; {p['seeds_only_in_one']} seeds run by only one left out" if p["seeds_only_in_one"] else ""
        lines.append(
            f"  {r['name']:<{width}}  {p['difference_points']:+.1f} points over {p['seeds']} seeds: "
            f"both {p['both']}, only {result['reference']} {p['only_reference']}, only this {p['only_this']}, "
            f"neither {p['neither']}; {_p_value(p['mcnemar_p'])}{extra}"
        )
    if result.get("pooled"):
        ref = result["pooled"][0]
        lines.append("")
        lines.append(
            f"pooled over training draws (draw i paired with {ref['name']}'s draw i; "
            "each draw and seed one unit):"
        )
        for r in result["pooled"]:
            line = f"  {r['name']:<{width}}  {r['draws']} draws, {r['successes']}/{r['episodes']}"
            if "paired" in r:
                p = r["paired"]
                per_draw = ", ".join(f"{d:+.1f}" for d in p["per_draw_points"])
                line += (
                    f"; {p['difference_points']:+.1f} points over {p['units']} (draw, seed) pairs "
                    f"(per draw {per_draw}): only {ref['name']} {p['only_reference']}, only this "
                    f"{p['only_this']}; {_p_value(p['mcnemar_p'])}"
                )
            lines.append(line)
    if result["env_settings_differ"]:
        lines.append(
            "note: env settings differ between the files: " + ", ".join(result["env_settings_differ"])
        )
    return "\n".join(lines)
