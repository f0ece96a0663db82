"""The released experts of a pipeline folder on trial seeds no training evaluation used, with
what each cost: one markdown row per expert, evaluations cached by the file's sha256.

    python benchmarks/expert_table.py results/accad81/experts [--trial-seeds 1 2] [--trials 16] \
        [--before results/accad31/unseen_takes/accad31_trial_seed1.json] [--out FILE.md]

Per expert (OUT/experts/<clip>.pt with its logs in <clip>/): samples and training wall time to
its stop (summary.json; for an expert continued from an earlier release, its ``warm_start/``
logs, the sum over the runs), why its last run stopped, the update's precision, its nominal
gt_err and robust success on ``--trials`` perturbed trials of each trial seed (the trainers
select on trial seed 0, which flatters them), and, with ``--before``, the warm start's robust
success on the same clip from a `polymimic track` json (what the expert started from). Run
from the data folder the experts were trained in (POLYMIMIC_DATA) so that their clip names
resolve.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
from pathlib import Path

from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _evaluate(ckpt: Path, clip: str, trials: int, seed: int, cache: dict) -> dict:
    key = f"{_sha256(ckpt)}:{trials}:{seed}"
    if key not in cache:
        perturbed = PerturbedEvalConfig(trials=trials, seed=seed)
        res = evaluate_checkpoint(ckpt, clips=[clip], perturbed=perturbed)
        row = res["clips"][clip]
        cache[key] = {k: row[k] for k in ("success", "gt_err", "robust_success")}
    return cache[key]


def _warm_start_chain(logs: Path) -> list[dict]:
    """The summaries of an expert's release and of the releases it was continued from
    (``warm_start/``, nested by scripts/release_expert_run.py), newest first."""
    chain = []
    while (logs / "summary.json").is_file():
        chain.append(json.loads((logs / "summary.json").read_text()))
        logs = logs / "warm_start"
    return chain


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experts", type=Path)
    ap.add_argument("--trial-seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--before", type=Path, help="a `polymimic track` json of the warm start")
    ap.add_argument("--out", type=Path, help="write the table here too")
    args = ap.parse_args()
    cache_file = args.experts / ".expert_table_cache.json"
    cache = json.loads(cache_file.read_text()) if cache_file.is_file() else {}
    before = {}
    if args.before:
        for c in json.loads(args.before.read_text())["clips"]:
            before[c["name"]] = c.get("eval", {}).get("robust_success")
    seeds = " | ".join(f"robust seed {s}" for s in args.trial_seeds)
    lines = [
        "| clip | warm start, robust | samples | wall s | stop | update | nominal gt_err | "
        f"{seeds} |",
        "|---" * (7 + len(args.trial_seeds)) + "|",
    ]
    totals = {"samples": 0, "wall": 0.0, "n": 0}
    for ckpt in sorted(args.experts.glob("*.pt")):
        clip, logs = ckpt.stem, ckpt.with_suffix("")
        chain = _warm_start_chain(logs)  # a continued expert: what its releases cost in all
        summary = chain[0]
        samples = sum(s["samples"] for s in chain)
        wall = sum(s["wall_s"] for s in chain)
        evals = [_evaluate(ckpt, clip, args.trials, s, cache) for s in args.trial_seeds]
        cache_file.write_text(json.dumps(cache, indent=1))
        start = before.get(clip)
        nominal = evals[0]
        lines.append(
            f"| {clip} | {'-' if start is None else f'{start:.2f}'} | "
            f"{samples / 1e6:.2f} M | {wall:.0f} | "
            f"{summary['stop_reason']}{f' ({len(chain)} runs)' if len(chain) > 1 else ''} | "
            f"{summary.get('update_precision', 'fp32')} | "
            f"{nominal['gt_err']:.3f}{'' if nominal['success'] else ' (falls)'} | "
            + " | ".join(f"{e['robust_success']:.2f}" for e in evals)
            + " |"
        )
        totals["samples"] += samples
        totals["wall"] += wall
        totals["n"] += 1
    head = (
        f"{totals['n']} experts, {totals['samples'] / 1e6:.2f} M samples, "
        f"{totals['wall'] / 3600:.2f} h of training (sum over experts); evaluated on "
        f"{cpu_name()} ({platform.machine()}), {args.trials} perturbed trials per trial seed"
    )
    text = head + "\n\n" + "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
