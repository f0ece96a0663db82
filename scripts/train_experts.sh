#!/bin/bash
# The committed stage-1 recipe: each expert with the cpu preset, one torch + one physics thread
# per run so that two runs share the 2-core machine without oversubscription.
# usage: scripts/train_experts.sh clip:max_minutes ...   (resumes a run that has a checkpoint)
set -u
for spec in "$@"; do
  clip=${spec%%:*}; mins=${spec##*:}
  T="--set threads=1 --set env.sim.nthread=1 --set max_minutes=$mins"
  if [ -f runs/expert_$clip/checkpoints/last.pt ]; then
    polymimic train expert --run runs/expert_$clip --resume $T >> runs/expert_$clip.log 2>&1
  else
    polymimic train expert --clip $clip --preset cpu --run runs/expert_$clip $T > runs/expert_$clip.log 2>&1
  fi
  scripts/release_expert.sh $clip
done
