"""The one evaluation loop: `polymimic eval`, the trainers' evaluations, render and view run it.

The protocol (the paper's, ProtoMotions' eval overrides): an eval-mode TrackingEnv (no early
termination, every env starts its clip at t = 0, env i always tracks clip
``env.eval_clip_ids[i]``), the policy's mean action, and env i counts ``steps[i]`` control
steps, by default :func:`eval_steps` of its clip's duration. Per env (a *trial*): the mean of
gt_err over its steps and the max; a trial fails if the max exceeds 0.5 m (a diverged
simulation counts as infinite error).

Several envs may track one clip: trials are batched, and :func:`summarize` reduces them per
clip. An optional recorder sees every step's state (for videos and the viewer).

Clips of very different lengths: an evaluation (a :class:`TrialPlan`) runs in groups of envs of
similar step counts (:func:`length_groups`), one eval-mode env each, and a group stops stepping
at its own longest count (:func:`run_plan`); the actor still sees every env in one batch, so the
results are bitwise those of one env of all rows (:func:`run_groups` says why that matters).

The perturbed evaluation (:class:`PerturbedEvalConfig`, ``polymimic eval --trials N``) runs each
clip N times in one batch: trial k of every clip is perturbed from its own seed (the run's seed
and k), so a trial's perturbation depends neither on the other clips nor on N. Even trials start
at the clip's first frame, odd ones (for ``random_start_share`` 0.5) at a random control step;
each counts its steps to the clip's end. :func:`summarize_trials` reports per clip the robust
success (the share of trials whose max gt_err stays <= 0.5 m), the mean gt_err over trials and
the time of the first failure of the trials that failed.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from polymimic.configs import Config, param
from polymimic.env import perturb as P
from polymimic.env.metrics import FAIL_THRESHOLD
from polymimic.env.tracking import torch_threads

Tensor = torch.Tensor

# Clip durations are float32 in the library: 229 frames / 30 fps / dt lands at 228.99999, so
# the quotient is rounded up by this many steps before flooring.
STEP_TOLERANCE = 1e-4


def eval_steps(duration_s, dt: float) -> Tensor:
    """Control steps of an evaluation of ``duration_s`` seconds (a number or a tensor):
    floor(duration / dt) in float64, up to :data:`STEP_TOLERANCE`."""
    return torch.floor(torch.as_tensor(duration_s).double() / dt + STEP_TOLERANCE).long()


def clip_steps(env) -> Tensor:
    """(N,) control steps of each env of an eval-mode env: from its start to its clip's end."""
    durations = env.library.durations.to(env.device)[env.eval_clip_ids]
    return eval_steps(durations, env.dt) - env.eval_start_steps


# The evaluator's perturbations: a real user's data and simulator, not an adversary. Any heading
# and an xy shift (physically nothing on flat ground), a clip up to 1 cm too high or too low,
# and a start state a few degrees and a fraction of a rad/s off the reference.
EVAL_PERTURBATION = P.PerturbationConfig(
    yaw_deg=180.0,
    xy_offset_m=1.0,
    height_offset_m=0.01,
    joint_noise_rad=0.05,
    joint_vel_noise=0.5,
    push_interval_s=2.0,  # only with pushes=True
    push_velocity_mps=0.5,
)


@dataclass(frozen=True)
class PerturbedEvalConfig(Config):
    """The perturbed evaluation: every clip ``trials`` times, trial k perturbed from the seed
    (``seed``, k) with magnitudes ``perturb`` (its limits are the evaluator's)."""

    trials: int = param(16, "perturbed trials per clip", ge=1)
    seed: int = param(0, "seed of the trials' perturbations", ge=0)
    pushes: bool = param(False, "push the trials (perturb.push_interval_s, push_velocity_mps)")
    random_start_share: float = param(0.5, "share of trials from a random start", ge=0, le=1)
    start_window: float = param(
        0.5, "random starts are uniform in the first this share of the clip", gt=0, le=1
    )
    perturb: P.PerturbationConfig = param(factory=lambda: EVAL_PERTURBATION)

    @property
    def magnitudes(self) -> P.PerturbationConfig:
        """``perturb``, without its pushes unless ``pushes``."""
        if self.pushes:
            return self.perturb
        return dataclasses.replace(self.perturb, push_interval_s=0.0, push_velocity_mps=0.0)


