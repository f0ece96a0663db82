#!/bin/bash
# release_unified.sh SLUG [TABLE_DIR [NAME]]: ship Table 1's checkpoint TABLE_DIR/checkpoints/SLUG.pt
# (TABLE_DIR default results/table1_robust) as the released unified policy NAME (default
# robust_SLUG) in polymimic/models/unified/, and evaluate the copy:
#   NAME/eval.json         nominal + 4 perturbed trials (seed 0): what tests/test_committed_models.py
#                          reproduces
#   NAME/eval_robust.json  32 perturbed trials of seed 1, a seed that neither picked the
#                          checkpoint nor made Table 1 (both use seed 0): the reported figure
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
python -m polymimic.cli eval --checkpoint $dst/$name.pt --trials 4 --out $dst/$name/eval
python -m polymimic.cli eval --checkpoint $dst/$name.pt --trials 32 --trial-seed 1 --out $dst/$name/eval_robust
