"""Issue 14: samples an ACCAD-31 expert needs from scratch, against the warm-started expert the
pipeline released (results/accad31/experts/CLIP/summary.json).

    python benchmarks/warm_vs_scratch.py CLIP [CLIP...] [--runs runs/warm_vs_scratch]
        [--minutes 20] [--threads 1]

Each CLIP trains with the `accad31` preset's expert settings (robust recipe, stop at nominal
success, gt_err <= 0.06 m and robust success 1 on 16 trials) but from a fresh network: its
observation normaliser learns, and no critic-only warm-up. It resumes a run of --runs. Prints one
line per clip: stop reason, samples and minutes to the stop, beside the warm start's; run two
clips as two processes with --threads 1 on two cores.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from polymimic.configs import merge
from polymimic.learn.pipeline import PIPELINE_PRESETS, release_paths
from polymimic.learn.train import PPOTrainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clips", nargs="+")
    ap.add_argument("--runs", default="runs/warm_vs_scratch")
    ap.add_argument("--released", default="results/accad31", help="the warm starts' releases")
    ap.add_argument("--minutes", type=float, default=20.0, help="budget per clip (preset: 20)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    base = PIPELINE_PRESETS["accad31"].expert
    print(f"machine: {platform.processor() or platform.machine()}, threads {args.threads}")
    for clip in args.clips:
        cfg = merge(
            base,
            {
                "clips": (clip,),
                "max_minutes": args.minutes,
                "threads": args.threads,
                "freeze_actor_normalizer": False,
                "ppo": {"critic_warmup_iterations": 0},
            },
        )
        run = Path(args.runs) / clip
        resume = (run / "checkpoints" / "last.pt").is_file()
        summary = PPOTrainer(None if resume else cfg, run, resume=resume, kind="expert").train()
        warm_logs = release_paths(Path(args.released), clip, "expert")[1] / "summary.json"
        warm = json.loads(warm_logs.read_text()) if warm_logs.is_file() else {}
        print(
            f"{clip}: scratch {summary['stop_reason']}, {summary['samples'] / 1e6:.2f} M samples, "
            f"{summary['wall_s'] / 60:.1f} min; warm start "
            f"{warm.get('stop_reason', '?')}, {warm.get('samples', float('nan')) / 1e6:.2f} M, "
            f"{warm.get('wall_s', float('nan')) / 60:.1f} min"
        )


if __name__ == "__main__":
    main()
