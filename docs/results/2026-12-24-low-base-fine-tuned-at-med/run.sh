#!/usr/bin/env bash
# Does a base trained at `low` help at `med`? The one-command study's 8000-step base (50 `low` recovery
# demos) trained 4000 more steps on the 50 `med` demos, against the flat policy trained 12000 steps on the
# `med` demos alone (the same total steps), both rolled out on the same 200 unseen `med` seeds.
# Paths: study/ = the study folder of 2026-12-23, med/ = the first-policy-at-med experiment's folder.
set -euo pipefail
cmaskill train --data med/data/one_leg_med.h5 --init-from study/runs/base --steps 4000 --lr 0.00013498374056721197 \
    --threads 2 --out runs/low_base_med4k                                  # 5.5 min, 11.6 steps/s
cmaskill rollout --policy runs/low_base_med4k --randomness med --episodes 200 --workers 2 \
    --json rollout_low_base_med4k.json                                     # 13.7 min
cmaskill compare med/rollout_flat_med.json rollout_low_base_med4k.json --names med_only,low_base_then_med \
    --json compare_low_base.json
