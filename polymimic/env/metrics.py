"""Tracking metrics, exactly as the paper (and ProtoMotions v2) define them.

- ``gt_err`` per step: mean over the 24 bodies of ||p_ref - p_sim|| (m), with spawn offsets
  removed from the simulated positions.
- Per clip: the mean of gt_err over its steps and the max over its steps; a clip fails when
  that max exceeds ``FAIL_THRESHOLD`` = 0.5 m (the max over time of the *mean-over-bodies*
  error, not the max-joint error used for training termination); success rate = 1 - the
  share of clips failed. The per-clip and per-trial reductions live in
  :mod:`polymimic.eval.core`, the one evaluation loop.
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
