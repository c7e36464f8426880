"""Ad hoc (takeover at the rim, 2026-12-19): the arms trained on the recovery demos plus 50 takeover demos of
the miss-skipped experiment's flat policy's own missed insertions (`collect --takeover`, `merge`; both arms `--deliberate skip`),
against each other and against the miss-skipped experiment's arms on the recovery demos alone; every arm from the same
22 000-step base, training seed 0, `drop`, the same 200 env seeds, paired by env seed. Prints success,
furthest stages, where the first insertion came down, how many episodes retried, and the paired
differences.

Run from docs/results/ (it reads the per-episode JSONs of both experiments there)."""

import glob
import json
from collections import Counter
from statistics import median

from cmaskill.rollout_compare import mcnemar_exact


def load(pattern):
    return {e["seed"]: e for f in sorted(glob.glob(pattern)) for e in json.load(open(f))["per_episode"]}


runs = {
    "flat_skip": load("2026-12-19-recovery-demos-miss-skipped/flatskip_1*.json"),
    "hier_skip": load("2026-12-19-recovery-demos-miss-skipped/hierskip_1*.json"),
    "flat_tk": load("2026-12-19-takeover-at-the-rim/flattk_1*.json"),
    "hier_tk": load("2026-12-19-takeover-at-the-rim/hiertk_1*.json"),
}
for name, r in runs.items():
    if not r:
        continue
    stages = Counter(e["stage"] for e in r.values())
    ins = [e["insertion"] for e in r.values() if e.get("insertion")]
    within3 = sum(i["offset_mm"] < 3 for i in ins)
    retried = [e for e in r.values() if (e.get("insertion") or {}).get("approaches", 0) > 1]
    once = [
        e
        for e in r.values()
        if e["stage"] == "leg_grasped" and (e.get("insertion") or {}).get("approaches") == 1
    ]
    line = (
        f"{name}: {sum(e['success'] for e in r.values())}/{len(r)}, stages {dict(stages)}; "
        f"first insertion within 3 mm {within3} of {len(ins)}"
        f"; retried {len(retried)}, of which assembled {sum(e['success'] for e in retried)}"
        f"; failed at leg_grasped after one approach {len(once)}"
    )
    if name.startswith("hier") and once:  # how long the selector kept the insert skill active
        line += f" (insert active median {median(e['primitive_steps'].get('insert', 0) for e in once)} steps)"
    print(line)


def paired(a, b):
    if not runs[a] or not runs[b]:
        return
    s = sorted(set(runs[a]) & set(runs[b]))
    ob = sum(runs[b][x]["success"] and not runs[a][x]["success"] for x in s)
    oa = sum(runs[a][x]["success"] and not runs[b][x]["success"] for x in s)
    sa, sb = sum(runs[a][x]["success"] for x in s), sum(runs[b][x]["success"] for x in s)
    print(
        f"{b} {sb} vs {a} {sa} of {len(s)}: {100 * (ob - oa) / len(s):+.2f} points, "
        f"only {b} {ob}, only {a} {oa}, p = {mcnemar_exact(oa, ob):.3f}"
    )


for a, b in (
    ("flat_tk", "hier_tk"),
    ("flat_skip", "flat_tk"),
    ("hier_skip", "hier_tk"),
    ("flat_skip", "hier_skip"),
):
    paired(a, b)
