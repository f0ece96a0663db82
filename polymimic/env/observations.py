"""Observation kernels: pure batched torch functions, everything in the character's heading frame.

The heading frame of a character is the world frame turned about z by the yaw of its root
(pelvis) x axis, with its origin at the root position; quaternions are wxyz, rotations enter as
6D tangent-normal vectors (the rotated x axis, then the rotated z axis: ``quat_to_tan_norm``).

Self observation (max-coords, 358 for SMPL, as ProtoMotions), in this order:

==================  ====  ================================================================
root_height         1     root z above the ground under it
body_pos            69    23 non-root body origins minus the root, heading frame
body_rot            144   24 body rotations, heading frame, 6D
body_lin_vel        72    24 body-origin linear velocities, heading frame
body_ang_vel        72    24 body angular velocities, heading frame
==================  ====  ================================================================

Future targets (ProtoMotions v2 ``max-coords`` target poses with time), per future frame k,
canonicalised to the *current* root heading and position, grouped by feature:

==================  ====  ================================================================
tgt_pos_rel_root    72    target body pos minus current root pos, heading frame
tgt_pos_rel_body    72    target body pos minus the same current body's pos, heading frame
tgt_rot             144   target body rotation in the heading frame, 6D
tgt_rot_rel         144   q_cur^-1 q_tgt per body, 6D
time                1     seconds from now to that target frame (less near the clip end)
==================  ====  ================================================================

433 per frame, so the observation is 358 + 433 K.
"""

from __future__ import annotations

import torch

from polymimic import humanoid
from polymimic.rotations import heading_rotation_inv, quat_to_tan_norm

Tensor = torch.Tensor

NB = humanoid.NUM_BODIES
SELF_OBS_PARTS = (
    ("root_height", 1),
    ("body_pos", 3 * (NB - 1)),
    ("body_rot", 6 * NB),
    ("body_lin_vel", 3 * NB),
    ("body_ang_vel", 3 * NB),
)
TARGET_OBS_PARTS = (
    ("tgt_pos_rel_root", 3 * NB),
    ("tgt_pos_rel_body", 3 * NB),
    ("tgt_rot", 6 * NB),
    ("tgt_rot_rel", 6 * NB),
    ("time", 1),
)
SELF_OBS_DIM = sum(n for _, n in SELF_OBS_PARTS)  # 358
TARGET_OBS_DIM = sum(n for _, n in TARGET_OBS_PARTS)  # 433


def obs_dim(num_future: int) -> int:
    return SELF_OBS_DIM + TARGET_OBS_DIM * num_future


def obs_layout(num_future: int) -> dict:
    """JSON-able description of the observation vector: names, slices and conventions."""
    parts = []
    start = 0
    for name, n in SELF_OBS_PARTS:
        parts.append({"name": f"self/{name}", "start": start, "stop": start + n})
        start += n
    for k in range(1, num_future + 1):
        for name, n in TARGET_OBS_PARTS:
            parts.append({"name": f"future{k}/{name}", "start": start, "stop": start + n})
            start += n
    return {
        "version": 1,
        "obs_dim": start,
        "num_future": num_future,
        "num_bodies": NB,
        "body_names": list(humanoid.BODY_NAMES),
        "frame": "heading (root yaw) frame at the current root; z up; metres, rad, s",
        "rotation_6d": "tangent-normal: rotated x axis then rotated z axis",
        "quaternion_order": "wxyz",
        "velocities": "world velocity of each body origin, rotated into the heading frame",
        "future_dt": "control dt (k * dt ahead, clamped to the clip end)",
        "parts": parts,
    }


# ------------------------------------------------------------------------------------------
# observations


def tracking_obs(
    body_pos: Tensor,
    body_rotmat: Tensor,
    body_lin_vel: Tensor,
    body_ang_vel: Tensor,
    tgt_body_pos: Tensor | None = None,
    tgt_body_quat: Tensor | None = None,
    time_to_target: Tensor | None = None,
    ground_height: Tensor | float = 0.0,
) -> Tensor:
    """The whole observation, (N, 358 + 433 K).

    body_*: current world-frame state, (N, 24, 3) and rotation matrices (N, 24, 3, 3); root =
    body 0. tgt_body_pos/quat: (N, K, 24, 3|4) future reference poses in the same world frame
    (spawn offsets removed from both or from neither); time_to_target: (N, K) seconds. Without
    targets (K = 0) this is the 358-dim self observation.

    Every heading-frame vector is gathered into one (N, M, 3) tensor and rotated by a single
    batched matmul; the result, flattened, is already in observation order.
    """
    n = body_pos.shape[0]
    root_pos = body_pos[:, 0]
    h_inv_t = heading_rotation_inv(body_rotmat[:, 0]).transpose(1, 2)
    ground = torch.as_tensor(ground_height, dtype=body_pos.dtype, device=body_pos.device)
    root_h = root_pos[:, 2:3] - ground.reshape(-1, 1)
    cur_axes = body_rotmat[..., 0::2].transpose(-1, -2)  # (N, 24, 2, 3): x and z axes
    vectors = [
        body_pos[:, 1:] - root_pos[:, None],
        cur_axes.reshape(n, -1, 3),
        body_lin_vel,
        body_ang_vel,
    ]
    k = 0 if tgt_body_pos is None else tgt_body_pos.shape[1]
    if k:
        tgt_axes = quat_to_tan_norm(tgt_body_quat)  # (N, K, 24, 2, 3)
        per_frame = torch.cat(
            [
                tgt_body_pos - root_pos[:, None, None],
                tgt_body_pos - body_pos[:, None],
                tgt_axes.reshape(n, k, -1, 3),
            ],
            dim=2,
        )  # (N, K, 96, 3)
        vectors.append(per_frame.reshape(n, -1, 3))
    rotated = torch.bmm(torch.cat(vectors, dim=1), h_inv_t)  # (N, M, 3)
    n_self = 3 * (NB - 1) + 6 * NB + 3 * NB + 3 * NB
    parts = [root_h.expand(n, 1), rotated[:, : n_self // 3].reshape(n, n_self)]
    if k:
        # q_cur^-1 q_tgt as 6D: each target axis expressed in the current body frame, R^T a
        rel = torch.einsum("nkbcj,nbji->nkbci", tgt_axes, body_rotmat)
        frames = torch.cat(
            [
                rotated[:, n_self // 3 :].reshape(n, k, -1),
                rel.reshape(n, k, -1),
                time_to_target.reshape(n, k, 1).to(body_pos.dtype),
            ],
            dim=-1,
        )  # (N, K, 433)
        parts.append(frames.reshape(n, -1))
    return torch.cat(parts, dim=-1)


def self_obs(body_pos, body_rotmat, body_lin_vel, body_ang_vel, ground_height=0.0) -> Tensor:
    """(N, 358) self observation; see :func:`tracking_obs`."""
    return tracking_obs(body_pos, body_rotmat, body_lin_vel, body_ang_vel,
                        ground_height=ground_height)  # fmt: skip
