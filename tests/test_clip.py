"""The clip format: file round trip, bad files, and agreement with MuJoCo's own kinematics."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from polymimic import humanoid
from polymimic.dataset import clips_dir
from polymimic.errors import UserError
from polymimic.motion.clip import (
    ARRAY_FIELDS,
    CONTACT_HEIGHT,
    Clip,
    ClipError,
    clip_from_qpos,
    finite_difference_qvel,
    forward_kinematics,
    load_clip,
    save_clip,
)

DATA_CLIPS = sorted(clips_dir().glob("*.npz")) if clips_dir().is_dir() else []


@pytest.fixture(scope="module")
def clip(model, synthetic_qpos):
    return clip_from_qpos("synthetic", synthetic_qpos(), 30.0, source="test", model=model)


def _clip_or_file(request, clip):
    """The synthetic clip, or one of the shipped clip files (skipped when none exist yet)."""
    path = request.param
    if path is None:
        return clip
    if path == "no-data-clips":
        pytest.skip(f"no clip files in {clips_dir()} yet")
    return load_clip(path)


CLIP_PARAMS = [None, *(DATA_CLIPS or ["no-data-clips"])]
CLIP_IDS = ["synthetic", *([p.stem for p in DATA_CLIPS] or ["data-clips"])]


@pytest.fixture(params=CLIP_PARAMS, ids=CLIP_IDS)
def any_clip(request, clip):
    return _clip_or_file(request, clip)


# --------------------------------------------------------------------------------------------
# files


def test_save_load_round_trip(clip, tmp_path):
    path = save_clip(clip, tmp_path / "sub" / "c.npz")
    back = load_clip(path)
    assert (back.name, back.fps, back.source) == (clip.name, clip.fps, clip.source)
    for name in ARRAY_FIELDS:
        a, b = getattr(clip, name), getattr(back, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert back.meta["quaternion_order"] == "wxyz"
    assert back.meta["body_names"] == list(humanoid.BODY_NAMES)
    assert back.meta["contact_rule"] == clip.meta["contact_rule"]
    assert back.num_frames == 40 and back.duration == pytest.approx(39 / 30)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["c.npz"]  # no temp files left


def _rewrite(src, dst, meta=None, drop=(), **arrays):
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files if k not in drop}
    if meta is not None:
        m = json.loads(str(data["meta_json"]))
        m.update(meta)
        data["meta_json"] = np.array(json.dumps(m))
    data.update(arrays)
    np.savez(dst, **data)
    return dst


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda s, d: d, "no such clip file"),
        (lambda s, d: (d.write_bytes(b"garbage"), d)[1], "not a polymimic clip file"),
        (lambda s, d: _rewrite(s, d, drop=("meta_json",)), "not a polymimic clip file"),
        (lambda s, d: _rewrite(s, d, drop=("body_pos",)), "not a polymimic clip file"),
        (lambda s, d: _rewrite(s, d, meta={"format_version": 99}), "format version 99"),
        (lambda s, d: _rewrite(s, d, meta={"body_names": ["x"]}), "another humanoid"),
        (lambda s, d: _rewrite(s, d, qvel=np.zeros((40, 74))), "qvel has shape"),
        (lambda s, d: _rewrite(s, d, body_pos=np.zeros((39, 24, 3))), "body_pos has shape"),
        (lambda s, d: _rewrite(s, d, meta={"fps": -1.0}), "frame rate must be 1 to 1000 Hz"),
        (
            lambda s, d: _rewrite(s, d, qpos=np.full((40, humanoid.NQ), np.nan)),
            "qpos holds NaN",
        ),
    ],
)
def test_bad_clip_files(clip, tmp_path, make, words):
    good = save_clip(clip, tmp_path / "good.npz")
    bad = make(good, tmp_path / "bad.npz")
    with pytest.raises(ClipError, match=words) as e:
        load_clip(bad)
    assert str(e.value).startswith(str(bad))
    assert isinstance(e.value, UserError)


def test_clip_from_qpos_rejects_bad_input(model, synthetic_qpos):
    qpos = synthetic_qpos(5)
    with pytest.raises(ClipError, match="qpos must be"):
        clip_from_qpos("x", qpos[:, :70], 30.0, model=model)
    with pytest.raises(ClipError, match="qpos must be"):
        clip_from_qpos("x", qpos[:1], 30.0, model=model)
    bad = qpos.copy()
    bad[2, 9] = np.nan
    with pytest.raises(ClipError, match="NaN"):
        clip_from_qpos("x", bad, 30.0, model=model)
    with pytest.raises(ClipError, match="frame rate"):
        clip_from_qpos("x", qpos, 0.0, model=model)


# --------------------------------------------------------------------------------------------
# the stored poses are MuJoCo's own kinematics


def test_qpos_reproduces_stored_body_poses(model, any_clip):
    data = mujoco.MjData(model)
    nb = humanoid.NUM_BODIES
    for t in range(any_clip.num_frames):
        data.qpos[:] = any_clip.qpos[t]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.xpos[1 : nb + 1], any_clip.body_pos[t], atol=1e-6, rtol=0)
        dots = np.abs(np.sum(data.xquat[1 : nb + 1] * any_clip.body_quat[t], axis=-1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)
        q = any_clip.body_quat[t]
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)


def test_stored_velocities_follow_the_velocity_rule(model, any_clip):
    """qvel is the central difference of qpos, body velocities are MuJoCo's at (qpos, qvel)."""
    np.testing.assert_allclose(
        any_clip.qvel, finite_difference_qvel(model, any_clip.qpos, any_clip.fps), atol=1e-9
    )
    _, _, lin, ang, _ = forward_kinematics(model, any_clip.qpos, any_clip.qvel)
    np.testing.assert_allclose(any_clip.body_lin_vel, lin, atol=1e-9)
    np.testing.assert_allclose(any_clip.body_ang_vel, ang, atol=1e-9)


