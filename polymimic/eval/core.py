"""The one evaluation loop: `polymimic eval`, the trainers' evaluations, render and view run it.

The protocol (the paper's, ProtoMotions' eval overrides): an eval-mode TrackingEnv (no early
termination, every env starts its clip at t = 0, env i always tracks clip
``env.eval_clip_ids[i]``), the policy's mean action, and env i counts ``steps[i]`` control
steps, by default :func:`eval_steps` of its clip's duration. Per env (a *trial*): the mean of
gt_err over its steps and the max; a trial fails if the max exceeds 0.5 m (a diverged
simulation counts as infinite error).

Several envs may track one clip: trials are batched, and :func:`summarize` reduces them per
clip. An optional recorder sees every step's state (for videos and the viewer).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from polymimic.env.metrics import FAIL_THRESHOLD

Tensor = torch.Tensor

# Clip durations are float32 in the library: 229 frames / 30 fps / dt lands at 228.99999, so
# the quotient is rounded up by this many steps before flooring.
STEP_TOLERANCE = 1e-4


def eval_steps(duration_s, dt: float) -> Tensor:
    """Control steps of an evaluation of ``duration_s`` seconds (a number or a tensor):
    floor(duration / dt) in float64, up to :data:`STEP_TOLERANCE`."""
    return torch.floor(torch.as_tensor(duration_s).double() / dt + STEP_TOLERANCE).long()


def clip_steps(env) -> Tensor:
    """(N,) control steps of each env of an eval-mode env: its clip's duration."""
    durations = env.library.durations.to(env.device)[env.eval_clip_ids]
    return eval_steps(durations, env.dt)


@dataclass
class StepFrame:
    """What a recorder sees: the state after control step ``step`` (0: the start state).

    Rows of envs whose episode ended at this step (``in_episode`` False) hold the state of the
    env after its automatic reset, not of the episode; their ``gt_err`` is still the step's.
    """

    step: int
    times: Tensor  # (N,) s, each env's clip time
    sim_qpos: Tensor  # (N, 76) float64 simulated qpos, spawn offset removed (reference frame)
    ref_qpos: Tensor  # (N, 76) float64 reference qpos at ``times``
    gt_err: Tensor  # (N,) m (inf where the simulation diverged)
    in_episode: Tensor  # (N,) bool
    diverged: Tensor  # (N,) bool


Recorder = Callable[[StepFrame], None]


@dataclass
class Trials:
    """Per-env results of :func:`run_trials`, on the CPU."""

    clip_ids: Tensor  # (N,) long, the clip of each trial
    steps: Tensor  # (N,) long, control steps counted
    gt_err: Tensor  # (N,) float64 m, mean over the steps
    gt_err_max: Tensor  # (N,) float64 m

    @property
    def failed(self) -> Tensor:
        return self.gt_err_max > FAIL_THRESHOLD


def _sim_qpos(env) -> Tensor:
    q = env.sim.qpos.detach().double().clone()
    q[:, :3] -= env.spawn_offset.double()
    return q


def _frame(env, step: int, gt_err: Tensor, in_episode: Tensor, diverged: Tensor) -> StepFrame:
    ref = env.library.state(env.clip_ids, env.times)
    return StepFrame(
        step,
        env.times.clone(),
        _sim_qpos(env),
        ref.qpos.detach().double(),
        gt_err,
        in_episode,
        diverged,
    )


@torch.inference_mode()
def run_trials(actor, env, steps: Tensor | None = None, recorder: Recorder | None = None) -> Trials:
    """Run ``actor`` (``act(obs) -> mean, std``) on every env of the eval-mode ``env`` from its
    reset; env i counts ``steps[i]`` control steps (default :func:`clip_steps`)."""
    if not env.eval_mode:
        raise ValueError("run_trials needs an eval-mode env")
    actor = _on_device(actor, env.device)
    steps = clip_steps(env) if steps is None else torch.as_tensor(steps).to(env.device).long()
    n = env.num_envs
    obs = env.reset()
    if recorder is not None:
        none = torch.zeros(n, dtype=torch.bool, device=env.device)
        recorder(_frame(env, 0, env.gt_err(), ~none, none))
    err_sum = torch.zeros(n, dtype=torch.float64, device=env.device)
    err_max = torch.zeros(n, dtype=torch.float64, device=env.device)
    for step in range(int(steps.max())):
        mean, _ = actor.act(obs)
        obs, _, terminated, truncated, info = env.step(mean)
        gt = info["gt_err"].double()
        if recorder is not None:
            recorder(_frame(env, step + 1, gt, ~(terminated | truncated), info["diverged"]))
        gt = torch.where(torch.isnan(gt), torch.inf, gt)  # a diverged simulation is a failure
        active = step < steps
        err_sum += torch.where(active, gt, 0.0)
        err_max = torch.where(active, torch.maximum(err_max, gt), err_max)
    # the results on the host: one transfer
    return Trials(
        env.eval_clip_ids.cpu(),
        steps.cpu(),
        (err_sum / steps.clamp_min(1)).cpu(),
        err_max.cpu(),
    )


def summarize(trials: Trials, clip_names: Sequence[str]) -> dict:
    """Per clip (over its trials): ``gt_err`` the mean of the trials' means, ``gt_err_max``
    their max, ``success`` no trial failed, ``steps``; overall ``success`` = 1 - the share of
    clips failed, ``gt_err`` the mean over clips, ``failed_clips``."""
    rows = [(trials.clip_ids == i).nonzero().flatten() for i in range(len(clip_names))]
    missing = [name for name, r in zip(clip_names, rows, strict=True) if r.numel() == 0]
    if missing:
        raise ValueError(f"no trial of clip(s) {missing}")
    gt_err = torch.stack([trials.gt_err[r].mean() for r in rows])
    gt_max = torch.stack([trials.gt_err_max[r].max() for r in rows])
    steps = torch.stack([trials.steps[r].max() for r in rows])
    failed = gt_max > FAIL_THRESHOLD
    per_clip = {
        name: {
            "gt_err": float(gt_err[i]),
            "gt_err_max": float(gt_max[i]),
            "success": bool(not failed[i]),
            "steps": int(steps[i]),
        }
        for i, name in enumerate(clip_names)
    }
    return {
        "success": float(1.0 - failed.double().mean()),
        "gt_err": float(gt_err.mean()),
        "failed_clips": [name for i, name in enumerate(clip_names) if failed[i]],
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
