#!/usr/bin/env bash
# A hierarchy trained with modality dropout 0.25 (expert labels, all four modalities, from the one-command
# study's 8000-step base, its 4000 skill steps): the dropout policy itself serves every skill, and is
# rolled out unmasked and with the importance selection's masks, each only while its skill is active.
# Paths: study/ = the study folder of 2026-12-23, runs/ = this experiment's.
set -euo pipefail
cmaskill train-skills --data study/data/one_leg.h5 --labels expert --modalities all --init-from study/runs/base \
    --total-steps 4000 --baseline study/runs/flat --train-options '{"modality_dropout": 0.25, "threads": 1}' \
    --seed 0 --out runs/drop_skills                      # 38 min, beside another training and the test suite
M='grip_move_base:front_rgb;reach_leg:front_rgb;grip_move_leg:front_rgb,wrist_rgb,tactile;insert:front_rgb;screw:front_rgb,wrist_rgb,tactile'
for seed in 100000 100100; do
  cmaskill rollout --policy runs/drop_skills --hierarchical --episodes 100 --seed $seed --workers 2 --json rollout_unmasked_$seed.json
  cmaskill rollout --policy runs/drop_skills --hierarchical --mask "$M" --episodes 100 --seed $seed --workers 2 --json rollout_masked_$seed.json
done
cmaskill compare rollout_unmasked_100000.json,rollout_unmasked_100100.json rollout_masked_100000.json,rollout_masked_100100.json \
    --names unmasked,importance_masks --json compare.json > compare.txt
