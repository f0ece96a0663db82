"""The one evaluator shared by all stages (the paper's protocol, ProtoMotions' eval overrides).

One environment per clip, each from its clip's start, the policy's mean action, no early
termination, floor(duration / dt) control steps (the loop: :mod:`polymimic.eval.core`). Per
clip: mean gt_err over the steps, its max, and success (max <= 0.5 m). Overall success =
1 - failures.mean(); gt_err = mean over clips.

With a :class:`~polymimic.eval.core.PerturbedEvalConfig` (``polymimic eval --trials N``), the
same policy is also run N times per clip under seeded perturbations, all trials in one batch;
the results gain the robust numbers of :func:`~polymimic.eval.core.summarize_trials` (per clip
and overall) beside the nominal ones, which stay exactly what they are without trials.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from pathlib import Path

from polymimic.configs import to_dict
from polymimic.env.factory import make_env
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.eval.core import (
    PerturbedEvalConfig,
    run_trials,
    set_up_trials,
    summarize,
    summarize_trials,
    trial_clip_ids,
)
from polymimic.policy.loader import load_policy
from polymimic.utils import atomic_write

ROBUST_KEYS = (
    "robust_success",
    "robust_gt_err",
    "failed_trials",
    "first_failure_s_mean",
    "first_failure_s_min",
)


def _evaluate(actor, build_env: Callable, clips: list[str], perturbed) -> dict:
    """The nominal evaluation of ``actor`` on ``clips`` and, with ``perturbed`` (a
    PerturbedEvalConfig), the perturbed one. ``build_env(num_envs, eval_clip_ids)``: an
    eval-mode env on ``clips``."""
    results = summarize(run_trials(actor, build_env(len(clips), None)), clips)
    if perturbed is None:
        return results
    env = build_env(len(clips) * perturbed.trials, trial_clip_ids(len(clips), perturbed.trials))
    set_up_trials(env, perturbed)
    robust = summarize_trials(run_trials(actor, env), clips)
    for name, c in robust.pop("clips").items():
        results["clips"][name].update(c)
    return {**results, **robust, "perturbed_eval": to_dict(perturbed)}


def evaluate_actor(
    actor, env_cfg: TrackingEnvConfig, clips: Sequence[str], trials: int = 0
) -> dict:
    """Evaluate an actor (``act(obs) -> mean, std``) on clips with the env settings
    ``env_cfg`` (the trainers' periodic evaluation); ``trials`` > 0 adds the perturbed
    evaluation with that many trials per clip and the evaluator's default perturbations."""
    clips = list(clips)

    def build(n, ids):
        return make_env(env_cfg, clips, num_envs=n, eval_mode=True, eval_clip_ids=ids)

    return _evaluate(actor, build, clips, PerturbedEvalConfig(trials=trials) if trials else None)


def evaluate_policy(
    policy, clips: Sequence[str] | None = None, perturbed: PerturbedEvalConfig | None = None
) -> dict:
    """Evaluate a :class:`polymimic.policy.loader.Policy` on clips (default: its own) with the
    env settings it was trained with, on its backend; ``perturbed``: also the perturbed
    evaluation."""
    clips = list(clips or policy.clips)

    def build(n, ids):
        return policy.make_env(clips, num_envs=n, eval_clip_ids=ids)

    return _evaluate(policy.actor, build, clips, perturbed)


def evaluate_checkpoint(
    checkpoint: str | Path,
    clips: list[str] | None = None,
    backend: str | None = None,
    perturbed: PerturbedEvalConfig | None = None,
) -> dict:
    """The shared evaluation of a checkpoint. ``backend``: the physics to evaluate on ("cpu"
    or "warp"; default: the one it trained on), e.g. "cpu" for a CUDA-trained policy on a
    machine without a GPU. ``perturbed``: also the perturbed evaluation."""
    policy = load_policy(checkpoint, backend=backend)
    results = evaluate_policy(policy, clips, perturbed)
    results["checkpoint"] = str(checkpoint)
    results["kind"] = policy.kind
    results["iteration"] = int(policy.data.get("iteration", 0))
    results["samples"] = int(policy.data.get("samples", 0))
    return results


def _robust_cells(r: dict) -> str:
    times = (r["first_failure_s_mean"], r["first_failure_s_min"])
    fail = "/".join("-" if v is None else f"{v:.2f}" for v in times)
    return f" {r['robust_success']:>7.2f} {r['robust_gt_err']:>13.4f} {fail:>22}"


def format_results(results: dict) -> str:
    """The printed table: per clip and overall, with the robust columns when trials ran."""
    robust = "perturbed_eval" in results
    head = f"{'clip':<15} {'gt_err [m]':>10} {'max [m]':>8} {'success':>8}"
    if robust:
        head += f" {'robust':>7} {'robust gt_err':>13} {'1st fail mean/min [s]':>22}"
    lines = [head]
    for name, c in results["clips"].items():
        ok = "yes" if c["success"] else "NO"
        line = f"{name:<15} {c['gt_err']:>10.4f} {c['gt_err_max']:>8.3f} {ok:>8}"
        lines.append(line + (_robust_cells(c) if robust else ""))
    last = f"{'all':<15} {results['gt_err']:>10.4f} {'':>8} {results['success']:>8.2f}"
    lines.append(last + (_robust_cells(results) if robust else ""))
    if robust:
        p = results["perturbed_eval"]
        lines.append(
            f"robust: {p['trials']} perturbed trials per clip (seed {p['seed']}, pushes "
            f"{'on' if p['pushes'] else 'off'}); success = share of trials with max <= 0.5 m"
        )
    return "\n".join(lines)


def write_results(results: dict, out_prefix: str | Path) -> list[Path]:
    """``<prefix>.json`` and ``<prefix>.csv`` (one row per clip; the robust columns with a
    perturbed evaluation)."""
    out_prefix = Path(out_prefix)
    jpath = out_prefix.with_name(out_prefix.name + ".json")
    cpath = out_prefix.with_name(out_prefix.name + ".csv")
    atomic_write(jpath, lambda t: Path(t).write_text(json.dumps(results, indent=2)))
    robust = ROBUST_KEYS if "perturbed_eval" in results else ()

    def cell(v) -> str:
        return "" if v is None else f"{v:.6f}" if isinstance(v, float) else str(v)

    def write_csv(t):
        with open(t, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["clip", "gt_err", "gt_err_max", "success", *robust])
            for name, c in results["clips"].items():
                w.writerow(
                    [name, f"{c['gt_err']:.6f}", f"{c['gt_err_max']:.6f}", int(c["success"])]
                    + [cell(c[k]) for k in robust]
                )

    atomic_write(cpath, write_csv)
    return [jpath, cpath]
