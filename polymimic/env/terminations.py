"""Episode ends: pure batched torch functions.

- Early termination (a failure, not bootstrapped): the largest per-body position error exceeds
  a threshold (0.25 m: ProtoMotions v2 on flat ground), never within the first ``grace_steps``
  steps after a reset.
- Truncation (time-out, bootstrapped): the clip has no frame left for another control step.
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor


def body_pos_errors(sim_body_pos: Tensor, ref_body_pos: Tensor) -> Tensor:
    """Per-body distances ||p_ref - p_sim|| (m), (N, 24)."""
    return (sim_body_pos - ref_body_pos).norm(dim=-1)


def tracking_failed(
    max_body_err: Tensor, episode_step: Tensor, threshold: float, grace_steps: int
) -> Tensor:
    """(N,) bool: max per-body error above threshold, outside the grace period.

    episode_step counts control steps since the reset (1 after the first step); steps
    1..grace_steps can never terminate.
    """
    return (max_body_err > threshold) & (episode_step > grace_steps)


def clip_ended(times: Tensor, durations: Tensor, dt: float, eps: float = 1e-6) -> Tensor:
    """(N,) bool: no full control step of reference left after ``times``.

    A clip of duration D gives floor(D / dt) steps from t = 0.
    """
    return times + dt > durations + eps
