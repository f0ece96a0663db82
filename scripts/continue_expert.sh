#!/usr/bin/env bash
# A pipeline expert that ended its time budget short of its goal (Table 1's stage-1 row says so):
# continue its run to MINUTES of training in all, release the new best into OUT/experts/ (the
# stage-1 row is then evaluated again by the next `polymimic pipeline` into OUT, and the
# distillations that have not started use the new expert).
#   scripts/continue_expert.sh CLIP MINUTES [RUNS_DIR [OUT]]
#   e.g. scripts/continue_expert.sh walk_backwards 40 runs/accad31 results/accad31
set -euo pipefail
clip=$1; minutes=$2; runs=${3:-runs/accad31}; out=${4:-results/accad31}
run=$runs/experts/$clip
polymimic train expert --run "$run" --resume --set max_minutes="$minutes"
python - "$run" "$out" "$clip" <<'PY'
import sys
from pathlib import Path

from polymimic.learn.pipeline import ROW_FILE, release_paths, release_run

run, out, clip = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
print("released", release_run(run, out, clip, "expert"))
(release_paths(out, clip, "expert")[1] / ROW_FILE).unlink(missing_ok=True)
PY
