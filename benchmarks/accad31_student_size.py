"""Issue 14: is the 31-take student too small? The ACCAD-31 stage-2 distillation
(results/accad31/runs/stage2_bc75_dagger25_seed0/config.json: since 2026-12-24 the 1024-512
release, 854 iterations) with another actor and critic size for a sample budget, to compare at
equal samples (results/accad31/stage2_student_size/: the release's run was this script's
1024-512 run, and results/accad31/stage2_continued_7M/ the 512-256 one, resumed).

    python benchmarks/accad31_student_size.py RUN_FOLDER [--hidden 512 256]
        [--iterations 854] [--threads 2]

Run from the checkout root (the config names results/accad31/experts/). Resumes with
`polymimic train distill --resume --run RUN_FOLDER`; its metrics.csv and eval_best.json (16
perturbed trials per clip, trial seed 0, every 25 iterations) are the result.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from polymimic.configs import from_dict, merge
from polymimic.learn.config import DistillConfig
from polymimic.learn.distill import DistillTrainer

STAGE2 = Path("results/accad31/runs/stage2_bc75_dagger25_seed0/config.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--hidden", type=int, nargs="+", default=[512, 256])
    ap.add_argument("--iterations", type=int, default=854, help="8,192 samples each")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    hidden = tuple(args.hidden)
    cfg = merge(
        from_dict(DistillConfig, json.loads(STAGE2.read_text())),
        {
            "policy": {"actor_hidden": hidden, "critic_hidden": hidden},
            "max_minutes": 0.0,
            "max_iterations": args.iterations,
            "threads": args.threads,
            "env": {"sim": {"nthread": args.threads}},
        },
    )
    DistillTrainer(cfg, Path(args.run), show_progress=True).train()


if __name__ == "__main__":
    main()
