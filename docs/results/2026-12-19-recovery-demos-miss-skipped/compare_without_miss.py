"""Ad hoc (recovery demos with the miss skipped, 2026-12-19): the per-primitive comparison of `train-skills --baseline`, scored again on the
validation windows whose 8 executed actions include no deliberate-miss step (the windows that
`--deliberate skip` trains on), beside the full validation set that `train-skills` scores.

Usage (from the experiment folder): python compare_without_miss.py DATA SKILLS_RUN BASELINE_RUN"""

import functools
import json
import sys
from pathlib import Path

import h5py

from cmaskill.data.dataset import WindowDataset
from cmaskill.policy import DiffusionPolicy
from cmaskill.skills.compare import score_policies
from cmaskill.skills.labels import resolve_labels

data, skills_run, baseline_run = sys.argv[1:4]
plans = json.loads((Path(skills_run) / "skills.json").read_text())
with h5py.File(data, "r") as f:
    lab = resolve_labels("expert", f)
baseline = DiffusionPolicy.load(baseline_run, "cpu")
skills = [DiffusionPolicy.load(Path(skills_run) / s["dir"], "cpu") for s in plans["skills"]]
for name, factory in (
    ("all validation windows", None),
    (
        "without the miss's windows",
        functools.partial(WindowDataset, skip_deliberate=baseline.config.n_action_steps),
    ),
):
    res = score_policies(data, lab, baseline, skills, per_group=256, seed=0, dataset_factory=factory, draws=8)
    rows = res["primitives"]
    lower = sum(r["ratio"] < 1 for r in rows)
    print(f"{name}: skills lower on {lower} of {len(rows)}")
    for r in rows:
        print(
            f"  {r['name']:15s} {r['windows']:4d} windows  {r['skills_loss']:.4f} vs {r['baseline_loss']:.4f}"
            f"  ratio {r['ratio']:.3f} ({r['ratio_low']:.3f}-{r['ratio_high']:.3f})"
        )
