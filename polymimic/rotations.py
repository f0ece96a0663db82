"""Batched rotation kernels in torch. Quaternions are **wxyz** (MuJoCo's order) everywhere.

All functions broadcast over leading dimensions and work in float32 or float64.
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor


def quat_normalize(q: Tensor) -> Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def quat_conj(q: Tensor) -> Tensor:
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b (apply b first, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v by unit quaternions q."""
    w = q[..., :1]
    u, v = torch.broadcast_tensors(q[..., 1:], v)
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_rotate_inv(q: Tensor, v: Tensor) -> Tensor:
    return quat_rotate(quat_conj(q), v)


def quat_to_matrix(q: Tensor) -> Tensor:
    w, x, y, z = quat_normalize(q).unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions with w >= 0."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cand = torch.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    best = cand.argmax(dim=-1, keepdim=True)
    s = cand.gather(-1, best).clamp_min(1e-12).sqrt()[..., 0] * 2  # 4 * |largest component|
    w_ = torch.stack(
        [s / 4, (m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
         (m[..., 1, 0] - m[..., 0, 1]) / s], -1)  # fmt: skip
    x_ = torch.stack(
        [(m[..., 2, 1] - m[..., 1, 2]) / s, s / 4, (m[..., 0, 1] + m[..., 1, 0]) / s,
         (m[..., 0, 2] + m[..., 2, 0]) / s], -1)  # fmt: skip
    y_ = torch.stack(
        [(m[..., 0, 2] - m[..., 2, 0]) / s, (m[..., 0, 1] + m[..., 1, 0]) / s, s / 4,
         (m[..., 1, 2] + m[..., 2, 1]) / s], -1)  # fmt: skip
    z_ = torch.stack(
        [(m[..., 1, 0] - m[..., 0, 1]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s,
         (m[..., 1, 2] + m[..., 2, 1]) / s, s / 4], -1)  # fmt: skip
    allq = torch.stack([w_, x_, y_, z_], dim=-2)
    q = allq.gather(-2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return quat_normalize(q)


def quat_from_axis_angle(axis_angle: Tensor) -> Tensor:
    """Rotation vectors (axis * angle, rad) -> quaternions."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at angle -> 0
    k = torch.where(angle > 1e-8, torch.sin(half) / angle.clamp_min(1e-12), 0.5 - angle**2 / 48)
    return torch.cat([torch.cos(half), axis_angle * k], dim=-1)


def quat_to_axis_angle(q: Tensor) -> Tensor:
    q = quat_normalize(q)
    q = torch.where(q[..., :1] < 0, -q, q)
    sin_half = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    k = torch.where(sin_half > 1e-8, angle / sin_half.clamp_min(1e-12), 2.0 + 0 * angle)
    return q[..., 1:] * k


def quat_angle(q: Tensor) -> Tensor:
    """Rotation angle in [0, pi] of each quaternion."""
    q = quat_normalize(q)
    return 2 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def quat_slerp(q0: Tensor, q1: Tensor, t: Tensor) -> Tensor:
    """Shortest-path spherical interpolation; t broadcasts against q[..., :1]."""
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    small = sin_theta < 1e-6
    w0 = torch.where(small, 1 - t, torch.sin((1 - t) * theta) / sin_theta.clamp_min(1e-12))
    w1 = torch.where(small, t, torch.sin(t * theta) / sin_theta.clamp_min(1e-12))
    return quat_normalize(w0 * q0 + w1 * q1)


def heading_angle(q: Tensor) -> Tensor:
    """Yaw (rad) of the body x axis projected on the ground plane; z-up world."""
    fwd = quat_rotate(q, torch.tensor([1.0, 0.0, 0.0], dtype=q.dtype, device=q.device))
    return torch.atan2(fwd[..., 1], fwd[..., 0])


def yaw_quat(angle: Tensor) -> Tensor:
    half = 0.5 * angle
    zeros = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zeros, zeros, torch.sin(half)], dim=-1)


def heading_quat_inv(q: Tensor) -> Tensor:
    """The yaw-only rotation taking world vectors into the heading frame of q."""
    return yaw_quat(-heading_angle(q))


def quat_to_tan_norm(q: Tensor) -> Tensor:
    """6D rotation: the rotated x axis (tangent) and rotated z axis (normal), concatenated."""
    m = quat_to_matrix(q)
    return torch.cat([m[..., :, 0], m[..., :, 2]], dim=-1)


def quat_from_euler_xyz(angles: Tensor) -> Tensor:
    """Intrinsic x-y-z Euler angles (rad) -> quaternion: R = Rx(a) Ry(b) Rz(c).

    This is the rotation of a MuJoCo body whose three hinges turn about x, y, z in that order.
    """
    zeros = torch.zeros_like(angles[..., 0])
    qx = quat_from_axis_angle(torch.stack([angles[..., 0], zeros, zeros], -1))
    qy = quat_from_axis_angle(torch.stack([zeros, angles[..., 1], zeros], -1))
    qz = quat_from_axis_angle(torch.stack([zeros, zeros, angles[..., 2]], -1))
    return quat_mul(quat_mul(qx, qy), qz)


def matrix_to_euler_xyz(m: Tensor) -> Tensor:
    """Inverse of quat_from_euler_xyz on matrices: R = Rx(a) Ry(b) Rz(c) -> (a, b, c)."""
    b = torch.asin(m[..., 0, 2].clamp(-1.0, 1.0))
    a = torch.atan2(-m[..., 1, 2], m[..., 2, 2])
    c = torch.atan2(-m[..., 0, 1], m[..., 0, 0])
    return torch.stack([a, b, c], dim=-1)
