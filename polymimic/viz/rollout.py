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

from pathlib import Path

import numpy as np

from polymimic import dataset
from polymimic.errors import UserError
from polymimic.eval.core import StepFrame, clip_steps, eval_steps, run_trials
from polymimic.motion.clip import Clip, load_clip
from polymimic.policy import loader
from polymimic.policy.loader import Policy

# One environment gains nothing from a GPU, and a policy trained on warp/CUDA then renders and
# plays on any laptop.
VIZ_BACKEND = "cpu"


def load_policy(checkpoint) -> Policy:
    """A checkpoint (path or :class:`Policy`) as the one-env tools run it: with the env
    settings it was trained with, on the mujoco CPU backend whatever it trained on."""
    return loader.load_policy(checkpoint, backend=VIZ_BACKEND)


def as_clip(clip) -> Clip:
    """A Clip from a Clip, a clip name of the dataset spec, or a clip file path."""
    if isinstance(clip, Clip):
        return clip
    return load_clip(dataset.resolve_clip(str(clip)))


class _Recording:
    """The recorder of one env's episode: frames until the episode ends (the env then resets
    itself, so later states are no longer this episode's), and the steps it diverged at."""

    def __init__(self):
        self.sim_qpos: list[np.ndarray] = []
        self.ref_qpos: list[np.ndarray] = []
        self.gt_err: list[float] = []
        self.times: list[float] = []
        self.steps = 0  # control steps of the episode seen so far
        self.diverged: list[int] = []
        self.ended = False

    def __call__(self, frame: StepFrame) -> None:
        if self.ended:
            return
        if frame.step > 0:
            self.steps = frame.step
            if bool(frame.diverged[0]):
                self.diverged.append(frame.step)
        if not bool(frame.in_episode[0]):
            self.ended = True
            return
        self.sim_qpos.append(frame.sim_qpos[0].cpu().numpy())
        self.ref_qpos.append(frame.ref_qpos[0].cpu().numpy())
        self.gt_err.append(float(frame.gt_err[0]))
        self.times.append(float(frame.times[0]))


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
    policy = load_policy(checkpoint)
    clip = as_clip(clip)
    env = policy.make_env([clip])  # one eval-mode env
    dt = float(env.dt)
    steps = clip_steps(env)
    if seconds is not None:
        if not (np.isfinite(seconds) and seconds > 0):
            raise UserError(f"seconds must be > 0, got {seconds}")
        steps = steps.clamp_max(max(1, int(eval_steps(seconds, dt))))
    if int(steps[0]) < 1:
        raise UserError(f"clip '{clip.name}' is shorter than one control step ({dt:.4f} s)")
    rec = _Recording()
    trial = run_trials(policy.actor, env, steps, recorder=rec)
    return {
        "clip": clip.name,
        "dt": dt,
        "fps": 1.0 / dt,
        "steps": rec.steps,
        "times": np.asarray(rec.times),
        "sim_qpos": np.stack(rec.sim_qpos),
        "ref_qpos": np.stack(rec.ref_qpos),
        "gt_err": np.asarray(rec.gt_err, dtype=np.float64),
        "gt_err_mean": float(trial.gt_err[0]),
        "gt_err_max": float(trial.gt_err_max[0]),
        "success": bool(not trial.failed[0]),
        "diverged_steps": rec.diverged,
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
    from polymimic.viz.render import render_rollout  # OpenGL and ffmpeg only when rendering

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
