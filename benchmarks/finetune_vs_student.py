"""Does stage 3 end at least as good as its student? Each fine-tune's end-of-budget policy
(``checkpoints/<row>_end.pt``) against the distilled student it started from, on perturbed
trials of a seed that neither chose a checkpoint nor made Table 1 (both use trial seed 0).

    python benchmarks/finetune_vs_student.py [--table results/table1_robust] [--trials 32]
        [--trial-seed 1] [--out results/table1_robust/finetune_vs_student.md]

Prints and writes a markdown table: per pair, robust success and robust gt_err of both, and
the difference in trials.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint


def student_of(table: Path, row: str) -> Path:
    """The distilled student (stage 2 checkpoint) that the stage-3 row ``row`` started from."""
    return table / "checkpoints" / (row.replace("stage3_", "stage2_").replace("_ppo", "") + ".pt")


def pairs(table: Path) -> list[tuple[str, Path, Path]]:
    """(row, student, end of budget) for every stage-3 release with its end-of-budget copy."""
    out = []
    for end in sorted((table / "checkpoints").glob("stage3_*_end.pt")):
        row = end.name.removesuffix("_end.pt")
        student = student_of(table, row)
        if student.is_file():
            out.append((row, student, end))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--table", type=Path, default=Path("results/table1_robust"))
    ap.add_argument("--trials", type=int, default=32)
    ap.add_argument("--trial-seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    perturbed = PerturbedEvalConfig(trials=args.trials, seed=args.trial_seed)
    t0 = time.perf_counter()
    lines = [
        f"# Stage 3 at the end of its budget against its student: {args.trials} perturbed trials "
        f"per clip, trial seed {args.trial_seed}",
        "",
        f"`python benchmarks/finetune_vs_student.py --table {args.table} --trials {args.trials} "
        f"--trial-seed {args.trial_seed}` on {cpu_name()} ({platform.machine()}).",
        "",
        "| fine-tune | student: robust success; robust gt_err | end of budget: robust success; "
        "robust gt_err | end - student (trials) | nominal gt_err: student, end |",
        "|---|---|---|---|---|",
    ]
    for row, student, end in pairs(args.table):
        s = evaluate_checkpoint(student, perturbed=perturbed)
        e = evaluate_checkpoint(end, perturbed=perturbed)
        n = args.trials * len(s["clips"])
        diff = round((e["robust_success"] - s["robust_success"]) * n)
        lines.append(
            f"| {row} | {s['robust_success']:.3f}; {s['robust_gt_err']:.4f} | "
            f"{e['robust_success']:.3f}; {e['robust_gt_err']:.4f} | {diff:+d} of {n} | "
            f"{s['gt_err']:.4f}, {e['gt_err']:.4f} |"
        )
        print(lines[-1], flush=True)
    lines += ["", f"{time.perf_counter() - t0:.0f} s."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
