#!/bin/bash
# release.sh clip: copy a finished stage-1 run into polymimic/models/experts/ and evaluate the copy
cd "$(dirname "$0")/.."
clip=$1; run=runs/expert_$clip
mkdir -p polymimic/models/experts/$clip
python -c "from polymimic.policy.checkpoint import slim_checkpoint as s; s('$run/checkpoints/best.pt','polymimic/models/experts/$clip.pt')"
# the release digests cover every shipped .pt (the loader refuses a shipped file that differs)
(cd polymimic/models && find . -name '*.pt' | sort | xargs sha256sum > SHA256SUMS)
cp $run/metrics.csv $run/config.json $run/summary.json $run/eval_best.json polymimic/models/experts/$clip/
tr '\r' '\n' < runs/expert_$clip.log | grep -v '^\s*$' | awk 'NR%20==0 || /stop_reason|error/' > polymimic/models/experts/$clip/train_log.txt
python -m polymimic.cli eval --checkpoint polymimic/models/experts/$clip.pt --out polymimic/models/experts/$clip/eval
