#!/usr/bin/env bash
# Fewer denoising steps per plan: 5 DDIM steps against the default 10, the same two flat policies and
# the same 200 unseen seeds (100000-100199). The policies: the study base trained on 4000 steps on the
# demos, training seed 0 (dropout/drop0, the modality-dropout experiment's control) and seed 1
# (snippets/runs/demos_s1, the corrective-snippet experiment's); their 10-step rollouts are those
# experiments' rollout_drop0.json and rollout_demos_s1.json.
set -euo pipefail
cmaskill rollout --policy dropout/drop0 --episodes 200 --workers 2 --inference-steps 5 --json rollout_demos_s0_ddim5.json
cmaskill rollout --policy snippets/runs/demos_s1 --episodes 200 --workers 2 --inference-steps 5 --json rollout_demos_s1_ddim5.json
cmaskill compare dropout/rollout_drop0.json rollout_demos_s0_ddim5.json --names ddim10,ddim5 --json compare_ddim_s0.json
cmaskill compare snippets/rollout_demos_s1.json rollout_demos_s1_ddim5.json --names ddim10,ddim5 --json compare_ddim_s1.json
