#!/usr/bin/env bash
# More plan consensus: the medoid of 16 draws per plan against the cpu preset's 8, the same two flat
# policies and the same 200 unseen seeds (100000-100199) as the DDIM-step experiment (dropout/drop0 and
# snippets/runs/demos_s1; their 8-draw rollouts are dropout/rollout_drop0.json and
# snippets/rollout_demos_s1.json).
set -euo pipefail
cmaskill rollout --policy dropout/drop0 --episodes 200 --workers 2 --plan-samples 16 --json rollout_demos_s0_draws16.json
cmaskill rollout --policy snippets/runs/demos_s1 --episodes 200 --workers 2 --plan-samples 16 --json rollout_demos_s1_draws16.json
cmaskill compare dropout/rollout_drop0.json rollout_demos_s0_draws16.json --names draws8,draws16 --json compare_draws_s0.json
cmaskill compare snippets/rollout_demos_s1.json rollout_demos_s1_draws16.json --names draws8,draws16 --json compare_draws_s1.json
