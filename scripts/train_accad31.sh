#!/usr/bin/env bash
# Issue 14: one policy for all 31 shipped ACCAD takes, and the leave-out test. Resumable: rerun
# after any interruption (finished runs are reused from the runs folder or from the released
# outputs in results/, partial ones resume from their last checkpoint).
#   scripts/train_accad31.sh [RUNS_DIR]
# 1. `accad31`: an expert for every take without one (warm-started from the shipped robust
#    unified policy), released into results/accad31/experts/; one distillation of all 31 and
#    its fine-tune. 2. `accad31_leave_out`: the same on the 23 training takes, reusing those
#    experts, with the 8 held-out takes scored zero-shot (results/accad31_leave_out.md).
set -euo pipefail
runs=${1:-runs}
shipped=$(python -c "from polymimic.dataset import SHIPPED_EXPERTS; print(SHIPPED_EXPERTS)")
polymimic pipeline --preset accad31 --jobs 2 --runs "$runs/accad31" --out results/accad31
polymimic pipeline --preset accad31_leave_out --jobs 2 --runs "$runs/accad31_leave_out" \
  --out results/accad31_leave_out --experts-dir "$shipped" results/accad31/experts