def test_stored_velocities_match_finite_differences(clip):
    """The rule's velocities are world-frame body velocities: close to finite differences of
    the stored poses on a smooth motion (fast real takes at 30 fps differ by their jerk)."""
    pos, lin, dt = clip.body_pos, clip.body_lin_vel, clip.dt
    fd = (pos[2:] - pos[:-2]) / (2 * dt)  # central, interior frames
    err = np.linalg.norm(fd - lin[1:-1], axis=-1)
    speed = np.linalg.norm(fd, axis=-1)
    assert np.all(err <= 0.05 + 0.05 * speed), float(err.max())
    # angular velocity: world-frame rotation between the neighbouring frames
    r = Rotation.from_quat(clip.body_quat.reshape(-1, 4), scalar_first=True)
    r = r.as_matrix().reshape(*clip.body_quat.shape[:2], 3, 3)
    rel = np.einsum("tbij,tbkj->tbik", r[2:], r[:-2])  # R(t+1) R(t-1)^T
    fd_ang = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(fd.shape) / (2 * dt)
    err = np.linalg.norm(fd_ang - clip.body_ang_vel[1:-1], axis=-1)
    ang_speed = np.linalg.norm(fd_ang, axis=-1)
    assert np.all(err <= 0.1 + 0.05 * ang_speed), float(err.max())


def test_synthetic_velocities_converge(model, clip, synthetic_qpos):
    """For a smooth motion the two velocity rules differ only at second order in dt."""

    def worst(c):
        fd = (c.body_pos[2:] - c.body_pos[:-2]) / (2 * c.dt)
        return np.linalg.norm(fd - c.body_lin_vel[1:-1], axis=-1).max()

    fine = clip_from_qpos("fine", synthetic_qpos(T=157, fps=120.0), 120.0, model=model)
    assert worst(fine) < 0.02
    assert worst(clip) > 8 * worst(fine)  # 4x the rate -> about 16x smaller
    # and qvel is the central difference of the hinge angles
    dq = (clip.qpos[2:, 7:] - clip.qpos[:-2, 7:]) / (2 * clip.dt)
    np.testing.assert_allclose(clip.qvel[1:-1, 6:], dq, atol=1e-9)
    np.testing.assert_allclose(
        clip.qvel[1:-1, :3], (clip.qpos[2:, :3] - clip.qpos[:-2, :3]) / (2 * clip.dt), atol=1e-9
    )


def _lowest_point(model, qpos) -> float:
    """Lowest geometry z of one pose, from box corners and capsule end spheres (independent of
    humanoid.geom_lowest_z)."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    ids = np.array(humanoid.humanoid_geom_ids(model))
    c, size = data.geom_xpos[ids], model.geom_size[ids]
    rmat = data.geom_xmat[ids].reshape(-1, 3, 3)
    box = model.geom_type[ids] == mujoco.mjtGeom.mjGEOM_BOX
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T  # (8, 3)
    corners_z = c[box, None, 2] + np.einsum("kj,gj,gj->gk", signs, size[box], rmat[box, 2])
    axis_z = rmat[~box, 2, 2] * size[~box, 1]  # z of a capsule's half axis
    ends_z = c[~box, None, 2] + np.outer(axis_z, [-1, 1]) - size[~box, None, 0]
    return min(corners_z.min(initial=np.inf), ends_z.min(initial=np.inf))


def test_floor_placement_puts_lowest_point_at_zero(model, any_clip):
    lows = np.array([_lowest_point(model, q) for q in any_clip.qpos])
    assert lows.min() == pytest.approx(0.0, abs=1e-6)


def test_place_on_floor_moves_only_height(model, synthetic_qpos):
    qpos = synthetic_qpos(10)
    placed = clip_from_qpos("p", qpos, 30.0, model=model)
    raw = clip_from_qpos("r", qpos, 30.0, model=model, place_on_floor=False)
    np.testing.assert_allclose(raw.qpos, qpos, atol=1e-12)
    shift = placed.qpos[:, 2] - qpos[:, 2]
    np.testing.assert_allclose(shift, shift[0], atol=1e-12)
    np.testing.assert_allclose(
        placed.qpos[:, [0, 1, *range(3, 76)]], qpos[:, [0, 1, *range(3, 76)]]
    )
    np.testing.assert_allclose(placed.body_pos[..., 2] - raw.body_pos[..., 2], shift[0], atol=1e-9)


def test_foot_contacts_standing_and_flying(model):
    stand = np.zeros((5, humanoid.NQ))
    stand[:, 3] = 1.0
    still = clip_from_qpos("stand", stand, 30.0, model=model)
    toes = [humanoid.FOOT_BODIES.index(b) for b in ("L_Toe", "R_Toe")]
    assert still.foot_contacts[:, toes].all()
    assert np.abs(still.body_lin_vel).max() < 1e-12
    stand[:, 2] = 1.0 + 0.9367 + 2 * CONTACT_HEIGHT
    flying = clip_from_qpos("fly", stand, 30.0, model=model, place_on_floor=False)
    assert not flying.foot_contacts.any()


def test_clip_is_a_dataclass_with_derived_properties(clip):
    assert isinstance(clip, Clip)
    assert clip.dt == pytest.approx(1 / 30)
    assert clip.foot_contacts.dtype == bool
    # root quaternions are made continuous in time
    dots = np.sum(clip.qpos[1:, 3:7] * clip.qpos[:-1, 3:7], axis=-1)
    assert np.all(dots > 0)
