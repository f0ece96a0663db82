#!/bin/bash
# release_expert.sh CLIP [RUN [CHECKPOINT [ROBUST_SEED [ROBUST_TRIALS]]]]: copy a finished
# stage-1 run's CHECKPOINT (default best; RUN default runs/robust_experts/CLIP) into
# polymimic/models/experts/ and evaluate the copy:
#   CLIP/eval.json         nominal + 4 perturbed trials (seed 0): what tests/test_committed_models.py
#                          reproduces
#   CLIP/eval_robust.json  ROBUST_TRIALS (default 32) perturbed trials of ROBUST_SEED (default
#                          1), a seed that did not pick the checkpoint (the trainers' periodic
#                          evaluation uses 0): the reported figure
set -euo pipefail
cd "$(dirname "$0")/.."
clip=$1; run=${2:-runs/robust_experts/$clip}; ckpt=${3:-best}; robust_seed=${4:-1}; robust_trials=${5:-32}
dst=polymimic/models/experts
mkdir -p $dst/$clip
python -c "from polymimic.policy.checkpoint import slim_checkpoint as s; s('$run/checkpoints/$ckpt.pt','$dst/$clip.pt')"
# the release digests cover every shipped .pt (the loader refuses a shipped file that differs)
(cd polymimic/models && find . -name '*.pt' | sort | xargs sha256sum > SHA256SUMS)
rm -f $dst/$clip/train_log.txt
for f in metrics.csv config.json summary.json eval_best.json; do cp $run/$f $dst/$clip/; done
python -m polymimic.cli eval --checkpoint $dst/$clip.pt --trials 4 --out $dst/$clip/eval
python -m polymimic.cli eval --checkpoint $dst/$clip.pt --trials $robust_trials --trial-seed $robust_seed --out $dst/$clip/eval_robust
