"""Issue 14: is the 31-take student too small? The ACCAD-31 stage-2 distillation
(results/accad31/runs/stage2_bc75_dagger25_seed0/config.json: since 2026-12-24 the 1024-512
release, 854 iterations) with another actor and critic size for a sample budget, to compare at
equal samples (results/accad31/stage2_student_size/: the release's run was this script's
1024-512 run, and results/accad31/stage2_continued_7M/ the 512-256 one, resumed).

    python benchmarks/accad31_student_size.py RUN_FOLDER [--hidden 512 256]
        [--iterations 854] [--threads 2]

Run from the checkout root (the config names results/accad31/experts/). Run again to resume
where RUN_FOLDER stopped; its metrics.csv and eval_best.json (16
perturbed trials per clip, trial seed 0, every 25 iterations) are the result.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from _distill_variant import train, variant_config  # benchmarks/, the script's folder

STAGE2 = Path("results/accad31/runs/stage2_bc75_dagger25_seed0/config.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--hidden", type=int, nargs="+", default=[512, 256])
    ap.add_argument("--iterations", type=int, default=854, help="8,192 samples each")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cfg = variant_config(STAGE2, args.iterations, args.threads, hidden=tuple(args.hidden))
    train(cfg, Path(args.run), args.threads)


if __name__ == "__main__":
    main()
