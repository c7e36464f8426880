"""Ad hoc (end windows dropped, training seed 1, 2026-12-18): the two arms over two training seeds, paired by
(training seed, env seed). Run in this folder."""

import glob
import json
from collections import Counter

from cmaskill.rollout_compare import mcnemar_exact


def load(pattern):
    return {e["seed"]: e for f in sorted(glob.glob(pattern)) for e in json.load(open(f))["per_episode"]}


runs = {
    ("flat", 0): load("../2026-12-18-end-windows-drop/flatdrop_1*.json"),
    ("flat", 1): load("flatdrop_s1_1*.json"),
    ("hier", 0): load("../2026-12-18-end-windows-drop/hierdrop_1*.json"),
    ("hier", 1): load("hierdrop_s1_1*.json"),
}
seeds = sorted(set.intersection(*(set(r) for r in runs.values())))
print("env seeds in all four:", len(seeds), seeds[0], "...", seeds[-1])
for k, r in runs.items():
    print(
        k, sum(r[s]["success"] for s in seeds), "/", len(seeds), dict(Counter(r[s]["stage"] for s in seeds))
    )
for t in (0, 1):
    f, h = runs[("flat", t)], runs[("hier", t)]
    oh = sum(h[s]["success"] and not f[s]["success"] for s in seeds)
    of = sum(f[s]["success"] and not h[s]["success"] for s in seeds)
    print(
        f"seed {t}: hier - flat = {100 * (oh - of) / len(seeds):+.1f} points, only hier {oh}, only flat {of}, p = {mcnemar_exact(of, oh):.3f}"
    )
oh = sum(
    runs[("hier", t)][s]["success"] and not runs[("flat", t)][s]["success"] for t in (0, 1) for s in seeds
)
of = sum(
    runs[("flat", t)][s]["success"] and not runs[("hier", t)][s]["success"] for t in (0, 1) for s in seeds
)
print(
    f"pooled over both training seeds: {100 * (oh - of) / (2 * len(seeds)):+.1f} points, only hier {oh}, only flat {of}, p = {mcnemar_exact(of, oh):.3f}"
)
for arm in ("flat", "hier"):
    a, b = runs[(arm, 0)], runs[(arm, 1)]
    o0 = sum(a[s]["success"] and not b[s]["success"] for s in seeds)
    o1 = sum(b[s]["success"] and not a[s]["success"] for s in seeds)
    print(
        f"{arm}: training seed 1 - seed 0 = {100 * (o1 - o0) / len(seeds):+.1f} points, p = {mcnemar_exact(o0, o1):.3f}"
    )
