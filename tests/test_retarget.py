"""ACCAD -> SMPL retargeting: torch FK vs MuJoCo, Jacobians, Euler continuity, floor, a clip."""

import mujoco
import numpy as np
import pytest
import torch

from polymimic import humanoid
from polymimic.dataset import SHIPPED_DATA
from polymimic.motion import retarget as rt
from polymimic.motion.bvh import import_bvh, load_bvh_motion
from polymimic.motion.quality import check_clip, source_for
from polymimic.rotations import axis_angle_to_matrix, quat_to_matrix

WALK = SHIPPED_DATA / "raw" / "accad_female1" / "Female1_B03_Walk1.bvh"
LIE = SHIPPED_DATA / "raw" / "accad_female1" / "Female1_A08_CrouchToLie.bvh"


@pytest.fixture(scope="module")
def fk(model):
    return rt.TorchFK(model)


def _random_qpos(T, seed=0):
    rng = np.random.default_rng(seed)
    qpos = np.zeros((T, humanoid.NQ))
    qpos[:, :3] = rng.normal(size=(T, 3))
    q = rng.normal(size=(T, 4))
    qpos[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    qpos[:, 7:] = rng.uniform(-3.0, 3.0, size=(T, humanoid.NUM_DOF))
    return qpos


def test_torch_fk_matches_mujoco(model, fk):
    qpos = _random_qpos(8)
    q = torch.tensor(qpos)
    pos, rot = fk(q[:, :3], quat_to_matrix(q[:, 3:7]), q[:, 7:])
    low = fk.lowest_z(pos, rot).numpy()
    data = mujoco.MjData(model)
    nb = humanoid.NUM_BODIES
    gids = humanoid.humanoid_geom_ids(model)
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(pos[t].numpy(), data.xpos[1 : nb + 1], atol=1e-6)
        np.testing.assert_allclose(
            rot[t].numpy(), data.xmat[1 : nb + 1].reshape(nb, 3, 3), atol=1e-6
        )
        lowest = humanoid.geom_lowest_z(model, data.geom_xpos, data.geom_xmat, gids)
        np.testing.assert_allclose(low[t], lowest, atol=1e-6)


def _walk_problem(fk, frames: int):
    """The fit's problem on the first frames of the walk (float64, as fk computes)."""
    motion = load_bvh_motion(WALK, end_s=(frames - 1) / 30)
    scaled = rt.scale_source(motion, fk)
    root0, hinge0 = rt.rotation_copy(scaled.level_rot, motion.names)
    glob = rt._copied_rotations(scaled.level_rot, motion.names)
    return rt._Problem(scaled, hinge0, glob, fk, rt.FitWeights()), scaled, root0, hinge0


def test_analytic_gauss_newton_matches_finite_differences(fk):
    prob, scaled, root0, hinge0 = _walk_problem(fk, 5)
    gen = torch.Generator().manual_seed(0)
    v = torch.zeros(prob.T, rt.NV_FIT, dtype=torch.float64)
    v[:, :3] = torch.tensor(scaled.joint("Hips")) - 0.05  # some geometry below the floor
    v[:, 6:] = torch.tensor(hinge0) + 0.3 * torch.randn(prob.T, 69, generator=gen).double()
    v[0, 6] = 3.12  # a hinge past its limit margin
    R = torch.tensor(root0)
    _, H, g = prob.residuals(v, R, with_jacobian=True)

    def flat(dv):
        res = prob.residuals(v + dv, R @ axis_angle_to_matrix(dv[:, 3:6]))
        return torch.cat(list(res.values()), -1)

    r0 = flat(torch.zeros_like(v))
    J = torch.zeros(prob.T, r0.shape[1], rt.NV_FIT, dtype=torch.float64)
    for a in range(rt.NV_FIT):
        d = torch.zeros_like(v)
        d[:, a] = 1e-6
        J[:, :, a] = (flat(d) - flat(-d)) / 2e-6
    Hn = J.transpose(1, 2) @ J
    gn = (J.transpose(1, 2) @ r0[..., None])[..., 0]
    assert float((H - Hn).abs().max()) < 1e-6 * float(Hn.abs().max())
    assert float((g - gn).abs().max()) < 1e-6 * float(gn.abs().max())


def test_damped_system_solves_the_lm_system(fk):
    """The preconditioned CG (Eisenstat's form) converges to the dense solution of
    (blockdiag(H) + S + lam (diag(H) + diag(S))) x = -g, floor rows included."""
    prob, scaled, root0, hinge0 = _walk_problem(fk, 8)
    v = torch.zeros(prob.T, rt.NV_FIT, dtype=torch.float64)
    v[:, :3] = torch.tensor(scaled.joint("Hips")) - 0.05  # some geometry below the floor
    v[:, 6:] = torch.tensor(hinge0)
    lin = prob.linearize(v, torch.tensor(root0))
    H, g = prob.with_floor(lin, lin.low < 0)
    assert (lin.low < 0).any()
    lam, T, n = 1e-3, prob.T, rt.NV_FIT
    eye = torch.eye(T * n, dtype=torch.float64)
    A = torch.stack([prob.smooth_apply(e.view(T, n)).view(-1) for e in eye], 1)  # S
    sdiag = prob.smooth_diag()
    for t in range(T):
        damp = lam * (torch.diagonal(H[t]) + sdiag[t] + 1e-6)
        A[t * n : (t + 1) * n, t * n : (t + 1) * n] += H[t] + torch.diag(damp)
    expected = torch.linalg.solve(A, -g.reshape(-1)).view(T, n)
    system = rt._DampedSystem(prob, H.clone(), lam)
    x, products = system.solve(-g, None, rtol=1e-10, iterations=3000)
    assert float((x - expected).norm() / expected.norm()) < 1e-6
    assert products > 1


def test_float32_fk_agrees(model):
    qpos = torch.tensor(_random_qpos(4, seed=1))
    fk64 = rt.TorchFK(model)
    fk32 = fk64.astype(torch.float32)
    args = (qpos[:, :3], quat_to_matrix(qpos[:, 3:7]), qpos[:, 7:])
    pos64, rot64 = fk64(*args)
    pos32, rot32 = fk32(*(a.float() for a in args))
    assert pos32.dtype == torch.float32
    np.testing.assert_allclose(pos32.numpy(), pos64.numpy(), atol=2e-5)
    low32 = fk32.lowest_z(pos32, rot32).numpy()
    np.testing.assert_allclose(low32, fk64.lowest_z(pos64, rot64).numpy(), atol=2e-5)


def test_planted_mask():
    T, fps = 30, 30.0
    pts = np.zeros((T, 1, 3))
    pts[:, 0, 0] = np.where(np.arange(T) < 15, 0.0, (np.arange(T) - 15) * 0.05)  # then 1.5 m/s
    pts[:, 0, 2] = 0.1 + np.where(np.arange(T) < 15, 0.0, 0.03)
    mask = rt.planted_mask(pts, fps)[:, 0]
    assert mask[:14].all() and not mask[16:].any()


def test_fit_floor_recovers_slope():
    rng = np.random.default_rng(1)
    T, fps = 300, 30.0
    pts = np.zeros((T, 2, 3))
    for k in range(2):  # two feet stepping along +x, each planted half the time
        step = (np.arange(T) + 15 * k) // 30
        moving = ((np.arange(T) + 15 * k) % 30) >= 15
        x = 0.6 * step + np.where(moving, 0.6 * (((np.arange(T) + 15 * k) % 30) - 15) / 15, 0)
        pts[:, k, 0] = x
        pts[:, k, 1] = 0.2 * k
        pts[:, k, 2] = 0.1 + 0.008 * x + np.where(moving, 0.1, 0.0)
        pts[:, k, 2] += rng.normal(scale=0.002, size=T)
    gx, gy = rt.fit_floor(pts, fps)
    assert gx == pytest.approx(0.008, abs=1e-3) and abs(gy) < 5e-3
    lev = pts @ rt.level_rotation(gx, gy).T
    planted = rt.planted_mask(lev, fps)
    assert planted.sum() > 0.8 * planted.size / 2  # contacts found all along the walk


def test_source_scale_and_level_walk():
    motion = load_bvh_motion(WALK)
    assert rt.source_scale(motion) == pytest.approx(1.444 / 1.468, abs=1e-3)
    scaled = rt.scale_source(motion)
    assert 0.005 < np.hypot(*scaled.floor_slope) < 0.012  # ACCAD's tilted floor
    # after levelling, ankle contacts are found in the first and in the last third of the walk
    # (unlevelled, the stance heights rise by 5 cm over the 8 m and the last steps are missed)
    third = len(scaled.planted) // 3
    ankles = scaled.planted[:, [0, 2]]
    assert ankles[:third].any(axis=0).all() and ankles[-third:].any(axis=0).all()
    assert -0.06 < scaled.dz < -0.02


def test_retarget_walk_snippet_meets_goals(model):
    end_s = 19 / 30  # the first 20 frames
    clip = import_bvh(WALK, name="walk20", end_s=end_s)
    assert clip.num_frames == 20
    meta = clip.meta
    assert meta["source_file"] == WALK.name and meta["crop_s"] == [None, end_s]
    assert meta["source_fps"] == pytest.approx(30.0, abs=1e-3) and not meta["resampled"]
    assert meta["retarget"]["method"] == rt.METHOD
    assert meta["retarget"]["scale"] == pytest.approx(0.984, abs=1e-3)
    row = check_clip(clip, source_for(WALK, 30.0, None, end_s), model)
    assert row["ok"], row
    assert row["planted_frames"] > 20
    assert row["plant_height_cm"] < 0.5  # planted feet are on the floor, not above it


def test_retarget_lying_snippet_meets_goals(model):
    """Lying on the floor: the copied pose starts deep in the floor; the floor's active set
    lifts every body out (no penetration) while the keypoints stay on the source."""
    clip = import_bvh(LIE, name="lie", start_s=5.0)
    fit = clip.meta["retarget"]["fit"]
    assert fit["cost_start"]["floor"] > 100.0 and fit["cost_final"]["floor"] < 0.05
    assert fit["steps"] < rt.FitWeights().iterations  # stopped on the tolerance
    row = check_clip(clip, source_for(LIE, 30.0, 5.0, None), model)
    assert row["ok"], row
