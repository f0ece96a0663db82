"""Does a change to the expert recipe help an expert that ended its budget short of its goal?
Continue a released expert for the same budget once per arm, each arm the release's own config
with its overrides, and evaluate every arm's best checkpoint on perturbed trials of a seed no
training evaluation used.

    python benchmarks/expert_ab.py CLIP --arm NAME [FIELD=VALUE ...] --arm NAME2 ... \
        [--released results/accad31] [--minutes 15] [--runs runs/expert_ab] [--only NAME]
        [--trials 16] [--trial-seed 1]

e.g. ``--arm base --arm gamma99 ppo.gamma=0.99``. Each arm warm-starts from
``RELEASED/experts/CLIP.pt`` as ``scripts/continue_expert.py`` does (normaliser frozen, a
fresh critic fitted alone first), with the same seed and one thread, in RUNS/CLIP/NAME, and
resumes that folder if interrupted. Arms run one after the other; ``--only NAME`` trains just
that arm, so two processes can train two arms side by side on two cores (then run once more
without ``--only``: finished arms are only evaluated). The machine's load decides the samples
a time budget buys, so the table prints them.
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
from polymimic.learn.pipeline import release_paths, run_status
from polymimic.learn.train import PPOTrainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clip")
    ap.add_argument("--arm", nargs="+", action="append", required=True,
                    metavar=("NAME", "FIELD=VALUE"),
                    help="an arm's name, then its overrides")  # fmt: skip
    ap.add_argument("--only", help="train only this arm (evaluate nothing)")
    ap.add_argument("--released", default="results/accad31")
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--runs", default="runs/expert_ab")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--trial-seed", type=int, default=1)
    args = ap.parse_args()
    arms = {name: overrides for name, *overrides in args.arm}
    if args.only is not None and args.only not in arms:
        ap.error(f"--only {args.only}: not one of the arms {sorted(arms)}")
    ckpt, logs = release_paths(Path(args.released), args.clip, "expert")
    base = from_dict(TrainConfig, json.loads((logs / "config.json").read_text()))
    base = merge(base, {"max_minutes": args.minutes, "threads": 1})
    print(f"machine: {cpu_name()} ({platform.machine()}); warm start {ckpt}")
    results = {}
    for name, overrides in arms.items():
        if args.only in (None, name):
            results[name] = train_arm(base, overrides, ckpt, Path(args.runs) / args.clip / name)
    if args.only is not None:
        return
    perturbed = PerturbedEvalConfig(trials=args.trials, seed=args.trial_seed)
    release = evaluate_checkpoint(ckpt, perturbed=perturbed)
    lines = [table_line("release (warm start)", "", release, "")]
    for name, (best, summary) in results.items():
        spent = f"{summary['samples'] / 1e6:.2f} M samples, {summary['wall_s'] / 60:.1f} min"
        r = evaluate_checkpoint(best, perturbed=perturbed)
        lines.append(table_line(name, " ".join(arms[name]), r, spent))
    print(f"\n{args.clip}: best checkpoint of each arm; robust = {args.trials} perturbed trials, "
          f"trial seed {args.trial_seed}")  # fmt: skip
    print("| arm | overrides | nominal success; gt_err | robust success | robust gt_err | "
          "trained |\n|---|---|---|---|---|---|")  # fmt: skip
    print("\n".join(lines))


def train_arm(base: TrainConfig, overrides: list[str], ckpt: Path, run: Path, kind="expert"):
    """Train (or resume, or find finished) one arm of ``kind`` from ``ckpt``; its best
    checkpoint and training summary. A run folder made with other overrides is an error, not
    silently reused."""
    warm = run.parent / f"{run.parent.name}_warm_start.pt"
    warm.parent.mkdir(parents=True, exist_ok=True)
    if not warm.is_file():
        shutil.copyfile(ckpt, warm)
    cfg = apply_overrides(base, overrides, where="--arm")
    status = run_status(run, cfg)
    if status == "done":
        summary = json.loads((run / "summary.json").read_text())
    else:
        resume = status == "partial"
        trainer = PPOTrainer(None if resume else cfg, run, resume=resume, kind=kind,
                             init_checkpoint=None if resume else warm)  # fmt: skip
        summary = trainer.train()
    return run / "checkpoints" / "best.pt", summary


def table_line(arm: str, overrides: str, r: dict, spent: str) -> str:
    return (f"| {arm} | {overrides} | {r['success']:.2f}; {r['gt_err']:.4f} m | "
            f"{r['robust_success']:.3f} | {r['robust_gt_err']:.4f} m | {spent} |")  # fmt: skip


if __name__ == "__main__":
    main()
