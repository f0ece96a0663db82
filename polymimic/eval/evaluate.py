"""The one evaluator shared by all stages (the paper's protocol, ProtoMotions' eval overrides).

One environment per clip, each from its clip's start, the policy's mean action, no early
termination, floor(duration / dt) control steps. Per clip: mean gt_err over the steps, its max,
and success (max <= 0.5 m). Overall success = 1 - failures.mean(); gt_err = mean over clips.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
from pathlib import Path

import torch

from polymimic import humanoid
from polymimic.env.metrics import FAIL_THRESHOLD
from polymimic.utils import atomic_write


@torch.inference_mode()
def evaluate_actor(actor, cfg, clips: list[str] | None = None) -> dict:
    """Evaluate an actor (``act(obs) -> mean, std``) on clips with the env settings of cfg."""
    from polymimic.learn.train import make_env

    cfg = copy.deepcopy(cfg)
    if clips:
        cfg.clips = tuple(clips)
    env = make_env(cfg, num_envs=len(cfg.clips), eval_mode=True)
    actor = _on_device(actor, env.device)
    durations = env.library.durations.to(env.device)
    # float32 durations: 229 frames / 30 fps / dt lands at 228.99999, so round before flooring
    steps = torch.floor(durations.double() / env.dt + 1e-4).long()
    obs = env.reset()
    n = len(cfg.clips)
    err_sum = torch.zeros(n, dtype=torch.float64, device=env.device)
    err_max = torch.zeros(n, dtype=torch.float64, device=env.device)
    for step in range(int(steps.max())):
        mean, _ = actor.act(obs)
        obs, _, _, _, info = env.step(mean)
        gt = info["gt_err"].double()
        gt = torch.where(torch.isnan(gt), torch.inf, gt)  # a diverged simulation is a failure
        active = step < steps
        err_sum += torch.where(active, gt, 0.0)
        err_max = torch.where(active, torch.maximum(err_max, gt), err_max)
    gt_err = (err_sum / steps.clamp_min(1)).cpu()  # the summary on the host: one transfer
    err_max, steps = err_max.cpu(), steps.cpu()
    failed = err_max > FAIL_THRESHOLD
    per_clip = {
        name: {
            "gt_err": float(gt_err[i]),
            "gt_err_max": float(err_max[i]),
            "success": bool(not failed[i]),
            "steps": int(steps[i]),
        }
        for i, name in enumerate(cfg.clips)
    }
    return {
        "success": float(1.0 - failed.double().mean()),
        "gt_err": float(gt_err.mean()),
        "failed_clips": [c for i, c in enumerate(cfg.clips) if failed[i]],
        "clips": per_clip,
    }


def _on_device(actor, device: torch.device):
    """actor itself if it is not a module or already on ``device``, else a copy moved there
    (the caller's actor, e.g. a CPU checkpoint's, stays where it is)."""
    if not isinstance(actor, torch.nn.Module):
        return actor
    tensors = [*actor.parameters(), *actor.buffers()]
    if not tensors or all(t.device == device for t in tensors):
        return actor
    with torch.inference_mode(False):  # ordinary (not inference) tensors for the copy
        return copy.deepcopy(actor).to(device)


def load_actor(checkpoint: str | Path):
    """The actor of a checkpoint, after checking its layout against this code's environment."""
    from polymimic.env.observations import obs_layout
    from polymimic.errors import UserError
    from polymimic.learn.config import config_from_dict
    from polymimic.learn.train import build_actor
    from polymimic.policy.checkpoint import load_checkpoint, summarize_layout

    data = load_checkpoint(checkpoint)
    cfg = config_from_dict(data["config"])
    expected = obs_layout(cfg.env.num_future)
    if data["obs_layout"] != expected:
        raise UserError(
            f"{checkpoint}: observation layout differs from this environment's "
            f"(checkpoint {summarize_layout(data['obs_layout'])}, env {summarize_layout(expected)})"
        )
    actor = build_actor(cfg, int(expected["obs_dim"]), humanoid.NUM_DOF)
    actor.load_state_dict(data["actor"])
    actor.eval()
    return actor, cfg, data


def evaluate_checkpoint(
    checkpoint: str | Path, clips: list[str] | None = None, backend: str | None = None
) -> dict:
    """The shared evaluation of a checkpoint. ``backend``: the physics to evaluate on ("cpu"
    or "warp"; default: the one it trained on), e.g. "cpu" for a CUDA-trained policy on a
    machine without a GPU."""
    actor, cfg, data = load_actor(checkpoint)
    if backend is not None and backend != cfg.env.backend:
        cfg = dataclasses.replace(
            cfg, env=dataclasses.replace(cfg.env, backend=backend, device=None)
        )
    results = evaluate_actor(actor, cfg, clips)
    results["checkpoint"] = str(checkpoint)
    results["kind"] = data.get("kind", "")
    results["iteration"] = int(data.get("iteration", 0))
    results["samples"] = int(data.get("samples", 0))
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
