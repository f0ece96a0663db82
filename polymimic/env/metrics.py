"""Tracking metrics, exactly as the paper (and ProtoMotions v2) define them.

- ``gt_err`` per step: mean over the 24 bodies of ||p_ref - p_sim|| (m), with spawn offsets
  removed from the simulated positions.
- Per clip: the mean of gt_err over its steps and the max over its steps.
- A clip fails when its max gt_err exceeds 0.5 m (the max over time of the *mean-over-bodies*
  error, not the max-joint error used for training termination).
- success rate = 1 - mean(failures).
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

FAIL_THRESHOLD = 0.5  # m


def gt_err(sim_body_pos: Tensor, ref_body_pos: Tensor) -> Tensor:
    """Mean over bodies of the position error (m): (..., 24, 3) -> (...)."""
    return (sim_body_pos - ref_body_pos).norm(dim=-1).mean(dim=-1)


def max_body_err(sim_body_pos: Tensor, ref_body_pos: Tensor) -> Tensor:
    """Max over bodies of the position error (m): (..., 24, 3) -> (...)."""
    return (sim_body_pos - ref_body_pos).norm(dim=-1).amax(dim=-1)


def clip_summary(gt_err_steps: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Per-clip mean and max of gt_err over time.

    gt_err_steps: (T, C) per step and clip; valid: optional (T, C) bool mask of the steps that
    belong to each clip (clips of different lengths). Returns (mean (C,), max (C,)).
    """
    g = torch.as_tensor(gt_err_steps, dtype=torch.float64)
    if valid is None:
        valid = torch.ones_like(g, dtype=torch.bool)
    valid = torch.as_tensor(valid, dtype=torch.bool)
    count = valid.sum(0)
    if torch.any(count == 0):
        raise ValueError("every clip needs at least one valid step")
    mean = torch.where(valid, g, 0.0).sum(0) / count
    mx = torch.where(valid, g, -torch.inf).amax(0)
    return mean, mx


def failures(max_gt_err: Tensor, threshold: float = FAIL_THRESHOLD) -> Tensor:
    """(C,) bool: a clip fails when its max gt_err over time exceeds the threshold."""
    return torch.as_tensor(max_gt_err) > threshold


def success_rate(fails: Tensor) -> float:
    """1 - mean(failures)."""
    return 1.0 - torch.as_tensor(fails, dtype=torch.float64).mean().item()
