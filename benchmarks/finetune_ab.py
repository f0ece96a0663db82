"""Does a change to the stage-3 recipe help? Fine-tune a committed student once per arm, each
arm the committed stage-3 row's own config with its overrides, and evaluate the row and every
arm's best and end-of-budget checkpoints on perturbed trials of a seed no training evaluation
used.

    python benchmarks/finetune_ab.py --arm NAME [FIELD=VALUE ...] --arm NAME2 ... \
        [--table results/accad31] [--row stage3_bc75_dagger25_ppo_seed0] \
        [--runs runs/finetune_ab] [--threads 2] [--trials 16] [--trial-seed 1]

e.g. ``--arm adaptive env.adaptive_starts.enabled=true``. Each arm starts from the row's
student (``TABLE/checkpoints/stage2_...pt``) with the row's config (``TABLE/runs/ROW/
config.json``: same seed, samples and model selection by trial seed 0), in RUNS/NAME, and
resumes that folder if interrupted. The row's own figures are re-evaluated on the same trials,
so the table compares like with like.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from _machine import cpu_name  # benchmarks/, the script's folder
from expert_ab import table_line, train_arm
from finetune_vs_student import student_of

from polymimic.configs import from_dict, merge
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint
from polymimic.learn.config import TrainConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", nargs="+", action="append", required=True,
                    metavar=("NAME", "FIELD=VALUE"),
                    help="an arm's name, then its overrides")  # fmt: skip
    ap.add_argument("--table", type=Path, default=Path("results/accad31"))
    ap.add_argument("--row", default="stage3_bc75_dagger25_ppo_seed0")
    ap.add_argument("--runs", type=Path, default=Path("runs/finetune_ab"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--trial-seed", type=int, default=1)
    args = ap.parse_args()
    arms = {name: overrides for name, *overrides in args.arm}
    student = student_of(args.table, args.row)
    base = from_dict(
        TrainConfig, json.loads((args.table / "runs" / args.row / "config.json").read_text())
    )
    threads = {"threads": args.threads, "env": {"sim": {"nthread": args.threads}}}
    base = merge(base, threads)
    print(f"machine: {cpu_name()} ({platform.machine()}); student {student}")
    results = {
        name: train_arm(base, overrides, student, args.runs / name, kind="finetune")
        for name, overrides in arms.items()
    }
    perturbed = PerturbedEvalConfig(trials=args.trials, seed=args.trial_seed)
    evals = {"committed": evaluate_checkpoint(args.table / "checkpoints" / f"{args.row}.pt",
                                              perturbed=perturbed)}  # fmt: skip
    lines = [table_line(f"{args.row} (committed)", "", evals["committed"], "")]
    for name, (best, summary) in results.items():
        spent = f"{summary['samples'] / 1e6:.2f} M samples, {summary['wall_s'] / 60:.1f} min"
        for which, ckpt in (("best", best), ("end", best.with_name("last.pt"))):
            evals[f"{name}, {which}"] = r = evaluate_checkpoint(ckpt, perturbed=perturbed)
            lines.append(table_line(f"{name}, {which}", " ".join(arms[name]), r, spent))
            print(lines[-1], flush=True)
    clips = list(evals["committed"]["clips"])
    print(f"\n{args.row} of {args.table}, {len(clips)} clips: robust = {args.trials} "
          f"perturbed trials, trial seed {args.trial_seed}")  # fmt: skip
    print("| arm | overrides | nominal success; gt_err | robust success | robust gt_err | "
          "trained |\n|---|---|---|---|---|---|")  # fmt: skip
    print("\n".join(lines))
    print("\nrobust success per clip, clips below 0.95 in any column:")
    print(f"| clip | {' | '.join(evals)} |")
    print("|---" * (len(evals) + 1) + "|")
    for c in clips:
        row = [evals[k]["clips"][c]["robust_success"] for k in evals]
        if min(row) < 0.95:
            print(f"| {c} | " + " | ".join(f"{v:.2f}" for v in row) + " |")
    for k, r in evals.items():
        ok = sum(v["robust_success"] >= 0.95 for v in r["clips"].values())
        print(f"{k}: {ok} of {len(clips)} clips >= 0.95")


if __name__ == "__main__":
    main()
