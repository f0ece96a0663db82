#!/bin/bash
# release.sh clip: copy a finished stage-1 run into models/experts/ and evaluate the copy
cd "$(dirname "$0")/.."
clip=$1; run=runs/expert_$clip
mkdir -p models/experts/$clip
python -c "from polymimic.learn.checkpoint import slim_checkpoint as s; s('$run/checkpoints/best.pt','models/experts/$clip.pt')"
cp $run/metrics.csv $run/config.json $run/summary.json $run/eval_best.json models/experts/$clip/
tr '\r' '\n' < runs/expert_$clip.log | grep -v '^\s*$' | awk 'NR%20==0 || /stop_reason|error/' > models/experts/$clip/train_log.txt
python -m polymimic.cli eval --checkpoint models/experts/$clip.pt --out models/experts/$clip/eval
