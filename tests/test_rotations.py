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
IDENTITY = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=D)


def rand_quats(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return rot.quat_normalize(torch.randn(n, 4, generator=g, dtype=D))


def scipy_r(q) -> Rotation:
    return Rotation.from_quat(np.asarray(q, dtype=np.float64), scalar_first=True)


def wxyz(r: Rotation) -> torch.Tensor:
    return torch.as_tensor(r.as_quat(scalar_first=True))


def same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-12) -> None:
    dot = torch.abs(torch.sum(a * b, dim=-1))
    torch.testing.assert_close(dot, torch.ones_like(dot), atol=atol, rtol=0)


def rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# conventions


def test_matrix_matches_scipy():
    q = rand_quats(64)
    np.testing.assert_allclose(rot.quat_to_matrix(q).numpy(), scipy_r(q).as_matrix(), atol=1e-12)


def test_wxyz_order():
    """(0, 1, 0, 0) is 180 deg about x in wxyz; read as xyzw it would be 180 deg about y."""
    q = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    torch.testing.assert_close(rot.quat_to_matrix(q)[0], torch.diag(torch.tensor([1.0, -1, -1])))
    axes = rot.quat_to_tan_norm(q).reshape(-1)
    torch.testing.assert_close(axes, torch.tensor([1.0, 0, 0, 0, 0, -1]))


def test_axis_rotation_is_right_handed():
    """Rz(90 deg) turns x into y, Rx turns y into z, Ry turns z into x; batched over angles."""
    e = np.eye(3)
    np.testing.assert_allclose(rot.axis_rotation(2, np.pi / 2) @ e[0], e[1], atol=1e-15)
    np.testing.assert_allclose(rot.axis_rotation(0, np.pi / 2) @ e[1], e[2], atol=1e-15)
    np.testing.assert_allclose(rot.axis_rotation(1, np.pi / 2) @ e[2], e[0], atol=1e-15)
    angles = np.linspace(-3, 3, 7)
    for axis, name in enumerate("xyz"):
        m = rot.axis_rotation(axis, angles)
        assert m.shape == (7, 3, 3)
        np.testing.assert_allclose(
            m, Rotation.from_euler(name, angles[:, None]).as_matrix(), atol=1e-15
        )


def test_skew_is_the_cross_product_in_numpy_and_torch():
    rng = np.random.default_rng(0)
    u, v = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    k = rot.skew(u)
    assert isinstance(k, np.ndarray) and k.shape == (5, 3, 3)
    np.testing.assert_allclose((k @ v[..., None])[..., 0], np.cross(u, v), atol=1e-14)
    kt = rot.skew(torch.from_numpy(u))
    assert isinstance(kt, torch.Tensor)
    np.testing.assert_array_equal(kt.numpy(), k)


# --------------------------------------------------------------------------------------------
# conversions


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
    torch.testing.assert_close(rot.quat_angle_between(IDENTITY, q), angles, atol=1e-12, rtol=0)
    # the negated quaternion is the same rotation: same rotation vector
    torch.testing.assert_close(rot.quat_to_axis_angle(-q), rv, atol=1e-12, rtol=0)
    assert torch.all(torch.isfinite(rot.quat_from_axis_angle(torch.zeros(3, dtype=D))))


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-5, 2e-4, 0.5, 3.0])
def test_axis_angle_to_matrix_matches_scipy_and_the_quaternion_path(angle):
    axes = torch.nn.functional.normalize(torch.tensor([[1.0, 2, -3], [0, 0, 1]], dtype=D), dim=-1)
    rv = axes * angle
    m = rot.axis_angle_to_matrix(rv)
    np.testing.assert_allclose(m.numpy(), Rotation.from_rotvec(rv.numpy()).as_matrix(), atol=1e-14)
    quat_path = rot.quat_to_matrix(rot.quat_from_axis_angle(rv))
    torch.testing.assert_close(m, quat_path, atol=1e-14, rtol=0)


