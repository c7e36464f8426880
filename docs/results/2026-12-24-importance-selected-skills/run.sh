#!/usr/bin/env bash
# Skills fed only the modalities measured importance keeps (the dropout-0.25 policy's importance.json,
# tolerance 0.02) against skills fed all four: both specialised from the one-command study's 8000-step
# base with the study's 4000 skill steps, two training draws (seed 0 of the all-modality skills is the
# study's own runs/skills_expert), each hierarchy rolled out on the same 200 unseen seeds.
# Paths: study/ = the study folder of 2026-12-23, dropout/ = the modality-dropout experiment's folder,
# runs/ = this experiment's.
set -euo pipefail
D=study/data/one_leg.h5; B=study/runs/base; I=dropout/importance.json
T='{"threads": 1}'   # the three trainings side by side, one thread each
cmaskill train-skills --data $D --labels expert --modalities importance --importance $I --init-from $B \
    --total-steps 4000 --baseline study/runs/flat --train-options "$T" --seed 0 --out runs/imp_s0 &
cmaskill train-skills --data $D --labels expert --modalities importance --importance $I --init-from $B \
    --total-steps 4000 --baseline study/runs/flat --train-options "$T" --seed 1 --out runs/imp_s1 &
cmaskill train-skills --data $D --labels expert --modalities all --init-from $B \
    --total-steps 4000 --baseline study/runs/flat --train-options "$T" --seed 1 --out runs/all_s1 &
wait                                                       # 15.1 min
run() { cmaskill rollout --policy $2 --hierarchical --episodes 200 --seed 100000 --workers 2 --json rollout_$1.json; }
run all_s0 study/runs/skills_expert                        # 10-11 min each
run imp_s0 runs/imp_s0
run all_s1 runs/all_s1
run imp_s1 runs/imp_s1
cmaskill compare rollout_all_s0.json rollout_imp_s0.json --names all_modalities,importance_selected --json compare_s0.json > compare_s0.txt
cmaskill compare rollout_all_s1.json rollout_imp_s1.json --names all_modalities,importance_selected --json compare_s1.json > compare_s1.txt
python retraining.py > retraining.md                       # retrained cost against measured importance
