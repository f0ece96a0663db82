"""How long the whole Table 1 pipeline takes on this machine: its schedule simulated with job
durations measured here (an estimate, not a timing of the pipeline itself).

- distillations and fine-tunes: the mean ``wall_s`` of the rows in ``--table`` (their budget is
  wall-clock minutes, so this is the machine-independent part);
- baselines: their sample budget over the per-lane rate of the 11 M baseline runs released in
  ``--rates`` (or the unfinished scratch runs of a runs folder); they trained with two lanes
  busy, as in the pipeline (:func:`lane_rate`); the long row is left out of the rate, since
  parts of it ran alone on both cores;
- experts: the shipped ones are reused (a fresh checkout trains none).

The schedule is :func:`polymimic.learn.pipeline.simulated_wall` of the plan that
``polymimic pipeline --jobs N`` runs, beside the plan order before the long baseline moved to the
front. The evaluations of finished rows (in the pipeline's own process) are left out.

    python benchmarks/pipeline_wall.py [--table results/table1_robust] [--seeds 3] [--jobs 2]
        [--rates results/table1_robust/runs]
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import statistics
import sys
from pathlib import Path

from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.learn.pipeline import PIPELINE_PRESETS, plan_jobs, simulated_wall


def row_walls(table: Path, stage: str) -> list[float]:
    return [
        json.loads(p.read_text())["wall_s"]
        for p in sorted((table / "runs").glob(f"{stage}_*/summary.json"))
    ]


def lane_rate(runs: Path, window: int = 100) -> tuple[float, list[str]]:
    """Samples/s of one lane: per scratch run under ``runs`` (released ``baseline_direct_ppo_seed*``
    logs, or a runs folder's ``seed*/scratch``), its fastest stretch of ``window`` iterations
    (wall including evaluations; the fastest, because these runs shared the machine with other
    work for parts of their history), then the mean over runs."""
    rates, used = [], []
    found = [
        *runs.glob("baseline_direct_ppo_seed*/metrics.csv"),
        *runs.glob("seed*/scratch/metrics.csv"),
    ]
    for metrics in sorted(found):
        with open(metrics) as f:
            rows = [(int(r["samples"]), float(r["wall_s"])) for r in csv.DictReader(f)]
        stretches = [
            (b[0] - a[0]) / (b[1] - a[1])
            for a, b in zip(rows[:-window], rows[window:], strict=True)
            if b[1] > a[1]
        ]
        if stretches:
            rates.append(max(stretches))
            used.append(f"{metrics.parent} ({rates[-1]:,.0f}/s)")
    if not rates:
        sys.exit(f"no scratch run of over {window} iterations under {runs}")
    return statistics.mean(rates), used


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--table", type=Path, default=Path("results/table1_robust"))
    ap.add_argument("--rates", type=Path, default=Path("results/table1_robust/runs"))
    ap.add_argument("--preset", default="robust")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    print(f"machine: {cpu_name()}, {platform.platform()}")
    print("command: python " + " ".join(sys.argv))
    pp = PIPELINE_PRESETS[args.preset]
    distill, finetune = row_walls(args.table, "stage2"), row_walls(args.table, "stage3")
    rate, used = lane_rate(args.rates)
    print(f"distillation: {statistics.mean(distill) / 60:.1f} min (mean of {len(distill)} rows)")
    print(f"fine-tune: {statistics.mean(finetune) / 60:.1f} min (mean of {len(finetune)} rows)")
    print(f"baseline lane rate: {rate:,.0f} samples/s from " + "; ".join(used))

    experts = {c: Path(f"{c}.pt") for c in pp.clips}
    seconds = {}
    for workers, label in ((1, "before: chain first, baselines last"), (args.jobs, "now")):
        jobs = plan_jobs(pp, experts, Path("runs"), args.seeds, workers=workers)
        for j in jobs:
            if j.kind == "scratch":  # the long one continues seed 0's run: its extra samples
                seconds[j.name] = j.cfg.max_samples - bool(j.continues) * pp.scratch.max_samples
                seconds[j.name] /= rate
            else:
                seconds[j.name] = statistics.mean(distill if j.kind == "distill" else finetune)
        wall = simulated_wall(jobs, seconds, args.jobs)
        print(f"{label:>36}: {wall / 3600:.2f} h with --jobs {args.jobs} ({len(jobs)} trainings)")
    lane = sum(seconds.values()) / args.jobs
    print(f"{'lower bound (all lanes busy)':>36}: {lane / 3600:.2f} h")


if __name__ == "__main__":
    main()