def test_euler_xyz_is_the_mujoco_hinge_chain():
    """Three hinges about local x, y, z (as every humanoid body) = euler_xyz_to_matrix."""
    xml = """<mujoco><worldbody><body name="b">
      <joint type="hinge" axis="1 0 0"/><joint type="hinge" axis="0 1 0"/>
      <joint type="hinge" axis="0 0 1"/><geom size="0.1"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    g = torch.Generator().manual_seed(9)
    angles = (torch.rand(50, 3, generator=g, dtype=D) * 2 - 1) * torch.tensor([3.1, 1.5, 3.1])
    m = rot.euler_xyz_to_matrix(angles)
    for i in range(50):
        data.qpos[:] = angles[i].numpy()
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(m[i].numpy(), data.xmat[1].reshape(3, 3), atol=1e-12)
    want = Rotation.from_euler("XYZ", angles.numpy()).as_matrix()  # intrinsic
    np.testing.assert_allclose(m.numpy(), want, atol=1e-12)
    back = rot.matrix_to_euler_xyz(m)
    torch.testing.assert_close(back, angles, atol=1e-10, rtol=0)
    # numpy in, numpy out, the same angles
    back_np = rot.matrix_to_euler_xyz(m.numpy())
    assert isinstance(back_np, np.ndarray)
    np.testing.assert_allclose(back_np, back.numpy(), atol=1e-14, rtol=0)


# --------------------------------------------------------------------------------------------
# angles and slerp


def test_angle_between_matches_scipy_is_sign_blind_and_precise():
    a, b = rand_quats(64, 1), rand_quats(64, 2)
    want = (scipy_r(a).inv() * scipy_r(b)).magnitude()
    np.testing.assert_allclose(rot.quat_angle_between(a, b).numpy(), want, atol=1e-12)
    torch.testing.assert_close(rot.quat_angle_between(a, -b), rot.quat_angle_between(a, b))
    np.testing.assert_allclose(rot.quat_angle_between(a.numpy(), b.numpy()), want, atol=1e-12)
    # wxyz: (0, 0, 0, 1) is 180 deg about z (it would be the identity read as xyzw)
    z180 = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=D)
    assert float(rot.quat_angle_between(IDENTITY, z180)) == pytest.approx(math.pi, abs=1e-12)
    tiny = rot.quat_from_axis_angle(torch.tensor([1e-7, 0.0, 0.0], dtype=D))
    assert float(rot.quat_angle_between(IDENTITY, tiny)) == pytest.approx(1e-7, rel=1e-8)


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
    assert torch.all(rot.quat_angle_between(q0, b) < 0.06)
    same = rot.quat_slerp(q0, q0.clone(), half)
    torch.testing.assert_close(same, q0)
    tiny = rot.quat_normalize(q0 + 1e-9)
    assert torch.all(torch.isfinite(rot.quat_slerp(q0, tiny, half)))


def test_precomputed_slerp_weights_give_the_slerp():
    """The motion library's path: phi and 1 / sinc(phi) computed once (numpy), weights later."""
    q0, q1 = rand_quats(32, 12), rand_quats(32, 13)
    q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)  # one hemisphere
    phi = rot.slerp_phi(q0.numpy(), q1.numpy())
    assert isinstance(phi, np.ndarray) and phi.shape == (32,) and phi.max() <= 0.5
    np.testing.assert_allclose(rot.slerp_phi(q0, q1).numpy(), phi, atol=1e-15, rtol=0)
    phi_t = torch.from_numpy(phi)[:, None]
    inv_sinc = torch.from_numpy(1.0 / np.sinc(phi))[:, None]
    for t in (0.0, 0.3, 1.0):
        tt = torch.full((32, 1), t, dtype=D)
        w0, w1 = rot.slerp_weights(phi_t, inv_sinc, tt)
        want = rot.quat_slerp(q0, q1, tt)
        torch.testing.assert_close(w0 * q0 + w1 * q1, want, atol=1e-14, rtol=0)
    # theta -> 0: the weights become the lerp weights, no 0 / 0
    w0, w1 = rot.slerp_weights(
        torch.zeros(1, dtype=D), torch.ones(1, dtype=D), torch.tensor(0.3, dtype=D)
    )
    assert (float(w0), float(w1)) == pytest.approx((0.7, 0.3), abs=1e-15)


# --------------------------------------------------------------------------------------------
# heading and 6D


def test_heading():
    yaw = np.array([0.0, 0.7, -2.5, 3.0])
    q = wxyz(Rotation.from_euler("z", yaw[:, None]))
    torch.testing.assert_close(rot.heading_angle(q), torch.from_numpy(yaw))
    np.testing.assert_allclose(rot.heading_angle(q.numpy()), yaw, atol=1e-15)
    # a tilted body keeps the heading of its x axis projected on the ground
    tilted = wxyz(Rotation.from_euler("z", yaw[:, None]) * Rotation.from_rotvec([0.0, -0.4, 0.0]))
    torch.testing.assert_close(rot.heading_angle(tilted), torch.from_numpy(yaw))


