"""Do failure-weighted training starts (polymimic.env.starts) help an expert that falls at one
hard part of its clip? Continue a released expert for the same budget twice, with the uniform
start draw and with failure-weighted starts, and evaluate both arms' best checkpoints on
perturbed trials of a seed no training evaluation used.

    python benchmarks/adaptive_starts_ab.py CLIP [--released results/accad31] [--minutes 15]
        [--arms uniform adaptive] [--runs runs/adaptive_ab] [--trials 16] [--trial-seed 1]
        [--set env.adaptive_starts.bin_s=0.5 ...]

Each arm warm-starts from ``RELEASED/experts/CLIP.pt`` with the release's own config (as
``scripts/continue_expert.py`` does), the same seed, one thread, and resumes its run folder if
interrupted. Arms run one after the other; the machine's load decides the samples a time budget
buys, so the table prints them. ``--set`` overrides apply to the adaptive arm only.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
from pathlib import Path

from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.configs import apply_overrides, from_dict, merge
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint
from polymimic.learn.config import TrainConfig
from polymimic.learn.pipeline import release_paths
from polymimic.learn.train import PPOTrainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clip")
    ap.add_argument("--released", default="results/accad31")
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--arms", nargs="+", default=["uniform", "adaptive"],
                    choices=["uniform", "adaptive"])  # fmt: skip
    ap.add_argument("--runs", default="runs/adaptive_ab")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--trial-seed", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    ckpt, logs = release_paths(Path(args.released), args.clip, "expert")
    base = from_dict(TrainConfig, json.loads((logs / "config.json").read_text()))
    base = merge(base, {"max_minutes": args.minutes, "threads": 1})
    perturbed = PerturbedEvalConfig(trials=args.trials, seed=args.trial_seed)
    print(f"machine: {cpu_name()} ({platform.machine()}); warm start {ckpt}")
    before = evaluate_checkpoint(ckpt, perturbed=perturbed)
    lines = [_line("release (warm start)", before, "")]
    for arm in args.arms:
        cfg = merge(base, {"env": {"adaptive_starts": {"enabled": arm == "adaptive"}}})
        if arm == "adaptive":
            cfg = apply_overrides(cfg, args.overrides)
        run = Path(args.runs) / args.clip / arm
        warm = run.parent / f"{args.clip}_warm_start.pt"
        warm.parent.mkdir(parents=True, exist_ok=True)
        if not warm.is_file():
            shutil.copyfile(ckpt, warm)
        resume = (run / "checkpoints" / "last.pt").is_file()
        trainer = PPOTrainer(None if resume else cfg, run, resume=resume, kind="expert",
                             init_checkpoint=None if resume else warm)  # fmt: skip
        summary = trainer.train()
        best = evaluate_checkpoint(run / "checkpoints" / "best.pt", perturbed=perturbed)
        spent = f"{summary['samples'] / 1e6:.2f} M samples, {summary['wall_s'] / 60:.1f} min"
        lines.append(_line(arm, best, spent))
    print(f"\n{args.clip}: best checkpoint of each arm; robust = {args.trials} perturbed trials, "
          f"trial seed {args.trial_seed}")  # fmt: skip
    print("| arm | nominal success; gt_err | robust success | robust gt_err | trained |")
    print("|---|---|---|---|---|")
    print("\n".join(lines))


def _line(arm: str, r: dict, spent: str) -> str:
    return (f"| {arm} | {r['success']:.2f}; {r['gt_err']:.4f} m | {r['robust_success']:.3f} | "
            f"{r['robust_gt_err']:.4f} m | {spent} |")  # fmt: skip


if __name__ == "__main__":
    main()
