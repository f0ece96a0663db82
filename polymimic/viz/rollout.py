"""Run a checkpoint's policy on one clip and record what happened, for videos and the viewer.

:func:`rollout_policy` follows the evaluator's protocol (``polymimic eval``) on a single clip:
one environment in eval mode, started at the clip's first frame, the policy's *mean* action,
no early termination. It records, per control step, the simulated qpos, the reference qpos at
the same time and ``gt_err`` (mean over the 24 bodies of the position error, metres).

:func:`render_policy` turns such a rollout into an H.264 video with
:func:`polymimic.viz.render.render_rollout`: the simulated character, the reference as the
translucent green ghost, a camera following the pelvis, the clip name and the live gt_err.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from polymimic.errors import UserError
from polymimic.motion.clip import Clip


@dataclass
class Policy:
    """A checkpoint's actor ready to run: ``act(obs) -> (mean, std)`` on raw observations."""

    actor: torch.nn.Module
    cfg: object  # polymimic.learn.config.TrainConfig
    data: dict  # the checkpoint dict (config, clips, obs_layout, sim, ...)
    path: str = ""

    @property
    def clips(self) -> list[str]:
        return list(self.data.get("clips") or self.cfg.clips)

    @property
    def kind(self) -> str:
        return str(self.data.get("kind", ""))

    def env_config(self):
        """The TrackingEnvConfig the policy was trained with, on the mujoco CPU backend
        whatever it trained on: one environment gains nothing from a GPU, and a policy trained
        on warp/CUDA then renders and plays on any laptop."""
        return dataclasses.replace(self.cfg.env, backend="cpu", device=None)


def load_policy(checkpoint) -> Policy:
    """A :class:`Policy` from a checkpoint path (a Policy is passed through unchanged)."""
    if isinstance(checkpoint, Policy):
        return checkpoint
    from polymimic.eval.evaluate import load_actor

    actor, cfg, data = load_actor(checkpoint)  # checks the observation layout too
    return Policy(actor, cfg, data, str(checkpoint))


def as_clip(clip) -> Clip:
    """A Clip from a Clip, a clip name of the dataset spec, or a clip file path."""
    if isinstance(clip, Clip):
        return clip
    from polymimic.dataset import resolve_clip
    from polymimic.motion.clip import load_clip

    return load_clip(resolve_clip(str(clip)))


def clip_env(policy: Policy, clip: Clip):
    """A one-env eval-mode TrackingEnv on ``clip`` with the policy's env settings."""
    from polymimic.env.tracking import TrackingEnv
    from polymimic.motion.library import MotionLibrary

    env = TrackingEnv(MotionLibrary([clip]), num_envs=1, config=policy.env_config(), eval_mode=True)
    layout = policy.data["obs_layout"]
    if env.obs_layout != layout or env.obs_dim != int(layout["obs_dim"]):
        raise UserError(
            f"{policy.path}: the checkpoint's observation layout differs from this "
            f"environment's (obs_dim {layout.get('obs_dim')} vs {env.obs_dim})"
        )
    return env


def _sim_qpos(env) -> np.ndarray:
    """Env 0's simulated qpos with its spawn offset removed (the reference's frame)."""
    q = env.sim.qpos[0].detach().double().clone()
    q[:3] -= env.spawn_offset[0].double()
    return q.numpy()


def _ref_qpos(env) -> np.ndarray:
    state = env.library.state(env.clip_ids[:1], env.times[:1])
    return state.qpos[0].detach().double().numpy()


