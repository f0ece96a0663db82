"""Carry unfinished pipeline runs to a machine that only keeps what is committed.

    python scripts/stash_partial_runs.py RUNS_DIR STASH_DIR            # save
    python scripts/stash_partial_runs.py RUNS_DIR STASH_DIR --restore  # put them back

A run that has ``checkpoints/last.pt`` but no ``summary.json`` is copied into STASH_DIR (its
config, metrics, eval files and checkpoints, without TensorBoard events; ``best.pt`` as a slim
copy, which is all the release needs). ``--restore`` copies every stashed run back that the runs
folder does not already hold further along, and the pipeline then resumes it from ``last.pt``
exactly as on the machine that trained it. Finished runs need no stash: the pipeline resumes
from the released outputs (``table1_row.json`` beside each run's logs).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from polymimic.policy.checkpoint import load_checkpoint, slim_checkpoint


def _iteration(run: Path) -> int:
    last = run / "checkpoints" / "last.pt"
    return int(load_checkpoint(last)["iteration"]) if last.is_file() else -1


def stash(runs: Path, stash_dir: Path) -> list[Path]:
    saved = []
    for last in sorted(runs.rglob("checkpoints/last.pt")):
        run = last.parent.parent
        if (run / "summary.json").is_file():
            continue
        dst = stash_dir / run.relative_to(runs)
        if dst.exists():
            shutil.rmtree(dst)
        (dst / "checkpoints").mkdir(parents=True)
        for f in run.iterdir():
            if f.is_file():
                shutil.copy2(f, dst / f.name)
        shutil.copy2(last, dst / "checkpoints" / "last.pt")
        if (run / "checkpoints" / "best.pt").is_file():
            slim_checkpoint(run / "checkpoints" / "best.pt", dst / "checkpoints" / "best.pt")
        print(f"stashed {run} (iteration {_iteration(run)}) -> {dst}")
        saved.append(dst)
    return saved


def restore(runs: Path, stash_dir: Path) -> list[Path]:
    restored = []
    for last in sorted(stash_dir.rglob("checkpoints/last.pt")):
        src = last.parent.parent
        dst = runs / src.relative_to(stash_dir)
        if (dst / "summary.json").is_file() or _iteration(dst) >= _iteration(src):
            print(f"kept {dst}: it is as far as the stash or further")
            continue
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst)
        print(f"restored {dst} (iteration {_iteration(dst)})")
        restored.append(dst)
    return restored


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path)
    ap.add_argument("stash", type=Path)
    ap.add_argument("--restore", action="store_true")
    args = ap.parse_args()
    if args.restore:
        restore(args.runs, args.stash)
    else:
        stash(args.runs, args.stash)


if __name__ == "__main__":
    main()
