#!/bin/bash
# release_unified.sh SLUG [TABLE_DIR [NAME]]: ship Table 1's checkpoint TABLE_DIR/checkpoints/SLUG.pt
# (TABLE_DIR default results/table1_robust) as the released unified policy NAME (default
# robust_SLUG) in polymimic/models/unified/, and evaluate the copy:
#   NAME/eval.json         nominal + 4 perturbed trials (seed 0): what tests/test_committed_models.py
#                          reproduces
#   NAME/eval_robust.json  32 perturbed trials of seed 1, a seed that neither picked the
#                          checkpoint nor made Table 1 (both use seed 0): the reported figure
# EVAL_TRIALS (default 4; empty: the nominal rollout only) and ROBUST_TRIALS (default 32) set
# the two evaluations' trial counts: the 31-take accad31 policy was released with
#   EVAL_TRIALS= ROBUST_TRIALS=16 scripts/release_unified.sh stage3_bc75_dagger25_ppo_seed0 \
#       results/accad31 accad31
# (its nominal eval keeps the test suite's reproduction short; 16 trials is its reported figure).
# `polymimic demo` runs the model that polymimic/models/released.toml names in [demo].
set -euo pipefail
cd "$(dirname "$0")/.."
slug=$1; table=${2:-results/table1_robust}; name=${3:-robust_$slug}
dst=polymimic/models/unified
mkdir -p $dst/$name
cp $table/checkpoints/$slug.pt $dst/$name.pt
(cd polymimic/models && find . -name '*.pt' | sort | xargs sha256sum > SHA256SUMS)
for f in metrics.csv config.json summary.json eval_best.json table1_row.json; do
  cp $table/runs/$slug/$f $dst/$name/
done
eval_trials=${EVAL_TRIALS-4}; robust_trials=${ROBUST_TRIALS:-32}
python -m polymimic.cli eval --checkpoint $dst/$name.pt ${eval_trials:+--trials $eval_trials} \
  --out $dst/$name/eval
python -m polymimic.cli eval --checkpoint $dst/$name.pt --trials $robust_trials --trial-seed 1 \
  --out $dst/$name/eval_robust
