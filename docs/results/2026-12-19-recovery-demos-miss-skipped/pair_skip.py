"""Ad hoc (recovery demos with the miss skipped, 2026-12-19): the arms trained on the recovery demos with the miss left out (`--deliberate
skip`) against each other, against the same arms with the miss kept (2026-12-18) and against the
clean-demo arms (end windows dropped, 2026-12-18); every arm from the same 22 000-step base, training seed 0, `drop`, the
same 200 env seeds, paired by env seed. Prints success, furthest stages, where the first insertion
came down, how many episodes retried, and the paired differences (the miss-kept experiment's pairings included).

Run from docs/results/ (it reads the per-episode JSONs of those three experiments there)."""

import glob
import json
from collections import Counter
from statistics import median

from cmaskill.rollout_compare import mcnemar_exact


def load(pattern):
    return {e["seed"]: e for f in sorted(glob.glob(pattern)) for e in json.load(open(f))["per_episode"]}


runs = {
    "flat": load("2026-12-18-end-windows-drop/flatdrop_1*.json"),
    "hier": load("2026-12-18-end-windows-drop/hierdrop_1*.json"),
    "flat_rec": load("2026-12-18-recovery-demos-miss-kept/flatrec_1*.json"),
    "hier_rec": load("2026-12-18-recovery-demos-miss-kept/hierrec_1*.json"),
    "flat_skip": load("2026-12-19-recovery-demos-miss-skipped/flatskip_1*.json"),
    "hier_skip": load("2026-12-19-recovery-demos-miss-skipped/hierskip_1*.json"),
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
    )
    if name not in ("flat", "hier"):  # the approach counter postdates the end-windows records
        line += f"; retried {len(retried)}, of which assembled {sum(e['success'] for e in retried)}"
        line += f"; failed at leg_grasped after one approach {len(once)}"
        if name.startswith("hier"):  # how long the selector kept the insert skill active
            ins_steps = [e["primitive_steps"].get("insert", 0) for e in once]
            line += f" (insert active median {median(ins_steps)} steps)"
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
    ("flat_skip", "hier_skip"),
    ("flat_rec", "flat_skip"),
    ("hier_rec", "hier_skip"),
    ("flat", "flat_skip"),
    ("hier", "hier_skip"),
    ("flat_rec", "hier_rec"),
    ("flat", "flat_rec"),
    ("hier", "hier_rec"),
    ("flat", "hier"),
):
    paired(a, b)
