#!/bin/bash
# Run ON THE DEVICE (one call, after every part of .whl/parts has arrived; see README below):
# installs the carried wheels into /tmp/site, then runs the GPU tests, the scaling benchmark and
# a short paper-scale walk expert on warp, writing everything under $OUT.
#
# From this machine, with the parts from prepare_wheels.sh, one call per part, back to back:
#   run(command="mkdir -p /tmp/p && cp .whl/parts/* /tmp/p/ && ls /tmp/p", carry=[".whl"])
#   ... (between calls: keep only the next part in .whl/parts, the rest aside)
#   run(command="cp .whl/parts/* /tmp/p/ && bash scripts/device/check.sh", carry=[".whl"])
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
cd "$(dirname "$0")/../.."
if [ ! -d /tmp/site/warp ]; then
    mkdir -p /tmp/whl && cat /tmp/p/wheels.tar.* | tar -xf - -C /tmp/whl || exit 3
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site /tmp/whl/wheels/*.whl || exit 3
fi
export PYTHONPATH=/tmp/site:$PWD
{ nvidia-smi -L; python3 -c "import torch, warp, mujoco, mujoco_warp; print(torch.__version__,
  warp.__version__, mujoco.__version__, torch.cuda.get_device_name())"; } 2>&1 | tee "$OUT/env.txt"
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_device.py tests/test_sim_warp.py \
    2>&1 | tail -30 | tee "$OUT/tests.txt"
timeout 240 python3 benchmarks/gpu_throughput.py --sizes 1024 4096 16384 2>&1 \
    | tee "$OUT/gpu_throughput.txt"
timeout 150 python3 -m polymimic.cli train expert --clip walk --preset paper \
    --set env.backend=warp --set max_minutes=2 --set eval_every=25 --run /tmp/walk_gpu \
    2>&1 | tr '\r' '\n' | grep -v '^\s*$' | tail -20 | tee "$OUT/walk_paper_warp.txt"
cp /tmp/walk_gpu/metrics.csv "$OUT/walk_metrics.csv" 2>/dev/null
true
