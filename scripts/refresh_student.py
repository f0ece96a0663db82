"""Refresh a released unified policy after some of its experts improved, without a full
redistillation: stage 2 again, warm-started from the released policy, with the released stage-2
run's own config and its experts as they are now (the files its config names), student-driven
envs from the first iteration (no BC warm-up).

    python scripts/refresh_student.py --run RUNS/refresh [--released results/accad31]
        [--init CHECKPOINT] [--minutes 60] [--set FIELD=VALUE ...]

--init defaults to the release's stage-3 checkpoint (RELEASED/checkpoints/stage3_*_seed0.pt);
the defaults it changes in the stage-2 config are printed. An interrupted run resumes from its
folder. Evaluate the result on unseen trials afterwards, e.g. `polymimic eval --checkpoint
RUN/checkpoints/best.pt --trials 16 --trial-seed 1`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from polymimic.configs import apply_overrides
from polymimic.errors import UserError
from polymimic.learn.config import distill_config_from_dict
from polymimic.learn.distill import DistillTrainer

# a warm student needs no BC warm-up; a smaller step than a fresh student's 3e-4 keeps it near
# the policy it starts from while the aggregation dataset refills
REFRESH = ["warmup_iterations=0", "lr=1e-4", "lr_final_frac=0.1", "max_iterations=100000"]


def only(paths: list[Path], what: str) -> Path:
    if len(paths) != 1:
        raise UserError(f"expected one {what}, found {[str(p) for p in paths]}")
    return paths[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, type=Path)
    ap.add_argument("--released", default="results/accad31", type=Path)
    ap.add_argument("--init", type=Path, help="default: the release's stage-3 checkpoint")
    ap.add_argument("--minutes", type=float, default=60.0, help="training minutes in all")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args()
    budget = [f"max_minutes={args.minutes}"]
    if (args.run / "checkpoints" / "last.pt").is_file():
        trainer = DistillTrainer(None, args.run, resume=True, overrides=budget + args.set)
    else:
        runs = sorted((args.released / "runs").glob("stage2_*_seed0"))
        config = only(runs, "stage-2 run of seed 0") / "config.json"
        init = args.init or only(
            sorted((args.released / "checkpoints").glob("stage3_*_seed0.pt")), "stage-3 release"
        )
        overrides = REFRESH + budget + args.set
        print(f"config {config} with {' '.join(overrides)}; warm start {init}")
        cfg = apply_overrides(distill_config_from_dict(json.loads(config.read_text())), overrides)
        trainer = DistillTrainer(cfg, args.run, init_checkpoint=init)
    summary = trainer.train()
    print(json.dumps({k: summary.get(k) for k in ("stop_reason", "samples", "wall_s", "best")}))


if __name__ == "__main__":
    main()