def trial_seed(seed: int, trial: int) -> int:
    """The seed of trial ``trial`` of an evaluation seeded ``seed``."""
    return int(np.random.SeedSequence([seed, trial]).generate_state(1)[0])


def trial_clip_ids(num_clips: int, trials: int) -> Tensor:
    """(num_clips * trials,) clip of each env of a perturbed evaluation: clip-major."""
    return torch.arange(num_clips).repeat_interleave(trials)


def trial_starts(
    clip_ids: Tensor, durations: Tensor, dt: float, cfg: PerturbedEvalConfig
) -> tuple[Tensor, P.Perturbation]:
    """(N,) start step and the perturbation rows of the envs tracking clips ``clip_ids`` (of a
    library whose clips last ``durations`` s) in a perturbed evaluation: the j-th env of a clip
    is trial j of it."""
    ids, full = clip_ids.cpu(), eval_steps(durations.cpu(), dt)  # (C,) steps from the first frame
    trial = torch.zeros_like(ids)
    for c in ids.unique().tolist():
        rows = (ids == c).nonzero().flatten()
        trial[rows] = torch.arange(len(rows))
    count = int(trial.max()) + 1
    share = cfg.random_start_share
    where, parts = [], []
    for k in range(count):
        g = torch.Generator().manual_seed(trial_seed(cfg.seed, k))
        u = float(torch.rand(1, generator=g, dtype=torch.float64))  # its start in the window
        random_start = math.floor((k + 1) * share) > math.floor(k * share)
        where.append(u * cfg.start_window if random_start else 0.0)
        parts.append(P.sample(cfg.magnitudes, 1, g, int(full.max()), dt))
    frac = torch.tensor(where, dtype=torch.float64)[trial]
    steps = full[ids]
    start = torch.minimum(torch.floor(frac * steps).long(), steps - 1)
    return start, P.Perturbation.cat(parts).rows(trial)


def set_up_trials(env, cfg: PerturbedEvalConfig) -> None:
    """Give every env of the eval-mode ``env`` its trial's start and perturbation
    (:func:`trial_starts`)."""
    env.set_trials(*trial_starts(env.eval_clip_ids, env.library.durations, env.dt, cfg))


@dataclass
class TrialPlan:
    """What each env of an evaluation runs: env i tracks clip ``clip_ids[i]`` from control step
    ``start_steps[i]`` with row i of ``perturbation`` (None: none) and counts ``steps[i]``."""

    clip_ids: Tensor  # (N,) long
    start_steps: Tensor  # (N,) long
    steps: Tensor  # (N,) long
    perturbation: P.Perturbation | None = None

    @classmethod
    def nominal(cls, durations: Tensor, dt: float) -> TrialPlan:
        """One env per clip (of a library whose clips last ``durations`` s), from its start."""
        ids = torch.arange(len(durations))
        return cls(ids, torch.zeros_like(ids), eval_steps(durations.cpu(), dt))

    @classmethod
    def perturbed(cls, durations: Tensor, dt: float, cfg: PerturbedEvalConfig) -> TrialPlan:
        """``cfg.trials`` perturbed trials of every clip (:func:`trial_starts`), clip-major."""
        ids = trial_clip_ids(len(durations), cfg.trials)
        start, perturbation = trial_starts(ids, durations, dt, cfg)
        return cls(ids, start, eval_steps(durations.cpu(), dt)[ids] - start, perturbation)


