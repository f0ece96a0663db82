#!/usr/bin/env bash
# Stage-1 experts with the robust recipe (issue 13), warm-started from the previous (nominal)
# experts, one clip after another; a finished clip is skipped and a partial one resumed, so
# this script can be rerun after any interruption.
#   scripts/train_robust_experts.sh [RUNS_DIR] [CLIP ...]
# Each run stops once its periodic evaluation (nominal + 16 perturbed trials) has success 1,
# gt_err <= 0.06 m and robust success 1, or after 20 minutes.
set -euo pipefail
runs=${1:-runs/robust_experts}
shift || true
clips=("$@")
[ ${#clips[@]} -gt 0 ] || clips=(walk skip_to_stand swing crouch crawl crouch_to_lie)
init_dir=${INIT_DIR:-$(python -c "from polymimic.dataset import SHIPPED_EXPERTS; print(SHIPPED_EXPERTS)")}
recipe=(
  --set env.perturb.yaw_deg=180 --set env.perturb.xy_offset_m=1.0
  --set env.perturb.height_offset_m=0.015 --set env.perturb.joint_noise_rad=0.08
  --set env.perturb.joint_vel_noise=0.8 --set eval_trials=16 --set eval_every=10
  --set freeze_actor_normalizer=true --set ppo.critic_warmup_iterations=20
  --set max_minutes=20 --set env.sim.nthread=1 --set threads=1
)
for clip in "${clips[@]}"; do
  run=$runs/$clip
  if [ -f "$run/summary.json" ]; then
    echo "[robust experts] $clip: done ($run)"
  elif [ -f "$run/checkpoints/last.pt" ]; then
    echo "[robust experts] $clip: resuming $run"
    polymimic train expert --run "$run" --resume
  else
    echo "[robust experts] $clip: from $init_dir/$clip.pt"
    polymimic train expert --clip "$clip" --init "$init_dir/$clip.pt" --run "$run" "${recipe[@]}"
  fi
done
