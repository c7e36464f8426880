"""Ad hoc (the switch-rule vote experiment, 2026-12-18): the active skill over an episode under the consecutive and the vote regression
rules, for the development episodes that never grasped the leg. Run in this folder:
``python plot_regress.py regress_dev.png``."""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

NAMES = ["reach_base", "grip_move_base", "reach_leg", "grip_move_leg", "insert", "screw"]


def load(files: list[str]) -> dict[int, dict]:
    return {e["seed"]: e for f in files for e in json.load(open(f))["per_episode"]}


base = load(["devbase_90000.json", "devbase_90050.json"])
vote = load(["devA_90000.json", "devA_90050.json"])
seeds = [s for s in sorted(base) if base[s]["stage"] == "top_in_fixture"]
fig, axes = plt.subplots(len(seeds), 1, figsize=(9, 1.9 * len(seeds)), sharex=True)
for ax, s in zip(axes, seeds, strict=True):
    for ep, label, colour in (
        (base[s], "30 consecutive (default)", "tab:blue"),
        (vote[s], "7 of the last 10", "tab:red"),
    ):
        xs, ys = [], []
        for seg in ep["policy_stats"]["skill_segments"]:
            k = NAMES.index(seg["skill"])
            xs += [seg["start"], seg["start"] + seg["steps"]]
            ys += [k, k]
        ax.plot(xs, ys, color=colour, lw=1.4, label=label, alpha=0.85)
    ax.set_yticks(range(len(NAMES)))
    ax.set_yticklabels(NAMES, fontsize=7)
    ax.set_title(f"seed {s}: {'assembled' if vote[s]['success'] else 'failed'} with both rules", fontsize=8)
axes[0].legend(fontsize=7, loc="lower right")
axes[-1].set_xlabel("env step")
fig.tight_layout()
fig.savefig(sys.argv[1], dpi=110)
