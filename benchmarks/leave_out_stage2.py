"""Issue 14: what moves the leave-out figure: the training seed, the student's size, the
teachers? The leave-out stage-2 distillation
(results/accad31_leave_out/runs/stage2_bc75_dagger25_seed0/config.json) with another seed,
actor and critic size or teachers, for a sample budget instead of its 40 minutes, then the
zero-shot evaluation of its best and last checkpoints on the held-out takes (16 perturbed
trials each, trial seed 0): the same measurement as
results/accad31_leave_out/stage2_continued_4.69M/ (seed 0, 512-256).

    python benchmarks/leave_out_stage2.py RUN_FOLDER [--seed 1] [--hidden 1024 512]
        [--iterations 573] [--threads 2] [--expert CLIP=CHECKPOINT ...]

Run from the checkout root (the config names results/accad31/experts/). ``--expert`` replaces
a clip's teacher (e.g. an older release of its expert). Resumes where RUN_FOLDER stopped;
writes RUN_FOLDER/heldout_best.json and heldout_last.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from _distill_variant import train, variant_config  # benchmarks/, the script's folder

from polymimic.dataset import expand_clips
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint, format_results, write_results

STAGE2 = Path("results/accad31_leave_out/runs/stage2_bc75_dagger25_seed0/config.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, nargs="+", help="actor and critic (default: 512 256)")
    ap.add_argument("--iterations", type=int, default=573, help="8,192 samples each")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--expert", action="append", default=[], metavar="CLIP=CHECKPOINT")
    args = ap.parse_args()
    run = Path(args.run)
    experts = dict(item.partition("=")[::2] for item in args.expert)
    training = set(expand_clips(("accad31_train",)))
    if unknown := sorted(set(experts) - training):
        ap.error(f"--expert: not a training clip: {', '.join(unknown)}")
    hidden = tuple(args.hidden) if args.hidden else None
    cfg = variant_config(STAGE2, args.iterations, args.threads, hidden, args.seed, experts)
    train(cfg, run, args.threads)
    for name in ("best", "last"):
        results = evaluate_checkpoint(
            run / "checkpoints" / f"{name}.pt",
            clips=list(expand_clips(("accad31_held_out",))),
            perturbed=PerturbedEvalConfig(trials=16, seed=0),
        )
        write_results(results, run / f"heldout_{name}")
        print(f"held-out, {name} checkpoint (iteration {results['iteration']}):")
        print(format_results(results))


if __name__ == "__main__":
    main()
