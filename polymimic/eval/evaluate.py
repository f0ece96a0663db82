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
from collections.abc import Sequence
from pathlib import Path

from polymimic.configs import to_dict
from polymimic.env.factory import make_env, make_library
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.eval.core import (
    PerturbedEvalConfig,
    TrialPlan,
    failed_trial_details,
    run_plan,
    summarize,
    summarize_trials,
)
from polymimic.policy.loader import load_policy
from polymimic.utils import atomic_write

MAX_FAILED_TRIALS_SHOWN = 3  # per clip in the printed table; the json lists every one
ROBUST_KEYS = (
    "robust_success",
    "robust_gt_err",
    "failed_trials",
    "first_failure_s_mean",
    "first_failure_s_min",
)


def _evaluate(
    actor, env_cfg: TrackingEnvConfig, clips: list[str], perturbed, grouped: bool = True
) -> dict:
    """The nominal evaluation of ``actor`` on ``clips`` in envs of settings ``env_cfg`` and,
    with ``perturbed`` (a PerturbedEvalConfig), the perturbed one. ``grouped``: envs grouped by
    their step counts (:func:`~polymimic.eval.core.run_plan`; the same results, fewer steps)."""
    library = make_library(env_cfg, clips)
    durations, dt = library.durations, env_cfg.sim.control_dt
    # Grouping pays on the cpu backend, whose step costs about its envs' physics; a warp sim
    # costs 0.2-2 s to build (sim/warp.py) and a GPU's step grows little with the batch, so
    # warp runs one batch. Spawn offsets (a grid by env index, jitter from the env's generator)
    # would differ between one env and groups of it, and so would the results: one batch too.
    offsets = env_cfg.spawn_spacing > 0 or env_cfg.spawn_jitter > 0
    grouped = grouped and env_cfg.backend == "cpu" and not offsets

    def run(plan: TrialPlan):
        def build(ids):
            return make_env(env_cfg, library, len(ids), eval_mode=True, eval_clip_ids=ids)

        return run_plan(actor, build, plan, grouped)

    results = summarize(run(TrialPlan.nominal(durations, dt)), clips)
    if perturbed is None:
        return results
    plan = TrialPlan.perturbed(durations, dt, perturbed)
    trials = run(plan)
    robust = summarize_trials(trials, clips)
    for name, c in robust.pop("clips").items():
        results["clips"][name].update(c, failed=[])
    for failure in failed_trial_details(plan, trials, dt):
        results["clips"][clips[failure.pop("clip_id")]]["failed"].append(failure)
    return {**results, **robust, "perturbed_eval": to_dict(perturbed)}


def evaluate_actor(
    actor, env_cfg: TrackingEnvConfig, clips: Sequence[str], trials: int = 0
) -> dict:
    """Evaluate an actor (``act(obs) -> mean, std``) on clips with the env settings
    ``env_cfg`` (the trainers' periodic evaluation); ``trials`` > 0 adds the perturbed
    evaluation with that many trials per clip and the evaluator's default perturbations."""
    perturbed = PerturbedEvalConfig(trials=trials) if trials else None
    return _evaluate(actor, env_cfg, list(clips), perturbed)


def evaluate_policy(
    policy,
    clips: Sequence[str] | None = None,
    perturbed: PerturbedEvalConfig | None = None,
    grouped: bool = True,
) -> dict:
    """Evaluate a :class:`polymimic.policy.loader.Policy` on clips (default: its own) with the
    env settings it was trained with, on its backend; ``perturbed``: also the perturbed
    evaluation; ``grouped``: False runs every evaluation as one batch (the same results, more
    steps; for benchmarks)."""
    clips = list(clips or policy.clips)
    return _evaluate(policy.actor, policy.env_config(), clips, perturbed, grouped)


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
        for name, c in results["clips"].items():
            for f in c.get("failed", [])[:MAX_FAILED_TRIALS_SHOWN]:
                dx, dy, dz = f["offset_m"]
                lines.append(
                    f"  {name} trial {f['trial']} failed at +{f['first_failure_s']:.2f} s (max "
                    f"{f['gt_err_max']:.2f} m): start {f['start_s']:.2f} s, yaw {f['yaw_deg']:.0f} "
                    f"deg, shift ({dx:+.2f}, {dy:+.2f}) m, lift {dz * 1000:+.1f} mm"
                )
            if len(c.get("failed", [])) > MAX_FAILED_TRIALS_SHOWN:
                lines.append(f"  {name}: {len(c['failed'])} failed trials in all (see the json)")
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