@torch.inference_mode()
def rollout_policy(checkpoint, clip, seconds: float | None = None) -> dict:
    """Run the policy (mean action) on ``clip`` from its start in a 1-env eval-mode env.

    checkpoint: a path or a :class:`Policy`; clip: a name, a clip file path or a Clip.
    seconds: stop after this much simulated time (default: the whole clip).

    Returns a dict of numpy arrays, one row per recorded frame k (time k * dt, k = 0 is the
    reference start state the env spawns in):

    - ``sim_qpos`` (N, 76), ``ref_qpos`` (N, 76), ``gt_err`` (N,) metres, ``times`` (N,) s;
    - ``clip``, ``dt`` (control step), ``fps`` (1 / dt), ``steps`` (control steps run);
    - ``gt_err_mean`` / ``gt_err_max`` / ``success`` over the steps run, exactly as the
      evaluator computes them (mean and max over steps 1..steps; fail above 0.5 m);
    - ``diverged_steps``: steps at which the simulator diverged (gt_err is NaN there).

    The clip's last control step ends the episode (truncation) and the env resets itself, so
    the state after that step is not recorded as a frame; its gt_err counts in the summary.
    """
    from polymimic.env.metrics import FAIL_THRESHOLD

    policy = load_policy(checkpoint)
    clip = as_clip(clip)
    env = clip_env(policy, clip)
    dt = float(env.dt)
    steps = int(math.floor(clip.duration / dt + 1e-6))
    if seconds is not None:
        if not (np.isfinite(seconds) and seconds > 0):
            raise UserError(f"seconds must be > 0, got {seconds}")
        steps = min(steps, max(1, int(math.floor(seconds / dt + 1e-6))))
    if steps < 1:
        raise UserError(f"clip '{clip.name}' is shorter than one control step ({dt:.4f} s)")

    obs = env.reset()
    sim_q, ref_q = [_sim_qpos(env)], [_ref_qpos(env)]
    frame_err = [float(env.gt_err()[0])]
    step_err, diverged = [], []
    for step in range(1, steps + 1):
        mean, _ = policy.actor.act(obs)
        obs, _, terminated, truncated, info = env.step(mean)
        step_err.append(float(info["gt_err"][0]))
        if bool(info["diverged"][0]):
            diverged.append(step)
        if bool(terminated[0] | truncated[0]):
            break  # the env has reset itself: its state is no longer this episode's
        sim_q.append(_sim_qpos(env))
        ref_q.append(_ref_qpos(env))
        frame_err.append(step_err[-1])
    errs = np.asarray(step_err, dtype=np.float64)
    finite = np.where(np.isfinite(errs), errs, np.inf)  # a divergence counts as a failure
    n = len(sim_q)
    return {
        "clip": clip.name,
        "dt": dt,
        "fps": 1.0 / dt,
        "steps": len(step_err),
        "times": np.arange(n) * dt,
        "sim_qpos": np.stack(sim_q),
        "ref_qpos": np.stack(ref_q),
        "gt_err": np.asarray(frame_err, dtype=np.float64),
        "gt_err_mean": float(np.mean(finite)),
        "gt_err_max": float(np.max(finite)),
        "success": bool(np.max(finite) <= FAIL_THRESHOLD),
        "diverged_steps": diverged,
    }


def gt_err_labels(gt_err) -> list[str]:
    return [f"gt_err {e:.3f} m" if np.isfinite(e) else "gt_err (diverged)" for e in gt_err]


def render_policy(
    checkpoint,
    clip,
    out: str | Path | None,
    seconds: float | None = None,
    width: int = 640,
    height: int = 360,
    **kwargs,
) -> dict:
    """Roll the policy out on ``clip`` and render it (simulated body + reference ghost) to mp4.

    The video runs at the control rate (30 fps by default), one frame per control step. Further
    keyword arguments go to :func:`polymimic.viz.render.render_rollout` (camera, shadows,
    ``return_frames``). Returns render_rollout's dict plus ``"gt_err_mean"``,
    ``"gt_err_max"`` and ``"success"`` of the rollout.
    """
    from polymimic.viz.render import render_rollout

    policy = load_policy(checkpoint)
    r = rollout_policy(policy, clip, seconds=seconds)
    title = r["clip"] + (f"  ({policy.kind})" if policy.kind else "")
    info = render_rollout(
        r["sim_qpos"],
        r["ref_qpos"],
        out,
        fps=r["fps"],
        width=width,
        height=height,
        labels=gt_err_labels(r["gt_err"]),
        title=title,
        times=r["times"],
        **kwargs,
    )
    info.update(
        clip=r["clip"],
        gt_err_mean=r["gt_err_mean"],
        gt_err_max=r["gt_err_max"],
        success=r["success"],
    )
    return info
