"""Ad hoc (the end-of-demo windows experiment, 2026-12-18): trace one hierarchical episode step by step — ee height/yaw, gripper, action, selector
probabilities, screw turns — to a JSON list. Usage: python trace_episode.py RUN_DIR SEED OUT.json (run from the
folder the run dir is relative to)."""

import json
import sys
from types import SimpleNamespace

import numpy as np
import torch

from cmaskill.checkpoint_policy import load_with_sampler
from cmaskill.skills.hierarchical import HierarchicalPolicy, hierarchical_env_kwargs
from cmaskill_sim.env import OneLegEnv

run, seed, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
torch.set_num_threads(1)
kw = hierarchical_env_kwargs(SimpleNamespace(path=run))
kw["randomness"] = "low"
pol = HierarchicalPolicy.load(run, "cpu", lambda p, d: load_with_sampler(p, d, None))
env = OneLegEnv(**kw)
torch.manual_seed(seed)
obs, info = env.reset(seed=seed)
pol.reset()
rows = []
for t in range(700):
    a = pol.select_action(obs)
    p = obs["proprio"]
    r6 = p[3:9]
    yaw = float(np.arctan2(r6[1], r6[0]))
    rows.append(
        dict(
            t=t,
            skill=pol.primitive,
            probs=[round(float(x), 3) for x in pol.last_probs],
            z=round(float(p[2]), 4),
            yaw=round(yaw, 3),
            width=round(float(p[15]), 4),
            a_grip=round(float(a[9]), 4),
            a_z=round(float(a[2]), 4),
            turns=round(float(info.get("screw_turns", 0.0)), 3),
            stage=info.get("stage"),
            stud=info.get("stud"),
        )
    )
    obs, _, term, trunc, info = env.step(a)
    if term or trunc:
        break
json.dump(rows, open(out, "w"))
print("steps", len(rows), "success", info.get("success"), "turns", info.get("screw_turns"))
