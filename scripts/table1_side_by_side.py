"""The old Table 1 and the new one side by side, nominal and robust, as a markdown table.

- old: ``results/table1.json`` (preset cpu, one seed, one nominal rollout per clip) and
  ``results/table1_old_robust.json`` (the same policies on 16 perturbed trials per clip, trial
  seed 0);
- new: ``results/table1_robust/table1.json`` (preset robust, every seed; robust = its
  ``eval_trials`` perturbed trials per clip, trial seed 0), mean +- std over seeds, and the clips
  whose robust success (mean over seeds) is below 1.0.

    python scripts/table1_side_by_side.py [--old results/table1.json]
        [--old-robust results/table1_old_robust.json] [--new results/table1_robust/table1.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def mean_std(values: list[float], digits: int) -> str:
    if not values:
        return ""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} +- {statistics.stdev(values):.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, default=Path("results/table1.json"))
    ap.add_argument("--old-robust", type=Path, default=Path("results/table1_old_robust.json"))
    ap.add_argument("--new", type=Path, default=Path("results/table1_robust/table1.json"))
    args = ap.parse_args()
    old = json.loads(args.old.read_text())["rows"]
    old_robust = json.loads(args.old_robust.read_text())
    new = json.loads(args.new.read_text())["rows"]

    print(
        "| row | old: nominal success; gt_err (1 seed) | old: robust (16 trials) "
        "| new: nominal success; gt_err | new: robust | seeds | new: clips below 1.0 robust |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in dict.fromkeys([*new, *old]):
        runs = new.get(name, [])
        o = (old.get(name) or [None])[0]  # the old table had no 33 M row
        o_robust = old_robust.get(name) or {}
        old_cells = (
            f"{o['success']:.2f}; {o['gt_err']:.4f}" if o else "",
            f"{o_robust['robust_success']:.3f}" if o_robust else "",
        )
        below = {}
        for clip in runs[0].get("clips_robust", {}) if runs else ():
            share = statistics.mean(r["clips_robust"][clip] for r in runs)
            if share < 1.0:
                below[clip] = share
        new_cells = (
            (
                f"{mean_std([r['success'] for r in runs], 2)}; "
                f"{mean_std([r['gt_err'] for r in runs], 4)}"
            )
            if runs
            else "",
            mean_std([r["robust_success"] for r in runs if "robust_success" in r], 3),
            ",".join(str(r.get("seed", 0)) for r in runs),
            ", ".join(f"{c} {s:.3f}" for c, s in below.items()) or ("none" if runs else ""),
        )
        print(f"| {name} | " + " | ".join([*old_cells, *new_cells]) + " |")


if __name__ == "__main__":
    main()