def test_heading_rotation_inv_undoes_the_heading_and_ignores_pitch_and_roll():
    yaw = np.array([0.4, -1.2, 2.9])
    pitch, roll = np.array([0.0, -0.7, 0.2]), np.array([0.5, 0.0, 0.3])
    r = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1))  # Rz(yaw) Ry Rx
    h = rot.heading_rotation_inv(torch.from_numpy(r.as_matrix()))
    assert h.shape == (3, 3, 3)
    want = np.stack([rz(-a) for a in yaw])
    np.testing.assert_allclose(h.numpy(), want, atol=1e-12)
    # the same as turning back by heading_angle
    q = wxyz(r)
    turn_back = np.stack([rz(-a) for a in rot.heading_angle(q).numpy()])
    np.testing.assert_allclose(h.numpy(), turn_back, atol=1e-12)
    # in the heading frame the body x axis has no sideways (y) component
    x_axis = (h @ torch.from_numpy(r.as_matrix()))[:, :, 0]
    np.testing.assert_allclose(x_axis[:, 1].numpy(), 0.0, atol=1e-12)
    assert torch.all(x_axis[:, 0] > 0)


def test_tan_norm():
    q = rand_quats(10, 10).reshape(2, 5, 4)
    m = rot.quat_to_matrix(q)
    tn = rot.quat_to_tan_norm(q)
    assert tn.shape == (2, 5, 2, 3)
    torch.testing.assert_close(tn[..., 0, :], m[..., :, 0])
    torch.testing.assert_close(tn[..., 1, :], m[..., :, 2])


# --------------------------------------------------------------------------------------------
# continuity along time


def test_continuous_quats_share_a_hemisphere_and_keep_the_rotations():
    g = torch.Generator().manual_seed(14)
    steps = rot.quat_from_axis_angle(0.3 * torch.randn(40, 3, 3, generator=g, dtype=D))
    q = torch.zeros(40, 3, 4, dtype=D)
    q[0] = rand_quats(3, 15)
    for t in range(1, 40):
        q[t] = rot.matrix_to_quat(rot.quat_to_matrix(steps[t]) @ rot.quat_to_matrix(q[t - 1]))
    signs = torch.where(torch.rand(40, 3, 1, generator=g) < 0.5, -1.0, 1.0).to(D)
    raw = (q * signs * 2.5).numpy()  # random signs, not unit
    out = rot.continuous_quats(raw)
    assert out.shape == (40, 3, 4)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-15)
    assert np.all(np.sum(out[1:] * out[:-1], axis=-1) > 0)
    same_rotation(torch.from_numpy(out), q)
    np.testing.assert_allclose(out[0], raw[0] / 2.5, atol=1e-15)  # frame 0 keeps its sign


def test_continuous_euler_through_gimbal_region():
    T = 60
    t = np.linspace(0, 1, T)
    angles = np.stack([0.2 * np.sin(6 * t), np.radians(170) * t, 0.3 * t], -1)  # b past 90 deg
    m = rot.euler_xyz_to_matrix(torch.tensor(angles)).numpy()
    out = rot.continuous_euler_xyz(rot.matrix_to_euler_xyz(m))
    np.testing.assert_allclose(rot.euler_xyz_to_matrix(torch.tensor(out)).numpy(), m, atol=1e-9)
    assert np.abs(np.diff(out, axis=0)).max() < np.radians(10)
    np.testing.assert_allclose(out, angles, atol=1e-6)  # the knee-like sweep comes back as is


def test_continuous_euler_unwraps_whole_turns_and_centres_each_track():
    """A hinge spinning 1.5 turns stays continuous, and each track is centred by whole turns."""
    T = 90
    spin = np.linspace(0.0, 3 * np.pi, T)
    far = 2 * np.pi + 0.3 + 0.1 * np.sin(np.linspace(0, 3, T))  # = 0.3 + ... modulo 2 pi
    zero = np.zeros(T)
    angles = np.stack([np.stack([spin, zero, zero], -1), np.stack([zero, zero, far], -1)], 1)
    m = rot.euler_xyz_to_matrix(torch.tensor(angles)).numpy()
    out = rot.continuous_euler_xyz(rot.matrix_to_euler_xyz(m))
    assert out.shape == (T, 2, 3)
    np.testing.assert_allclose(rot.euler_xyz_to_matrix(torch.tensor(out)).numpy(), m, atol=1e-9)
    assert np.abs(np.diff(out, axis=0)).max() < 0.2
    # the spin's mean, 1.5 pi, lies nearer 2 pi than 0: the track is shifted by one turn
    np.testing.assert_allclose(out[:, 0, 0], spin - 2 * np.pi, atol=1e-9)
    np.testing.assert_allclose(out[:, 1, 2], far - 2 * np.pi, atol=1e-9)
    # each joint as if alone
    for j in range(2):
        alone = rot.continuous_euler_xyz(rot.matrix_to_euler_xyz(m[:, j]))
        np.testing.assert_array_equal(alone, out[:, j])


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
    assert rot.quat_angle_between(q, s).dtype == torch.float32
    assert rot.quat_to_tan_norm(q).dtype == torch.float32
