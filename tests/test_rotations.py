"""polymimic.rotations against scipy and MuJoCo (quaternions are wxyz throughout)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from polymimic import rotations as rot

D = torch.float64


def rand_quats(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return rot.quat_normalize(torch.randn(n, 4, generator=g, dtype=D))


def scipy_r(q: torch.Tensor) -> Rotation:
    return Rotation.from_quat(q.numpy(), scalar_first=True)


def same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-12) -> None:
    dot = torch.abs(torch.sum(a * b, dim=-1))
    torch.testing.assert_close(dot, torch.ones_like(dot), atol=atol, rtol=0)


def test_matrix_matches_scipy():
    q = rand_quats(64)
    np.testing.assert_allclose(rot.quat_to_matrix(q).numpy(), scipy_r(q).as_matrix(), atol=1e-12)


def test_mul_conj_rotate():
    a, b = rand_quats(32, 1), rand_quats(32, 2)
    want = (scipy_r(a) * scipy_r(b)).as_matrix()
    np.testing.assert_allclose(rot.quat_to_matrix(rot.quat_mul(a, b)).numpy(), want, atol=1e-12)
    ident = torch.tensor([1.0, 0, 0, 0], dtype=D)
    torch.testing.assert_close(rot.quat_mul(a, rot.quat_conj(a)), ident.expand(32, 4))
    v = torch.randn(32, 3, dtype=D)
    np.testing.assert_allclose(rot.quat_rotate(a, v).numpy(), scipy_r(a).apply(v), atol=1e-12)
    torch.testing.assert_close(rot.quat_rotate_inv(a, rot.quat_rotate(a, v)), v)
    # broadcasting: one quaternion, many vectors (e.g. per body)
    many = torch.randn(5, 24, 3, dtype=D)
    out = rot.quat_rotate(a[:5, None], many)
    assert out.shape == (5, 24, 3)
    torch.testing.assert_close(out[2, 7], rot.quat_rotate(a[2], many[2, 7]))


def test_matrix_to_quat_round_trip_batched_and_single():
    q = rand_quats(200, 3)
    back = rot.matrix_to_quat(rot.quat_to_matrix(q))
    assert back.shape == (200, 4)
    assert torch.all(back[:, 0] >= 0)
    same_rotation(back, q)
    one = rot.matrix_to_quat(rot.quat_to_matrix(q[7]))
    assert one.shape == (4,)
    same_rotation(one, q[7])
    nested = rot.matrix_to_quat(rot.quat_to_matrix(q.reshape(10, 20, 4)))
    assert nested.shape == (10, 20, 4)
    same_rotation(nested.reshape(200, 4), q)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.5, math.pi / 2, math.pi - 1e-6, math.pi])
def test_matrix_to_quat_every_branch(axis, angle):
    rv = np.asarray(axis, dtype=float) / np.linalg.norm(axis) * angle
    m = torch.as_tensor(Rotation.from_rotvec(rv).as_matrix())
    q = rot.matrix_to_quat(m)
    np.testing.assert_allclose(rot.quat_to_matrix(q).numpy(), m.numpy(), atol=1e-12)
    assert abs(float(q.norm()) - 1) < 1e-12


def test_axis_angle_round_trip():
    g = torch.Generator().manual_seed(4)
    axes = torch.nn.functional.normalize(torch.randn(300, 3, generator=g, dtype=D), dim=-1)
    angles = torch.cat([torch.rand(298, generator=g, dtype=D) * 3.1, torch.tensor([0.0, 1e-10])])
    rv = axes * angles[:, None]
    q = rot.quat_from_axis_angle(rv)
    want = Rotation.from_rotvec(rv.numpy()).as_quat(scalar_first=True)
    np.testing.assert_allclose(q.numpy(), want, atol=1e-12)
    torch.testing.assert_close(rot.quat_to_axis_angle(q), rv, atol=1e-12, rtol=0)
    torch.testing.assert_close(rot.quat_angle(q), angles, atol=1e-12, rtol=0)
    # the negated quaternion is the same rotation: same rotation vector
    torch.testing.assert_close(rot.quat_to_axis_angle(-q), rv, atol=1e-12, rtol=0)
    assert torch.all(torch.isfinite(rot.quat_from_axis_angle(torch.zeros(3, dtype=D))))


def test_slerp_endpoints_midpoint_and_constant_rate():
    q0, q1 = rand_quats(16, 5), rand_quats(16, 6)
    torch.testing.assert_close(rot.quat_slerp(q0, q1, torch.zeros(16, 1, dtype=D)), q0)
    same_rotation(rot.quat_slerp(q0, q1, torch.ones(16, 1, dtype=D)), q1)
    # along the arc: rel(t) = q0^-1 q(t) has angle t * angle(q0^-1 q1) about a fixed axis
    rel_total = scipy_r(q0).inv() * scipy_r(q1)
    for t in (0.25, 0.5, 0.8):
        qt = rot.quat_slerp(q0, q1, torch.full((16, 1), t, dtype=D))
        rel = scipy_r(q0).inv() * scipy_r(qt)
        np.testing.assert_allclose(rel.magnitude(), t * rel_total.magnitude(), atol=1e-12)
        cross = np.cross(rel.as_rotvec(), rel_total.as_rotvec())
        np.testing.assert_allclose(cross, 0, atol=1e-12)


def test_slerp_shortest_path_and_tiny_angles():
    q0 = rand_quats(8, 7)
    near = rot.quat_normalize(q0 + 0.05 * rand_quats(8, 8))
    half = torch.full((8, 1), 0.5, dtype=D)
    a = rot.quat_slerp(q0, near, half)
    b = rot.quat_slerp(q0, -near, half)  # same rotations, opposite hemisphere
    same_rotation(a, b)
    assert torch.all(rot.quat_angle(rot.quat_mul(rot.quat_conj(q0), b)) < 0.06)
    same = rot.quat_slerp(q0, q0.clone(), half)
    torch.testing.assert_close(same, q0)
    tiny = rot.quat_normalize(q0 + 1e-9)
    assert torch.all(torch.isfinite(rot.quat_slerp(q0, tiny, half)))


def test_euler_xyz_is_the_mujoco_hinge_chain():
    """Three hinges about local x, y, z (as every humanoid body) = quat_from_euler_xyz."""
    xml = """<mujoco><worldbody><body name="b">
      <joint type="hinge" axis="1 0 0"/><joint type="hinge" axis="0 1 0"/>
      <joint type="hinge" axis="0 0 1"/><geom size="0.1"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    g = torch.Generator().manual_seed(9)
    angles = (torch.rand(50, 3, generator=g, dtype=D) * 2 - 1) * torch.tensor([3.1, 1.5, 3.1])
    q = rot.quat_from_euler_xyz(angles)
    for i in range(50):
        data.qpos[:] = angles[i].numpy()
        mujoco.mj_kinematics(model, data)
        same_rotation(q[i], torch.as_tensor(data.xquat[1]))
    want = Rotation.from_euler("XYZ", angles.numpy()).as_quat(scalar_first=True)  # intrinsic
    same_rotation(q, torch.as_tensor(want))
    back = rot.matrix_to_euler_xyz(rot.quat_to_matrix(q))
    torch.testing.assert_close(back, angles, atol=1e-10, rtol=0)