# What a group of envs costs per control step beyond its envs' physics, in env-steps: env.step's
# fixed tensor and Python work against its cost per env (cpu backend, one thread, 2026-12-15:
# 1.0 ms fixed, 0.4 ms per env at 1/60 s x 2; 2.2 and 0.6 ms at 1/120 s x 4). It only decides
# the grouping, never a result.
GROUP_OVERHEAD_ENVS = 4.0


def length_groups(steps: Tensor, overhead: float = GROUP_OVERHEAD_ENVS) -> list[Tensor]:
    """The envs of an evaluation (env i counts ``steps[i]`` control steps) in groups that each
    step only to their own longest count: sorted by steps (ties by index), cut into the runs
    that minimise the sum over groups of longest count x (envs + ``overhead``). Each group's
    indices ascending, groups by ascending steps; a function of ``steps`` alone."""
    order = torch.sort(steps.cpu().long(), stable=True).indices
    s = steps.cpu().long()[order].numpy()
    ends = np.flatnonzero(np.append(s[1:] != s[:-1], True)) + 1  # cuts only between counts
    cuts = np.concatenate([[0], ends])
    cost = np.zeros(len(cuts))  # cost[b]: the best grouping of the envs before cuts[b]
    prev = np.zeros(len(cuts), dtype=np.int64)
    for b in range(1, len(cuts)):
        options = cost[:b] + s[cuts[b] - 1] * (cuts[b] - cuts[:b] + overhead)
        prev[b] = int(np.argmin(options))
        cost[b] = options[prev[b]]
    groups, b = [], len(cuts) - 1
    while b > 0:
        groups.append(torch.sort(order[cuts[prev[b]] : cuts[b]]).values)
        b = int(prev[b])
    return groups[::-1]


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
    first_failure_s: Tensor  # (N,) float64 s from the start to the first step > 0.5 m (nan: none)

    @property
    def failed(self) -> Tensor:
        return self.gt_err_max > FAIL_THRESHOLD


def _sim_qpos(env) -> Tensor:
    q = env.sim.qpos.detach().double().clone()
    q[:, :3] -= env.spawn_offset.double()
    return q


def _frame(env, step: int, gt_err: Tensor, in_episode: Tensor, diverged: Tensor) -> StepFrame:
    ref = env.reference_state()
    return StepFrame(
        step,
        env.times.clone(),
        _sim_qpos(env),
        ref.qpos.detach().double(),
        gt_err,
        in_episode,
        diverged,
    )


def run_trials(actor, env, steps: Tensor | None = None, recorder: Recorder | None = None) -> Trials:
    """Run ``actor`` (``act(obs) -> mean, std``) on every env of the eval-mode ``env`` from its
    reset; env i counts ``steps[i]`` control steps (default :func:`clip_steps`)."""
    steps = clip_steps(env) if steps is None else steps
    return run_groups(actor, [env], [torch.arange(env.num_envs)], steps, recorder)


def run_plan(
    actor, build_env: Callable, plan: TrialPlan, grouped: bool = True,
    overhead: float = GROUP_OVERHEAD_ENVS,
) -> Trials:  # fmt: skip
    """Run ``plan`` with ``actor``; ``build_env(clip_ids)``: an eval-mode env of
    ``len(clip_ids)`` envs tracking those clips. ``grouped``: one env per group of
    :func:`length_groups`, else one env of every row; the results are the same, bitwise."""
    n = len(plan.clip_ids)
    groups = length_groups(plan.steps, overhead) if grouped else [torch.arange(n)]
    envs = []
    for rows in groups:
        env = build_env(plan.clip_ids[rows])
        perturbation = None if plan.perturbation is None else plan.perturbation.rows(rows)
        env.set_trials(plan.start_steps[rows], perturbation)
        envs.append(env)
    return run_groups(actor, envs, groups, plan.steps)


