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
from polymimic.motion.mirror import MIRROR_BODY
from polymimic.rotations import heading_rotation_inv, quat_to_tan_norm_planes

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

    Every heading-frame vector is written into one (N, M, 3) tensor and rotated by a single
    batched matmul whose rows are already in observation order; the target rotations are
    computed on contiguous component planes (:func:`~polymimic.rotations.
    quat_to_tan_norm_planes`); no concatenation. Every value keeps the rounding of the
    original formulation (einsum, cat): committed checkpoints re-evaluate bit for bit, and
    closed-loop rollouts turn a last-bit change into 1e-5 m of gt_err.
    """
    n = body_pos.shape[0]
    k = 0 if tgt_body_pos is None else tgt_body_pos.shape[1]
    dtype, dev = body_pos.dtype, body_pos.device
    root_pos = body_pos[:, 0]
    h_inv_t = heading_rotation_inv(body_rotmat[:, 0]).transpose(1, 2)
    n_self = SELF_OBS_DIM - 1  # 119 vectors of 3
    vectors = torch.empty(n, n_self // 3 + 4 * NB * k, 3, dtype=dtype, device=dev)
    cur = vectors[:, : n_self // 3]
    torch.sub(body_pos[:, 1:], root_pos[:, None], out=cur[:, : NB - 1])
    # the x and z axes (columns 0 and 2) of each current body rotation
    cur[:, NB - 1 : 3 * NB - 1].view(n, NB, 2, 3).copy_(body_rotmat[..., 0::2].transpose(-1, -2))
    cur[:, 3 * NB - 1 : 4 * NB - 1] = body_lin_vel
    cur[:, 4 * NB - 1 :] = body_ang_vel
    if k:
        tgt = vectors[:, n_self // 3 :].view(n, k, 4 * NB, 3)
        torch.sub(tgt_body_pos, root_pos[:, None, None], out=tgt[:, :, :NB])
        torch.sub(tgt_body_pos, body_pos[:, None], out=tgt[:, :, NB : 2 * NB])
        # (K, N, 24) planes, so that a plane of the current bodies (N, 24) broadcasts over K
        axes = quat_to_tan_norm_planes(tgt_body_quat.transpose(0, 1))
        tgt_axes = tgt[:, :, 2 * NB :].view(n, k, NB, 6)
        for j, plane in enumerate(axes):
            tgt_axes[..., j] = plane.transpose(0, 1)
    rotated = torch.bmm(vectors, h_inv_t)  # (N, M, 3)
    obs = torch.empty(n, obs_dim(k), dtype=dtype, device=dev)
    ground = torch.as_tensor(ground_height, dtype=dtype, device=dev)
    torch.sub(root_pos[:, 2:3], ground.reshape(-1, 1), out=obs[:, :1])
    obs[:, 1:SELF_OBS_DIM] = rotated[:, : n_self // 3].reshape(n, n_self)
    if k:
        frames = obs[:, SELF_OBS_DIM:].view(n, k, TARGET_OBS_DIM)
        frames[:, :, : 12 * NB] = rotated[:, n_self // 3 :].reshape(n, k, 12 * NB)
        # q_cur^-1 q_tgt as 6D: each target axis a expressed in the current body frame, R^T a,
        # summed in the order and with the roundings of torch's bmm of such tiny matrices
        r = body_rotmat.permute(2, 3, 0, 1).contiguous()  # r[j, i]: the plane (N, 24) of R_ji
        rel = torch.empty(6, k, n, NB, dtype=dtype, device=dev)
        for c in range(2):
            a0, a1, a2 = axes[3 * c : 3 * c + 3]
            for i in range(3):
                out = torch.mul(a0, r[0, i], out=rel[3 * c + i])
                out += a1 * r[1, i]  # two kernels, never one fused multiply-add
                out += a2 * r[2, i]
        frames[:, :, 12 * NB : 18 * NB].view(n, k, NB, 6).copy_(rel.permute(2, 1, 3, 0))
        frames[:, :, -1] = time_to_target
    return obs


def self_obs(body_pos, body_rotmat, body_lin_vel, body_ang_vel, ground_height=0.0) -> Tensor:
    """(N, 358) self observation; see :func:`tracking_obs`."""
    return tracking_obs(body_pos, body_rotmat, body_lin_vel, body_ang_vel,
                        ground_height=ground_height)  # fmt: skip


# ------------------------------------------------------------------------------------------
# the left-right mirror of an observation


def mirror_obs_map(num_future: int) -> tuple[Tensor, Tensor]:
    """(index, sign), both (obs_dim,): ``sign * obs[..., index]`` is the observation of the
    left-right mirrored state (:mod:`polymimic.motion.mirror`; reflection M = diag(1, -1, 1)).

    The heading frame of the mirrored state is the mirrored heading frame, so each heading-frame
    vector of a body goes to the mirror body reflected by M: positions, linear velocities and
    both 6D axes of every rotation (M R M e_x = M R e_x), the current-frame target axes of
    ``tgt_rot_rel`` too (R'^T a' = M R^T a). Angular velocities are pseudovectors: -M. Root
    height and time stay."""
    index, sign = [0], [1.0]  # root height
    reflect, pseudo = (1.0, -1.0, 1.0), (-1.0, 1.0, -1.0)

    def vectors(start: int, bodies, per_body: int, s) -> int:
        """``per_body`` 3-vectors per body of ``bodies`` (their order in the observation)."""
        slot = {b: k for k, b in enumerate(bodies)}
        for b in bodies:
            src = start + 3 * per_body * slot[MIRROR_BODY[b]]
            for v in range(per_body):
                index.extend(src + 3 * v + c for c in range(3))
                sign.extend(s)
        return start + 3 * per_body * len(bodies)

    everybody, non_root = range(NB), range(1, NB)
    at = vectors(1, non_root, 1, reflect)  # body_pos
    at = vectors(at, everybody, 2, reflect)  # body_rot
    at = vectors(at, everybody, 1, reflect)  # body_lin_vel
    at = vectors(at, everybody, 1, pseudo)  # body_ang_vel
    for _ in range(num_future):
        at = vectors(at, everybody, 1, reflect)  # tgt_pos_rel_root
        at = vectors(at, everybody, 1, reflect)  # tgt_pos_rel_body
        at = vectors(at, everybody, 2, reflect)  # tgt_rot
        at = vectors(at, everybody, 2, reflect)  # tgt_rot_rel
        index.append(at)  # time
        sign.append(1.0)
        at += 1
    assert at == obs_dim(num_future) == len(index)
    return torch.tensor(index), torch.tensor(sign)