def test_heading():
    yaw = torch.tensor([0.0, 0.7, -2.5, 3.0], dtype=D)
    q = rot.yaw_quat(yaw)
    torch.testing.assert_close(rot.heading_angle(q), yaw)
    # a tilted body keeps the heading of its x axis projected on the ground
    tilt = rot.quat_from_axis_angle(torch.tensor([0.0, -0.4, 0.0], dtype=D)).expand(4, 4)
    tilted = rot.quat_mul(q, tilt)
    torch.testing.assert_close(rot.heading_angle(tilted), yaw)
    canon = rot.quat_mul(rot.heading_quat_inv(tilted), tilted)
    torch.testing.assert_close(
        rot.heading_angle(canon), torch.zeros(4, dtype=D), atol=1e-12, rtol=0
    )


def test_tan_norm():
    q = rand_quats(10, 10)
    m = rot.quat_to_matrix(q)
    tn = rot.quat_to_tan_norm(q)
    assert tn.shape == (10, 6)
    torch.testing.assert_close(tn[:, :3], m[:, :, 0])
    torch.testing.assert_close(tn[:, 3:], m[:, :, 2])


def test_float32_works():
    q = rand_quats(100, 11).float()
    back = rot.matrix_to_quat(rot.quat_to_matrix(q))
    assert back.dtype == torch.float32
    same_rotation(back, q, atol=1e-5)
    rv = rot.quat_to_axis_angle(q)
    same_rotation(rot.quat_from_axis_angle(rv), q, atol=1e-5)
    s = rot.quat_slerp(q, q.roll(1, 0), torch.full((100, 1), 0.3))
    assert s.dtype == torch.float32
    torch.testing.assert_close(s.norm(dim=-1), torch.ones(100))
