"""Release a finished expert run (e.g. an arm of benchmarks/expert_ab.py) in place of a
pipeline's expert for its clip, keeping the old release's logs beside the new ones.

    python scripts/release_expert_run.py CLIP RUN [--out results/accad31]

RUN's best checkpoint becomes OUT/experts/CLIP.pt (slim, as the pipeline releases); its
config, metrics and summary go to OUT/experts/CLIP/, the old release's logs to
OUT/experts/CLIP/warm_start/ (the run was warm-started from that release; a release continued
twice keeps the chain: warm_start/warm_start/ ...), and any
RUN/eval_seed<S>.json/.csv (`polymimic eval --trial-seed S --out RUN/eval_seed<S>`) to
OUT/experts/CLIP/eval_robust_seed<S>.*. The stage-1 row is dropped, so the next `polymimic
pipeline` into OUT evaluates the new expert; runs distilled from the old one are refused
(their recorded expert digests differ).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from polymimic.learn.pipeline import ROW_FILE, release_paths, release_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clip")
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, default=Path("results/accad31"))
    args = ap.parse_args()
    if not (args.run / "checkpoints" / "best.pt").is_file():
        raise SystemExit(f"{args.run}: no checkpoints/best.pt")
    _, logs = release_paths(args.out, args.clip, "expert")
    if logs.is_dir():  # the old release's logs, its own warm starts inside: a chain
        old = logs.rename(logs.with_name(f".{logs.name}_old"))
        logs.mkdir()
        old.rename(logs / "warm_start")
    print("released", release_run(args.run, args.out, args.clip, "expert"))
    for f in sorted(args.run.glob("eval_seed*.*")):
        shutil.copyfile(f, logs / f.name.replace("eval_seed", "eval_robust_seed"))
    (logs / ROW_FILE).unlink(missing_ok=True)


if __name__ == "__main__":
    main()
