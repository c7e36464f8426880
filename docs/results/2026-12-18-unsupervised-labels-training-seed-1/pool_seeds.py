"""Ad hoc (unsupervised labels, training seed 1, 2026-12-18): the equal-budget arms over training seeds, paired
by (training seed, env seed).

Run from docs/results/ (it reads the per-episode JSONs of the end-windows, training-seed-1 and budget-split
experiments there)."""

import glob
import json
from collections import Counter

from cmaskill.rollout_compare import mcnemar_exact


def load(pattern):
    return {e["seed"]: e for f in sorted(glob.glob(pattern)) for e in json.load(open(f))["per_episode"]}


R = ""
runs = {
    ("flat", 0): load(R + "2026-12-18-end-windows-drop/flatdrop_1*.json"),
    ("flat", 1): load(R + "2026-12-18-end-windows-drop-training-seed-1/flatdrop_s1_1*.json"),
    ("hier", 0): load(R + "2026-12-18-end-windows-drop/hierdrop_1*.json"),
    ("hier", 1): load(R + "2026-12-18-end-windows-drop-training-seed-1/hierdrop_s1_1*.json"),
    ("unsup", 0): load(R + "2026-12-18-end-windows-drop/unsupdrop_1*.json"),
    ("unsup", 1): load(R + "2026-12-18-unsupervised-labels-training-seed-1/unsupdrop_s1_1*.json"),
    ("loss", 0): load(R + "2026-12-18-budget-split-loss/lossdrop_1*.json"),
}
for k, r in runs.items():
    st = Counter(e["stage"] for e in r.values())
    print(k, f"{sum(e['success'] for e in r.values())}/{len(r)}", dict(st))


def paired(a, b, pairs):
    """b - a over (training seed, env seed) pairs: points, only-a, only-b, McNemar p."""
    ob = sum(runs[b[0], tb][s]["success"] and not runs[a[0], ta][s]["success"] for ta, tb, s in pairs)
    oa = sum(runs[a[0], ta][s]["success"] and not runs[b[0], tb][s]["success"] for ta, tb, s in pairs)
    n = len(pairs)
    sa = sum(runs[a[0], ta][s]["success"] for ta, tb, s in pairs)
    sb = sum(runs[b[0], tb][s]["success"] for ta, tb, s in pairs)
    return f"{b[0]} {sb} vs {a[0]} {sa} of {n}: {100 * (ob - oa) / n:+.2f} points, only {b[0]} {ob}, only {a[0]} {oa}, p = {mcnemar_exact(oa, ob):.3f}"


def common(*keys):
    return sorted(set.intersection(*(set(runs[k]) for k in keys)))


for arm in ("hier", "unsup", "loss"):
    per = []
    for t in (0, 1):
        if (arm, t) in runs and runs[arm, t]:
            s = common(("flat", t), (arm, t))
            per += [(t, t, x) for x in s]
            print(f"seed {t}:", paired(("flat",), (arm,), [(t, t, x) for x in s]))
    print("pooled:", paired(("flat",), (arm,), per))
if runs["loss", 0]:
    s = common(("hier", 0), ("loss", 0))
    print("loss vs equal split, seed 0:", paired(("hier",), ("loss",), [(0, 0, x) for x in s]))
