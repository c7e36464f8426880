#!/usr/bin/env bash
# Corrective snippets at the insertion (`collect --snippets`): the one-command study's 8000-step base
# trained on for 4000 steps on its demos with and without 200 snippets merged in, flat and as the
# hierarchy's skills, two training seeds each; every policy rolled out on the same 200 unseen seeds
# (100000-100199). Paths: study/ = the study folder of 2026-12-23, dropout/ = the modality-dropout
# experiment's folder (its drop0 run is the flat seed-0 reference), select/ = the importance-selection
# experiment's folder (its all-modality hierarchies are the hierarchy references), runs/ = this one's.
set -euo pipefail
D=study/data/one_leg.h5; B=study/runs/base
LR=0.00013498374056721197   # the rate the study's skills continue at (the base's stretched schedule at 8000/12000)
cmaskill collect --snippets 4 --n 200 --seed 0 --workers 2 --out runs/snippets.h5      # 37.6 s
cmaskill merge $D runs/snippets.h5 --out runs/merged.h5                                 # 50 demos + 200 snippets
# flat: three trainings side by side, one thread each (12.3 min)
cmaskill train --data runs/merged.h5 --init-from $B --steps 4000 --lr $LR --threads 1 --seed 0 --out runs/snip_s0 &
cmaskill train --data runs/merged.h5 --init-from $B --steps 4000 --lr $LR --threads 1 --seed 1 --out runs/snip_s1 &
cmaskill train --data $D --init-from $B --steps 4000 --lr $LR --threads 1 --seed 1 --out runs/demos_s1 &
wait
for r in snip_s0 snip_s1 demos_s1; do                                                   # ~10 min each
  cmaskill rollout --policy runs/$r --episodes 200 --workers 2 --json rollout_$r.json
done
cmaskill compare dropout/rollout_drop0.json rollout_snip_s0.json --names demos,snippets --json compare_s0.json
cmaskill compare rollout_demos_s1.json rollout_snip_s1.json --names demos,snippets --json compare_s1.json
# the hierarchy: the insert skill and the selector see the snippets (their windows are insert windows;
# the few screw steps at a snippet's end fall in the dropped end windows), the other five skills train
# exactly as the all-modality skills of the importance-selection experiment
T='{"threads": 1}'
for s in 0 1; do                                                                        # 9.5 min together
  cmaskill train-skills --data runs/merged.h5 --labels expert --modalities all --init-from $B --total-steps 4000 \
      --baseline study/runs/flat --train-options "$T" --seed $s --out runs/skills_snip_s$s &
done
wait
for s in 0 1; do                                                                        # ~10 min each
  cmaskill rollout --policy runs/skills_snip_s$s --hierarchical --episodes 200 --seed 100000 --workers 2 \
      --json rollout_skills_snip_s$s.json
done
cmaskill compare select/rollout_all_s0.json rollout_skills_snip_s0.json --names demos,snippets --json compare_skills_s0.json
cmaskill compare select/rollout_all_s1.json rollout_skills_snip_s1.json --names demos,snippets --json compare_skills_s1.json
