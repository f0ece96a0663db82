"""Give a pipeline expert that ended its time budget short of its goal (its Table 1 stage-1 row
says so) more training, and release the result in place of the old one.

    python scripts/continue_expert.py CLIP MINUTES [--runs runs/accad31] [--out results/accad31]

With the pipeline's run folder (RUNS/experts/CLIP/checkpoints/last.pt) on this machine, the run
resumes to MINUTES of training in all. Without it (a fresh clone holds only the release), a new
run RUNS/experts/CLIP_more trains for MINUTES with the released expert's own config, warm-started
from the released expert as the pipeline warm-starts from its unified policy (normaliser
frozen, critic fitted alone first). Its best replaces OUT/experts/CLIP.pt and its logs; the next
`polymimic pipeline` into OUT evaluates the stage-1 row again, and distillations that have not
started use the new expert.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from polymimic.configs import from_dict, merge
from polymimic.learn.config import TrainConfig
from polymimic.learn.pipeline import ROW_FILE, release_paths, release_run
from polymimic.learn.train import PPOTrainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clip")
    ap.add_argument("minutes", type=float, help="training minutes (in all, when resuming)")
    ap.add_argument("--runs", default="runs/accad31")
    ap.add_argument("--out", default="results/accad31")
    args = ap.parse_args()
    runs, out = Path(args.runs), Path(args.out)
    ckpt, logs = release_paths(out, args.clip, "expert")
    budget = [f"max_minutes={args.minutes}"]
    run = runs / "experts" / args.clip
    if not (run / "checkpoints" / "last.pt").is_file():  # a fresh clone: from the release
        run = runs / "experts" / f"{args.clip}_more"
    if (run / "checkpoints" / "last.pt").is_file():
        trainer = PPOTrainer(None, run, resume=True, overrides=budget)
    else:
        cfg = from_dict(TrainConfig, json.loads((logs / "config.json").read_text()))
        warm = run.with_name(f"{args.clip}_warm_start.pt")  # the release is replaced below
        warm.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ckpt, warm)
        trainer = PPOTrainer(
            merge(cfg, {"max_minutes": args.minutes}), run, kind="expert", init_checkpoint=warm
        )
    summary = trainer.train()
    print(json.dumps({k: summary.get(k) for k in ("stop_reason", "samples", "wall_s", "best")}))
    print("released", release_run(run, out, args.clip, "expert"))
    (logs / ROW_FILE).unlink(missing_ok=True)


if __name__ == "__main__":
    main()