@torch.inference_mode()
def run_groups(
    actor, envs: Sequence, rows: Sequence[Tensor], steps, recorder: Recorder | None = None
) -> Trials:
    """The one evaluation loop: the eval-mode ``envs[g]`` runs the evaluation's envs
    ``rows[g]`` (together a partition of its N envs) from their reset, env i counts ``steps[i]``
    control steps, and each group stops at its own longest count.

    The actor sees all N observations in one batch at every step, in the evaluation's order
    (rows of stopped groups hold their last observation): a float32 matmul's rounding depends
    on the batch's row count (the BLAS picks kernels by shape, and for ~16-128 rows by thread
    count too; the walk expert scores 0.0542 in a batch of 1, 0.0528 in one of 2), not on the
    other rows' values, and the physics of an env does not depend on its batch. So a row's
    results are bitwise those of one env of N rows; the actor runs on one torch thread so that
    they do not depend on the machine either.
    """
    if not all(env.eval_mode for env in envs):
        raise ValueError("run_trials needs eval-mode envs")
    if recorder is not None and len(envs) != 1:
        raise ValueError("a recorder watches one env")
    device = envs[0].device
    actor = _on_device(actor, device)
    rows = [torch.as_tensor(r, device=device).long() for r in rows]
    steps = torch.as_tensor(steps).to(device).long()
    n = len(steps)
    clip_ids = torch.zeros(n, dtype=torch.long, device=device)
    obs = None
    for env, r in zip(envs, rows, strict=True):
        first = env.reset()
        obs = first.new_zeros(n, first.shape[1]) if obs is None else obs
        obs[r], clip_ids[r] = first, env.eval_clip_ids
    if recorder is not None:
        none = torch.zeros(n, dtype=torch.bool, device=device)
        recorder(_frame(envs[0], 0, envs[0].gt_err(), ~none, none))
    ends = [int(steps[r].max()) for r in rows]
    err_sum = torch.zeros(n, dtype=torch.float64, device=device)
    err_max = torch.zeros(n, dtype=torch.float64, device=device)
    first_failure = torch.full((n,), -1, dtype=torch.long, device=device)
    for step in range(max(ends)):
        with torch_threads(1):
            mean, _ = actor.act(obs)
        gt = torch.zeros(n, dtype=torch.float64, device=device)
        for env, r, end in zip(envs, rows, ends, strict=True):
            if step >= end:
                continue
            obs[r], _, terminated, truncated, info = env.step(mean[r])
            gt[r] = info["gt_err"].double()
            if recorder is not None:
                recorder(_frame(env, step + 1, gt, ~(terminated | truncated), info["diverged"]))
        gt = torch.where(torch.isnan(gt), torch.inf, gt)  # a diverged simulation is a failure
        active = step < steps
        err_sum += torch.where(active, gt, 0.0)
        err_max = torch.where(active, torch.maximum(err_max, gt), err_max)
        fails_now = active & (gt > FAIL_THRESHOLD) & (first_failure < 0)
        first_failure = torch.where(fails_now, step + 1, first_failure)
    failure_s = torch.where(first_failure > 0, first_failure.double() * envs[0].dt, math.nan)
    # the results on the host: one transfer
    return Trials(
        clip_ids.cpu(),
        steps.cpu(),
        (err_sum / steps.clamp_min(1)).cpu(),
        err_max.cpu(),
        failure_s.cpu(),
    )


