"""Retrained cost against measured importance, from the files in this folder (run it here).

For each skill whose modalities importance dropped: the validation-loss cost of retraining it without
them, paired with the all-modality skills of the same training seed (same start, data order and noise;
both scored on the flat arm's windows, train-skills --baseline), beside what the importance file of the
dropout policy predicted for that group; Kendall tau between them. Writes retraining.json."""

import json
from pathlib import Path

from cmaskill.importance import group_measures, kendall_tau, read_importance, retrained_cost
from cmaskill_sim import names

here = Path(__file__).parent
doc = read_importance(here.parent / "2026-12-23-modality-dropout-importance" / "importance.json")
draws = {"seed 0": ("all_s0", "imp_s0"), "seed 1": ("all_s1", "imp_s1")}
cost = {d: retrained_cost(here / full, here / ablated) for d, (full, ablated) in draws.items()}
kept = {
    s["name"]: s["modalities"] for s in json.loads((here / "imp_s0" / "skills.json").read_text())["skills"]
}
rows = []
for skill, mods in kept.items():
    dropped = [m for m in names.MODALITIES if m not in mods]
    if dropped:
        r = {"skill": skill, "dropped": dropped, **{f"retrained {d}": cost[d][skill] for d in draws}}
        r["retrained mean"] = sum(cost[d][skill] for d in draws) / len(draws)
        rows.append(r | group_measures(doc, skill, dropped))
truth = {r["skill"]: r["retrained mean"] for r in rows}
out = {
    "pairs": rows,
    "kendall_tau_vs_retrained_mean": {
        k: kendall_tau({r["skill"]: r[k] for r in rows}, truth)
        for k in ("masked", "shapley", "attention", "control_shapley")
    },
    "kendall_tau_between_draws": kendall_tau(
        {r["skill"]: r["retrained seed 0"] for r in rows}, {r["skill"]: r["retrained seed 1"] for r in rows}
    ),
    "all_modalities_seed_1_vs_seed_0": retrained_cost(here / "all_s0", here / "all_s1"),
}
(here / "retraining.json").write_text(json.dumps(out, indent=1) + "\n")
print("| skill | dropped | retrained cost, seed 0 | seed 1 | masked loss (importance) | attention share |")
print("|---|---|---:|---:|---:|---:|")
for r in rows:
    print(
        f"| {r['skill']} | {', '.join(r['dropped'])} | {100 * r['retrained seed 0']:+.1f} % | "
        f"{100 * r['retrained seed 1']:+.1f} % | {100 * r['masked']:+.1f} % | {r['attention']:.2f} |"
    )
print("Kendall tau against the mean retrained cost:", out["kendall_tau_vs_retrained_mean"])
print("Kendall tau between the two draws' retrained costs:", out["kendall_tau_between_draws"])
print("all-modality skills, seed 1 against seed 0:", out["all_modalities_seed_1_vs_seed_0"])
