#!/usr/bin/env bash
# The first learned policy at `med` randomness: 50 expert demos collected at med with the default recipe
# (recovery 0.5), the flat policy trained 12 000 steps (the one-command study's flat arm's scale), rolled
# out on 200 unseen seeds at med. Paths: runs/ = this experiment's folder.
set -euo pipefail
cmaskill collect --n 50 --randomness med --out runs/data/one_leg_med.h5                 # 36 s, 2 workers
cmaskill train --data runs/data/one_leg_med.h5 --steps 12000 --out runs/flat_med        # 24.2 min
cmaskill rollout --policy runs/flat_med --randomness med --episodes 200 --workers 2 --json rollout_flat_med.json   # 17.2 min
cmaskill rollout --policy study/runs/flat --randomness med --episodes 100 --workers 2 --json rollout_flat_low_at_med_100.json   # the study's low-trained flat policy, 6.8 min
