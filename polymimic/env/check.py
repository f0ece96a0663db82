"""`polymimic env check`: one episode of one env, with every reward term and gt_err printed.

Agents: ``zero`` (all-zero actions), ``random`` (uniform in [-1, 1]), ``reference`` (the state
is set from the clip every step, so gt_err is 0 up to float32 rounding and interpolation).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from polymimic import humanoid
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.motion.clip import Clip, clip_from_qpos
from polymimic.motion.library import MotionLibrary

AGENTS = ("zero", "random", "reference")


def demo_clip(name: str = "demo_sway", seconds: float = 2.0, fps: float = 30.0) -> Clip:
    """A small synthetic clip (no data files needed): the T-pose drifting forward while it
    turns slowly and swings its limbs. For tests, benchmarks and dry runs."""
    model = humanoid.load_model()
    t = np.arange(int(round(seconds * fps)) + 1) / fps
    q = np.tile(model.qpos0, (len(t), 1))
    yaw = 0.3 + 0.2 * t
    q[:, 0] = 0.4 * t
    q[:, 3], q[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    q[:, 4:6] = 0.0
    phase = np.linspace(-1.0, 1.0, humanoid.NUM_DOF)
    q[:, 7:] = 0.15 * np.sin(2 * np.pi * 0.7 * t[:, None] + 3 * phase[None]) * (phase[None] ** 2)
    return clip_from_qpos(name, q, fps, source="synthetic", model=model)


def _library(clip):

    if isinstance(clip, Clip):
        return MotionLibrary([clip])
    if isinstance(clip, str | Path):
        return MotionLibrary.from_names([str(clip)])
    raise UserError(f"clip must be a name, a path or a Clip, got {type(clip).__name__}")


def run_check(clip="walk", agent: str = "zero", seed: int = 0, config=None) -> dict:
    """One episode (one env) from t = 0 of the clip; returns numbers and a ``text`` summary."""

    if agent not in AGENTS:
        raise UserError(f"unknown agent '{agent}' (choose from {', '.join(AGENTS)})")
    library = _library(clip)
    cfg = config or TrackingEnvConfig()
    if isinstance(cfg, dict):
        cfg = TrackingEnvConfig.from_dict(cfg)
    drive = "reference" if agent == "reference" else "policy"
    cfg = dataclasses.replace(cfg, seed=seed, start_prob=1.0, drive=drive)  # start at t = 0
    env = TrackingEnv(library, 1, cfg)
    env.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    sums: dict[str, float] = {}
    gt: list[float] = []
    reward_sum = 0.0
    max_steps = int(library.durations[0].item() / env.dt) + 2
    reason, steps = "step limit", 0
    for k in range(1, max_steps + 1):
        if agent == "random":
            a = torch.rand(1, env.act_dim, generator=gen) * 2 - 1
        else:
            a = torch.zeros(1, env.act_dim)
        _, r, term, trunc, info = env.step(a)
        steps = k
        reward_sum += float(r[0])
        for name, v in info["reward_terms"].items():
            sums[name] = sums.get(name, 0.0) + v
        gt.append(float(info["gt_err"][0]))
        if bool(info["diverged"][0]):
            reason = f"simulation diverged at step {k}"
            break
        if bool(term[0]):
            err = float(info["max_body_err"][0])
            reason = (
                f"terminated by tracking error at step {k} "
                f"(max body error {err:.3f} m > {cfg.termination_threshold} m)"
            )
            break
        if bool(trunc[0]):
            reason = f"clip end at step {k}"
            break
    terms = {name: v / steps for name, v in sums.items()}
    gt_arr = np.asarray(gt)
    result = {
        "clip": library.clip_names[0],
        "agent": agent,
        "seed": seed,
        "steps": steps,
        "control_dt": env.dt,
        "ended": reason,
        "return": reward_sum,
        "reward_terms_mean": terms,
        "gt_err_mean": float(np.nanmean(gt_arr)),
        "gt_err_max": float(np.nanmax(gt_arr)),
        "divergences": int(env.sim.divergence_count),
    }
    lines = [
        f"clip {result['clip']}, agent {agent}, seed {seed}: {steps} steps of "
        f"{env.dt * 1000:.1f} ms; {reason}",
        "reward terms (mean per step): "
        + ", ".join(f"{k} {v:.4g}" for k, v in terms.items() if k != "total"),
        f"reward: mean {terms.get('total', 0.0):.4f}, return {reward_sum:.3f}",
        f"gt_err: mean {result['gt_err_mean']:.4f} m, max {result['gt_err_max']:.4f} m",
    ]
    result["text"] = "\n".join(lines)
    return result
