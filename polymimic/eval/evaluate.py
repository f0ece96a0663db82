"""The one evaluator shared by all stages (the paper's protocol, ProtoMotions' eval overrides).

One environment per clip, each from its clip's start, the policy's mean action, no early
termination, floor(duration / dt) control steps (the loop: :mod:`polymimic.eval.core`). Per
clip: mean gt_err over the steps, its max, and success (max <= 0.5 m). Overall success =
1 - failures.mean(); gt_err = mean over clips.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

from polymimic.env.factory import make_env
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.eval.core import run_trials, summarize
from polymimic.policy.loader import load_policy
from polymimic.utils import atomic_write


def evaluate_actor(actor, env_cfg: TrackingEnvConfig, clips: Sequence[str]) -> dict:
    """Evaluate an actor (``act(obs) -> mean, std``) on clips, one env per clip, with the env
    settings ``env_cfg`` (the trainers' periodic evaluation)."""
    clips = list(clips)
    env = make_env(env_cfg, clips, num_envs=len(clips), eval_mode=True)
    return summarize(run_trials(actor, env), clips)


def evaluate_policy(policy, clips: Sequence[str] | None = None) -> dict:
    """Evaluate a :class:`polymimic.policy.loader.Policy` on clips (default: its own) with the
    env settings it was trained with, on its backend."""
    clips = list(clips or policy.clips)
    return summarize(run_trials(policy.actor, policy.make_env(clips)), clips)


def evaluate_checkpoint(
    checkpoint: str | Path, clips: list[str] | None = None, backend: str | None = None
) -> dict:
    """The shared evaluation of a checkpoint. ``backend``: the physics to evaluate on ("cpu"
    or "warp"; default: the one it trained on), e.g. "cpu" for a CUDA-trained policy on a
    machine without a GPU."""
    policy = load_policy(checkpoint, backend=backend)
    results = evaluate_policy(policy, clips)
    results["checkpoint"] = str(checkpoint)
    results["kind"] = policy.kind
    results["iteration"] = int(policy.data.get("iteration", 0))
    results["samples"] = int(policy.data.get("samples", 0))
    return results


def format_results(results: dict) -> str:
    lines = [f"{'clip':<15} {'gt_err [m]':>10} {'max [m]':>8} {'success':>8}"]
    for name, c in results["clips"].items():
        ok = "yes" if c["success"] else "NO"
        lines.append(f"{name:<15} {c['gt_err']:>10.4f} {c['gt_err_max']:>8.3f} {ok:>8}")
    lines.append(f"{'all':<15} {results['gt_err']:>10.4f} {'':>8} {results['success']:>8.2f}")
    return "\n".join(lines)


def write_results(results: dict, out_prefix: str | Path) -> list[Path]:
    """``<prefix>.json`` and ``<prefix>.csv`` (one row per clip)."""
    out_prefix = Path(out_prefix)
    jpath = out_prefix.with_name(out_prefix.name + ".json")
    cpath = out_prefix.with_name(out_prefix.name + ".csv")
    atomic_write(jpath, lambda t: Path(t).write_text(json.dumps(results, indent=2)))

    def write_csv(t):
        with open(t, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["clip", "gt_err", "gt_err_max", "success"])
            for name, c in results["clips"].items():
                w.writerow(
                    [name, f"{c['gt_err']:.6f}", f"{c['gt_err_max']:.6f}", int(c["success"])]
                )

    atomic_write(cpath, write_csv)
    return [jpath, cpath]
