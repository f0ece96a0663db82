"""Every rotation kernel of the package. Quaternions are **wxyz** (MuJoCo's order) everywhere.

Matrices act on column vectors (``v_world = R v_body``); Euler angles are intrinsic x-y-z
(``R = Rx(a) Ry(b) Rz(c)``, the three hinges of every humanoid body); rotation vectors are
axis * angle (rad); the world is z-up.

Three kinds of function, all broadcasting over leading dimensions:

- torch (float32 or float64): the env, the motion library and the importers' batched math;
- numpy *or* torch (:func:`matrix_to_euler_xyz`, :func:`skew`, :func:`quat_angle_between`,
  :func:`heading_angle`, :func:`slerp_phi`): one formula, evaluated with the input's own
  library, so a numpy caller gets numpy's arithmetic and a torch caller torch's;
- numpy: sign and angle continuity along time, for clips and importers.
"""

from __future__ import annotations

import math

import numpy as np
import torch

Tensor = torch.Tensor
Array = np.ndarray | Tensor


def _lib(x: Array):
    """The array library (torch or numpy) that evaluates a function on ``x``."""
    return torch if isinstance(x, Tensor) else np


def _norm_last(x: Array) -> Array:
    return x.norm(dim=-1) if isinstance(x, Tensor) else np.linalg.norm(x, axis=-1)


# --------------------------------------------------------------------------------------------
# quaternions <-> matrices, rotation vectors, Euler angles


def quat_normalize(q: Tensor) -> Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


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


def skew(u: Array) -> Array:
    """Cross-product matrices (..., 3) -> (..., 3, 3): ``skew(u) @ v = u x v``. numpy or torch."""
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    o = _lib(u).zeros_like(x)
    return _lib(u).stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*u.shape[:-1], 3, 3)


def axis_angle_to_matrix(w: Tensor) -> Tensor:
    """Rotation vectors (..., 3) -> matrices (..., 3, 3) (Rodrigues); smooth at 0."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    small = th2 < 1e-8
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / torch.where(small, 1.0, th2))
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype).expand_as(K)
    return eye + a * K + b * (K @ K)


def axis_rotation(axis: int, angle_rad: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation about a coordinate axis (0=x, 1=y, 2=z), right-handed. numpy."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    m = np.zeros((*np.shape(angle_rad), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i] = c
    m[..., j, j] = c
    m[..., i, j] = -s
    m[..., j, i] = s
    return m


def euler_xyz_to_matrix(angles: Tensor) -> Tensor:
    """Intrinsic x-y-z angles (..., 3) -> (..., 3, 3) = Rx(a) Ry(b) Rz(c).

    This is the rotation of a MuJoCo body whose three hinges turn about x, y, z in that order.
    """
    ca, cb, cc = torch.cos(angles).unbind(-1)
    sa, sb, sc = torch.sin(angles).unbind(-1)
    m = torch.stack(
        [
            cb * cc, -cb * sc, sb,
            sa * sb * cc + ca * sc, -sa * sb * sc + ca * cc, -sa * cb,
            -ca * sb * cc + sa * sc, ca * sb * sc + sa * cc, ca * cb,
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(*angles.shape[:-1], 3, 3)


def matrix_to_euler_xyz(m: Array) -> Array:
    """Inverse of :func:`euler_xyz_to_matrix`: the principal angles, |b| <= pi/2. numpy or torch.

    Every rotation has a second decomposition ``(a + pi, pi - b, c + pi)``; see
    :func:`continuous_euler_xyz`.
    """
    xp = _lib(m)
    b = xp.arcsin(xp.clip(m[..., 0, 2], -1.0, 1.0))
    a = xp.arctan2(-m[..., 1, 2], m[..., 2, 2])
    c = xp.arctan2(-m[..., 0, 1], m[..., 0, 0])
    return xp.stack([a, b, c], -1)


# --------------------------------------------------------------------------------------------
# angles, slerp


def quat_angle_between(q1: Array, q2: Array) -> Array:
    """Angle (rad, in [0, pi]) of the rotation between unit quaternions; (...,). numpy or torch.

    From the chord |q1 - s q2| = 2 sin(angle / 4), s = sign(q1 . q2): precise for small angles.
    """
    xp = _lib(q1)
    dot = (q1 * q2).sum(-1)[..., None]
    sign = xp.where(dot < 0, -1.0, 1.0)
    chord = _norm_last(q1 - sign * q2)
    return 4.0 * xp.arcsin(xp.clip(0.5 * chord, None, 1.0))


def slerp_phi(q0: Array, q1: Array) -> Array:
    """theta / pi for unit quaternions in one hemisphere, theta = arccos(q0 . q1); (...,).

    The slerp arc angle in the units of ``sinc`` (sin(pi x) / (pi x)). numpy or torch.
    """
    xp = _lib(q0)
    return xp.arccos(xp.clip((q0 * q1).sum(-1), -1.0, 1.0)) / math.pi


def slerp_weights(phi: Tensor, inv_sinc_phi: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Slerp weights (w0, w1) at fraction t of an arc theta = pi * phi (:func:`slerp_phi`).

    w0 = sin((1 - t) theta) / sin(theta) = (1 - t) sinc((1 - t) phi) / sinc(phi), and w1
    likewise with t: no division by a small sin(theta), so no special case at theta -> 0.
    ``inv_sinc_phi`` = 1 / sinc(phi) is an argument so that a caller can precompute it.
    """
    w1 = torch.sinc(t * phi).mul_(inv_sinc_phi).mul_(t)
    w0 = torch.sinc((1 - t) * phi).mul_(inv_sinc_phi).mul_(1 - t)
    return w0, w1


