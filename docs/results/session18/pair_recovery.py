"""Ad hoc (session 18): the arms trained on the recovery demos against each other and against the
clean-demo arms of session 15 (training seed 0, same base runs/flat22k, same 200 env seeds), paired by
env seed, with where the first insertion came down and how many episodes retried.

Run from docs/results/ (it reads the per-episode JSONs of sessions 15 and 18 there)."""

import glob
import json
from collections import Counter

from cmaskill.rollout_compare import mcnemar_exact


def load(pattern):
    return {e["seed"]: e for f in sorted(glob.glob(pattern)) for e in json.load(open(f))["per_episode"]}


runs = {
    "flat": load("session15/flatdrop_1*.json"),
    "hier": load("session15/hierdrop_1*.json"),
    "flat_rec": load("session18/flatrec_1*.json"),
    "hier_rec": load("session18/hierrec_1*.json"),
}
for name, r in runs.items():
    stages = Counter(e["stage"] for e in r.values())
    ins = [e["insertion"] for e in r.values() if e.get("insertion")]
    within3 = sum(i["offset_mm"] < 3 for i in ins)
    retried = [e for e in r.values() if (e.get("insertion") or {}).get("approaches", 0) > 1]
    retry = (
        f"; retried {len(retried)}, of which assembled {sum(e['success'] for e in retried)}"
        if "rec" in name
        else ""
    )
    print(
        f"{name}: {sum(e['success'] for e in r.values())}/{len(r)}, stages {dict(stages)}; "
        f"first insertion within 3 mm {within3}{retry}"
    )


def paired(a, b):
    s = sorted(set(runs[a]) & set(runs[b]))
    ob = sum(runs[b][x]["success"] and not runs[a][x]["success"] for x in s)
    oa = sum(runs[a][x]["success"] and not runs[b][x]["success"] for x in s)
    sa, sb = sum(runs[a][x]["success"] for x in s), sum(runs[b][x]["success"] for x in s)
    print(
        f"{b} {sb} vs {a} {sa} of {len(s)}: {100 * (ob - oa) / len(s):+.2f} points, "
        f"only {b} {ob}, only {a} {oa}, p = {mcnemar_exact(oa, ob):.3f}"
    )


for a, b in (("flat_rec", "hier_rec"), ("flat", "flat_rec"), ("hier", "hier_rec"), ("flat", "hier")):
    paired(a, b)