def summarize(trials: Trials, clip_names: Sequence[str]) -> dict:
    """Per clip (over its trials): ``gt_err`` the mean of the trials' means, ``gt_err_max``
    their max, ``success`` no trial failed, ``steps``, ``first_failure_s`` the earliest step
    over 0.5 m from the start (None: none); overall ``success`` = 1 - the share of
    clips failed, ``gt_err`` the mean over clips, ``failed_clips``."""
    rows = _rows_of_clips(trials, clip_names)
    gt_err = torch.stack([trials.gt_err[r].mean() for r in rows])
    gt_max = torch.stack([trials.gt_err_max[r].max() for r in rows])
    steps = torch.stack([trials.steps[r].max() for r in rows])
    first = torch.stack(
        [torch.nan_to_num(trials.first_failure_s[r], nan=math.inf).min() for r in rows]
    )
    failed = gt_max > FAIL_THRESHOLD
    per_clip = {
        name: {
            "gt_err": float(gt_err[i]),
            "gt_err_max": float(gt_max[i]),
            "success": bool(not failed[i]),
            "steps": int(steps[i]),
            "first_failure_s": round(float(first[i]), 4) if failed[i] else None,
        }
        for i, name in enumerate(clip_names)
    }
    return {
        "success": float(1.0 - failed.double().mean()),
        "gt_err": float(gt_err.mean()),
        "failed_clips": [name for i, name in enumerate(clip_names) if failed[i]],
        "clips": per_clip,
    }


def summarize_trials(trials: Trials, clip_names: Sequence[str]) -> dict:
    """The perturbed evaluation's numbers, per clip and overall: ``robust_success`` (the share
    of trials with max gt_err <= 0.5 m), ``robust_gt_err`` (the mean of the trials' means; over
    clips: their mean), ``failed_trials``, ``first_failure_s_mean``/``_min`` (of the failed
    trials; None if none failed)."""

    def first_failure(t: Tensor) -> dict:
        t = t[~torch.isnan(t)]
        return {
            "first_failure_s_mean": float(t.mean()) if t.numel() else None,
            "first_failure_s_min": float(t.min()) if t.numel() else None,
        }

    failed = trials.failed
    per_clip = {
        name: {
            "robust_success": float(1.0 - failed[r].double().mean()),
            "robust_gt_err": float(trials.gt_err[r].mean()),
            "trials": int(r.numel()),
            "failed_trials": int(failed[r].sum()),
            **first_failure(trials.first_failure_s[r]),
        }
        for name, r in zip(clip_names, _rows_of_clips(trials, clip_names), strict=True)
    }
    return {
        "robust_success": float(1.0 - failed.double().mean()),
        "robust_gt_err": float(np.mean([c["robust_gt_err"] for c in per_clip.values()])),
        "failed_trials": int(failed.sum()),
        **first_failure(trials.first_failure_s),
        "clips": per_clip,
    }


def failed_trial_details(plan: TrialPlan, trials: Trials, dt: float) -> list[dict]:
    """Each failed trial of a perturbed evaluation (``plan``: :meth:`TrialPlan.perturbed`,
    clip-major): its clip id, its index among the clip's trials (the same trial again with the
    same ``--trials`` and ``--trial-seed``), its start in the clip, its yaw, xy shift and lift,
    and when and how badly it failed."""
    out, p = [], plan.perturbation
    for i in trials.failed.nonzero().flatten().tolist():
        c = int(plan.clip_ids[i])
        first_row = int((plan.clip_ids == c).nonzero()[0])
        out.append(
            {
                "clip_id": c,
                "trial": i - first_row,
                "start_s": round(float(plan.start_steps[i]) * dt, 4),
                "yaw_deg": round(math.degrees(float(p.yaw[i])), 2),
                "offset_m": [round(float(v), 4) for v in p.offset[i]],
                "first_failure_s": round(float(trials.first_failure_s[i]), 4),
                "gt_err_max": round(float(trials.gt_err_max[i]), 4),
            }
        )
    return out


def _rows_of_clips(trials: Trials, clip_names: Sequence[str]) -> list[Tensor]:
    rows = [(trials.clip_ids == i).nonzero().flatten() for i in range(len(clip_names))]
    missing = [name for name, r in zip(clip_names, rows, strict=True) if r.numel() == 0]
    if missing:
        raise ValueError(f"no trial of clip(s) {missing}")
    return rows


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