def quat_slerp(q0: Tensor, q1: Tensor, t: Tensor) -> Tensor:
    """Shortest-path spherical interpolation; t broadcasts against q[..., :1]."""
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    phi = slerp_phi(q0, q1)[..., None]
    w0, w1 = slerp_weights(phi, 1.0 / torch.sinc(phi), t)
    return quat_normalize(w0 * q0 + w1 * q1)


# --------------------------------------------------------------------------------------------
# heading (yaw) and 6D rotations


def heading_angle(q: Array) -> Array:
    """Yaw (rad) of the body x axis projected on the ground plane, z-up; (...,). numpy or torch."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return _lib(q).arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def heading_rotation_inv(root_rotmat: Tensor) -> Tensor:
    """(N, 3, 3) yaw-only rotation taking world vectors into the heading frame of the root.

    The heading is the yaw of the root x axis projected on the ground plane (as
    :func:`heading_angle`), here read from the rotation matrices (N, 3, 3).
    """
    fx, fy = root_rotmat[:, 0, 0], root_rotmat[:, 1, 0]
    norm = torch.sqrt(fx * fx + fy * fy).clamp_min(1e-9)
    c, s = fx / norm, fy / norm
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, s, zero, -s, c, zero, zero, zero, one], dim=-1).reshape(-1, 3, 3)


def quat_to_tan_norm_planes(q: Tensor) -> tuple[Tensor, ...]:
    """The 6D tangent-normal rotation of unit quaternions (..., 4) as six contiguous planes
    (...,): R00, R10, R20 (the rotated x axis), R02, R12, R22 (the rotated z axis).

    Every product is taken on contiguous planes (one strided read of ``q``): on small batches
    that is several times faster than elementwise kernels on the interleaved wxyz layout."""
    w, x, y, z = q.movedim(-1, 0).contiguous()
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    xy, wz, xz, wy, yz, wx = x * y, w * z, x * z, w * y, y * z, w * x
    return (ww + xx - yy - zz, 2 * (xy + wz), 2 * (xz - wy),
            2 * (xz + wy), 2 * (yz - wx), ww - xx - yy + zz)  # fmt: skip


def quat_to_tan_norm(q: Tensor) -> Tensor:
    """6D tangent-normal rotation of unit quaternions: (..., 4) -> (..., 2, 3).

    Row 0 is the rotated x axis (tangent), row 1 the rotated z axis (normal); reshape to
    (..., 6) for the 6D vector."""
    return torch.stack(quat_to_tan_norm_planes(q), dim=-1).reshape(*q.shape[:-1], 2, 3)


# --------------------------------------------------------------------------------------------
# continuity along time (numpy)


def continuous_quats(q: np.ndarray) -> np.ndarray:
    """Normalise quaternions (T, ..., 4) and flip signs along time so neighbours share a
    hemisphere (so slerp between neighbours takes the shortest path)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate([np.zeros((1, *dots.shape[1:])), np.cumsum(dots < 0, axis=0)])
    return np.where((flips % 2 == 1)[..., None], -q, q)


def _wrap_pi(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi


def continuous_euler_xyz(euler: np.ndarray) -> np.ndarray:
    """Principal x-y-z angles (T, ..., 3) (:func:`matrix_to_euler_xyz`) -> the same rotations
    as angle tracks continuous over time.

    Each frame has two decompositions, (a, b, c) and (a + pi, pi - b, c + pi), each angle
    defined modulo 2 pi. Frame 0 takes the one of smaller L1 norm (both wrapped to [-pi, pi));
    every later frame the one, shifted by whole turns per angle, nearest (L1) the previous
    frame. Finally each track is shifted by whole turns to centre its mean in [-pi, pi].
    """
    one = _wrap_pi(euler)
    two = _wrap_pi(np.stack([euler[..., 0] + np.pi, np.pi - euler[..., 1],
                             euler[..., 2] + np.pi], -1))  # fmt: skip
    out = np.zeros(np.shape(euler))
    first_two = np.abs(two[0]).sum(-1) < np.abs(one[0]).sum(-1)
    out[0] = np.where(first_two[..., None], two[0], one[0])
    for t in range(1, len(out)):
        prev = out[t - 1]
        c1 = prev + (one[t] - prev + np.pi) % (2 * np.pi) - np.pi
        c2 = prev + (two[t] - prev + np.pi) % (2 * np.pi) - np.pi
        use_two = np.abs(c2 - prev).sum(-1) < np.abs(c1 - prev).sum(-1)
        out[t] = np.where(use_two[..., None], c2, c1)
    shift = np.round(out.mean(axis=0) / (2 * np.pi)) * 2 * np.pi
    return out - shift
