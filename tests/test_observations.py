"""Observation kernels: hand-computed values, conventions (wxyz, heading frame), invariances."""

import json
import math

import pytest
import torch

from polymimic.env import observations as O
from polymimic.rotations import heading_angle, matrix_to_quat, quat_normalize, quat_to_matrix

NB = 24


def yaw(angle):
    return torch.tensor([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def random_scene(n=3, k=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(n, NB, 3, generator=g)
    quat = quat_normalize(torch.randn(n, NB, 4, generator=g))
    lin = torch.randn(n, NB, 3, generator=g)
    ang = torch.randn(n, NB, 3, generator=g)
    tpos = torch.randn(n, k, NB, 3, generator=g)
    tquat = quat_normalize(torch.randn(n, k, NB, 4, generator=g))
    tt = torch.rand(n, k, generator=g)
    return pos, quat, lin, ang, tpos, tquat, tt


def obs_of(pos, quat, lin, ang, tpos, tquat, tt):
    return O.tracking_obs(pos, quat_to_matrix(quat), lin, ang, tpos, tquat, tt)


def test_dims_and_layout():
    assert O.SELF_OBS_DIM == 358
    assert O.TARGET_OBS_DIM == 433
    assert O.obs_dim(2) == 358 + 2 * 433 == 1224
    assert O.obs_dim(15) == 6853
    layout = O.obs_layout(2)
    json.dumps(layout)
    parts = layout["parts"]
    assert parts[0] == {"name": "self/root_height", "start": 0, "stop": 1}
    assert all(a["stop"] == b["start"] for a, b in zip(parts, parts[1:], strict=False))
    assert parts[-1]["stop"] == layout["obs_dim"] == 1224
    assert [p["name"] for p in parts[5:10]] == [
        "future1/tgt_pos_rel_root",
        "future1/tgt_pos_rel_body",
        "future1/tgt_rot",
        "future1/tgt_rot_rel",
        "future1/time",
    ]
    pos, quat, lin, ang, tpos, tquat, tt = random_scene(k=2)
    assert obs_of(pos, quat, lin, ang, tpos, tquat, tt).shape == (3, 1224)
    assert O.self_obs(pos, quat_to_matrix(quat), lin, ang).shape == (3, 358)


def test_hand_computed_self_obs():
    """Root at (1, 2, 0.9) facing +y (yaw 90 deg); everything else easy to rotate by hand."""
    pos = torch.zeros(1, NB, 3)
    pos[0, :] = torch.tensor([1.0, 2.0, 0.9])
    pos[0, 1] = torch.tensor([1.0, 3.0, 0.5])  # 1 m along world +y = straight ahead
    quat = yaw(math.pi / 2).expand(1, NB, 4).clone()
    quat[0, 2] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # wxyz: 180 deg about world x
    lin = torch.zeros(1, NB, 3)
    lin[0, 0] = torch.tensor([0.0, 2.0, 0.3])  # forward at 2 m/s
    ang = torch.zeros(1, NB, 3)
    ang[0, 3] = torch.tensor([1.0, 0.0, 0.0])  # about world x = about heading -y
    obs = O.self_obs(pos, quat_to_matrix(quat), lin, ang)[0]
    sl = {p["name"]: slice(p["start"], p["stop"]) for p in O.obs_layout(0)["parts"]}
    assert obs[sl["self/root_height"]].item() == pytest.approx(0.9)
    body_pos = obs[sl["self/body_pos"]].reshape(23, 3)
    torch.testing.assert_close(body_pos[0], torch.tensor([1.0, 0.0, -0.4]))
    torch.testing.assert_close(body_pos[1], torch.zeros(3))  # body 2 sits at the root
    rot = obs[sl["self/body_rot"]].reshape(NB, 6)
    torch.testing.assert_close(rot[0], torch.tensor([1.0, 0, 0, 0, 0, 1]))  # heading = own yaw
    # 180 deg about world x, seen from a frame turned +90 deg about z: x -> -y... in heading
    # coordinates the world x axis is -y, so the body x axis (world x) reads (0, -1, 0) and its
    # z axis (world -z) reads (0, 0, -1)
    torch.testing.assert_close(rot[2], torch.tensor([0.0, -1, 0, 0, 0, -1]), atol=1e-6, rtol=0)
    vel = obs[sl["self/body_lin_vel"]].reshape(NB, 3)
    torch.testing.assert_close(vel[0], torch.tensor([2.0, 0.0, 0.3]), atol=1e-6, rtol=0)
    angv = obs[sl["self/body_ang_vel"]].reshape(NB, 3)
    torch.testing.assert_close(angv[3], torch.tensor([0.0, -1.0, 0.0]), atol=1e-6, rtol=0)


def test_target_obs_of_the_current_pose():
    """Targets equal to the current pose: zero body offsets, identity relative rotations."""
    pos, quat, lin, ang, *_ = random_scene(n=2, k=1)
    tt = torch.full((2, 1), 1 / 30)
    obs = obs_of(pos, quat, lin, ang, pos[:, None], quat[:, None], tt)
    self_part, tgt = obs[:, :358], obs[:, 358:]
    rel_root, rel_body = tgt[:, :72].reshape(2, NB, 3), tgt[:, 72:144]
    torch.testing.assert_close(rel_root[:, 1:].reshape(2, -1), self_part[:, 1:70])
    torch.testing.assert_close(rel_root[:, 0], torch.zeros(2, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(rel_body, torch.zeros_like(rel_body))
    torch.testing.assert_close(tgt[:, 144:288], self_part[:, 70:214])  # same rotations
    eye6 = torch.tensor([1.0, 0, 0, 0, 0, 1]).repeat(2, NB)
    torch.testing.assert_close(tgt[:, 288:432], eye6, atol=1e-5, rtol=0)
    torch.testing.assert_close(tgt[:, 432], tt[:, 0])


def yaw_matrix(angle: torch.Tensor) -> torch.Tensor:
    """(...,) -> (..., 3, 3) rotations about z."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(*c.shape, 3, 3)


def tan_norm(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> 6D: the x axis (column 0), then the z axis (column 2)."""
    return torch.cat([m[..., :, 0], m[..., :, 2]], -1)


def naive_obs(pos, quat, lin, ang, tpos, tquat, tt):
    """Straightforward per-formula version with rotation matrices, to check the fused kernel."""
    n, k = tpos.shape[:2]
    rotmat, tgt_rotmat = quat_to_matrix(quat), quat_to_matrix(tquat)
    h = yaw_matrix(-heading_angle(quat[:, 0]))  # (N, 3, 3): world -> heading frame

    def heading(v):  # (N, M, 3) world vectors in the heading frame
        return torch.einsum("nij,nmj->nmi", h, v).reshape(n, -1)

    root = pos[:, 0]
    parts = [
        root[:, 2:3],
        heading(pos[:, 1:] - root[:, None]),
        tan_norm(h[:, None] @ rotmat).reshape(n, -1),
        heading(lin),
        heading(ang),
    ]
    for f in range(k):
        parts += [
            heading(tpos[:, f] - root[:, None]),
            heading(tpos[:, f] - pos),
            tan_norm(h[:, None] @ tgt_rotmat[:, f]).reshape(n, -1),
            tan_norm(rotmat.transpose(-1, -2) @ tgt_rotmat[:, f]).reshape(n, -1),
            tt[:, f : f + 1],
        ]
    return torch.cat(parts, -1)


def test_fused_kernel_equals_the_formulas():
    scene = random_scene(n=4, k=3)
    torch.testing.assert_close(obs_of(*scene), naive_obs(*scene), atol=2e-5, rtol=1e-5)


def test_rotating_and_translating_the_scene_leaves_obs_unchanged():
    pos, quat, lin, ang, tpos, tquat, tt = random_scene(n=3, k=2, seed=3)
    ref = obs_of(pos, quat, lin, ang, tpos, tquat, tt)
    for angle, shift in ((0.7, (3.0, -2.0, 0.0)), (-2.5, (-10.0, 40.0, 0.0)), (math.pi, (0, 0, 0))):
        r = quat_to_matrix(yaw(angle))
        sh = torch.tensor(shift)
        moved = (
            pos @ r.T + sh,
            matrix_to_quat(r @ quat_to_matrix(quat)),
            lin @ r.T,
            ang @ r.T,
            tpos @ r.T + sh,
            matrix_to_quat(r @ quat_to_matrix(tquat)),
            tt,
        )
        torch.testing.assert_close(obs_of(*moved), ref, atol=5e-5, rtol=1e-4)
