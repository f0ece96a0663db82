"""AMASS npz import/export, on synthetic files written by the tests (no real AMASS data)."""

from __future__ import annotations

import io
import time
import tracemalloc
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.motion.amass import PELVIS_TEMPLATE, export_amass, import_amass

SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
SMPL_OFFSETS = np.array(
    [humanoid.BODIES[humanoid.BODY_INDEX[n]].offset_smpl for n in humanoid.SMPL_JOINT_NAMES]
)
STANDING = np.array([np.pi / 2, 0.0, 0.0])  # the usual AMASS root_orient of a standing subject
UPRIGHT_X = 2 * np.pi / 3 * np.ones(3) / np.sqrt(3)  # SMPL rest frame -> our body frame


def smpl_fk(poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Independent SMPL forward kinematics in the AMASS world: joint positions (T, 24, 3).

    Written from the SMPL definition (scipy rotations, SMPL frame offsets), not from our code:
    the root rotates about the template pelvis J0, then trans is added.
    """
    T = len(poses)
    aa = np.zeros((T, 24, 3))
    aa[:, :22] = poses[:, :66].reshape(T, 22, 3)
    glob = [None] * 24
    pos = np.zeros((T, 24, 3))
    for j in range(24):
        local = Rotation.from_rotvec(aa[:, j])
        p = SMPL_PARENTS[j]
        if p < 0:
            glob[j] = local
            pos[:, j] = trans + PELVIS_TEMPLATE
        else:
            glob[j] = glob[p] * local
            pos[:, j] = pos[:, p] + glob[p].apply(SMPL_OFFSETS[j])
    return pos


def smooth_poses(T: int, fps: float, seed: int = 0, amp: float = 0.4) -> tuple:
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / fps
    freq = rng.uniform(0.3, 1.0, 156)
    phase = rng.uniform(0, 2 * np.pi, 156)
    poses = amp * np.sin(2 * np.pi * freq * t + phase)
    poses[:, 66:] = rng.normal(size=(T, 90))  # fingers: must be ignored
    yaw = Rotation.from_euler("z", 0.6 * t)
    poses[:, :3] = (
        yaw * Rotation.from_rotvec(STANDING) * Rotation.from_rotvec(poses[:, :3] * 0.3)
    ).as_rotvec()
    trans = np.stack([0.8 * t[:, 0], 0.1 * np.sin(t[:, 0]), 0.9 + 0.02 * np.sin(3 * t[:, 0])], 1)
    return poses, trans


def write_smplh(path, poses, trans, fps, **extra):
    np.savez(path, poses=poses, trans=trans, mocap_framerate=np.array(fps), betas=np.zeros(16),
             gender=np.array("female"), **extra)  # fmt: skip
    return path


def mj_positions(clip) -> np.ndarray:
    """Clip body positions in SMPL joint order."""
    return clip.body_pos[:, list(humanoid.SMPL_TO_MJCF)]


def assert_matches_fk(clip, poses, trans, atol=1e-9):
    ref = smpl_fk(poses, trans)
    got = mj_positions(clip)
    # Horizontal placement is AMASS's own; only the vertical floor shift is ours (one constant).
    shift = got[..., 2] - ref[..., 2]
    np.testing.assert_allclose(shift, shift.flat[0], atol=atol)
    np.testing.assert_allclose(got[..., :2], ref[..., :2], atol=atol)


# --------------------------------------------------------------------------------------------
# frame convention


def test_standing_frame_is_upright_facing_minus_y(tmp_path):
    poses = np.zeros((3, 156))
    poses[:, :3] = STANDING
    clip = import_amass(write_smplh(tmp_path / "s.npz", poses, np.zeros((3, 3)), 30.0), "s")
    pos = clip.body_pos[0]
    b = humanoid.BODY_INDEX
    up = Rotation.from_quat(clip.qpos[0, 3:7], scalar_first=True)
    np.testing.assert_allclose(up.apply([0, 0, 1]), [0, 0, 1], atol=1e-12)  # upright
    np.testing.assert_allclose(up.apply([1, 0, 0]), [0, -1, 0], atol=1e-12)  # faces -y
    assert pos[b["Head"], 2] > pos[b["Pelvis"], 2] + 0.5 > pos[b["L_Ankle"], 2] + 1.0
    assert pos[b["L_Hand"], 0] > 0.7 and pos[b["R_Hand"], 0] < -0.7  # body left = world +x
    assert pos[b["L_Toe"], 1] < pos[b["L_Ankle"], 1] - 0.1  # toes point forward (-y)
    # zero pose: every hinge at rest and, with the T-pose on the floor, the pelvis at 0.9367 m
    np.testing.assert_allclose(clip.qpos[:, 7:], 0, atol=1e-12)
    np.testing.assert_allclose(pos[b["Pelvis"]], [*PELVIS_TEMPLATE[:2], 0.9367], atol=1e-4)
    assert_matches_fk(clip, poses, np.zeros((3, 3)))


def test_upright_root_orient_gives_identity_root_and_mujoco_tpose(tmp_path):
    poses = np.zeros((2, 156))
    poses[:, :3] = UPRIGHT_X
    trans = np.array([[1.0, 2.0, 0.5], [1.0, 2.0, 0.5]])
    clip = import_amass(write_smplh(tmp_path / "x.npz", poses, trans, 60.0), "x", fps=60)
    np.testing.assert_allclose(np.abs(clip.qpos[0, 3:7]), [1, 0, 0, 0], atol=1e-12)
    # identical to the MuJoCo model at qpos0 (the T-pose), up to translation
    model = humanoid.load_model()
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    tpose = data.xpos[1:] - data.xpos[1]
    np.testing.assert_allclose(clip.body_pos[0] - clip.body_pos[0, 0], tpose, atol=1e-12)
    np.testing.assert_allclose(clip.qpos[0, :2], trans[0, :2] + PELVIS_TEMPLATE[:2], atol=1e-12)


def test_zero_root_orient_lies_down_in_a_z_up_file_and_stands_in_a_y_up_one(tmp_path):
    path = write_smplh(tmp_path / "z.npz", np.zeros((2, 156)), np.zeros((2, 3)), 30)
    b = humanoid.BODY_INDEX
    clip = import_amass(path, "z", up="z")
    head_dir = clip.body_pos[0, b["Head"]] - clip.body_pos[0, b["Pelvis"]]
    assert head_dir[1] > 0.5 and abs(head_dir[2]) < 0.1  # SMPL up = world +y
    assert clip.meta["up_axis"] == {"source_up": "z", "how": "forced with --up"}
    # the same file read with auto detection: the body stands along source +y, so it is y-up
    clip = import_amass(path, "z")
    head_dir = clip.body_pos[0, b["Head"]] - clip.body_pos[0, b["Pelvis"]]
    assert head_dir[2] > 0.5 and abs(head_dir[1]) < 0.1
    assert clip.meta["up_axis"]["source_up"] == "y" and clip.meta["up_axis"]["how"] == "detected"


def test_random_poses_match_independent_smpl_fk(tmp_path):
    poses, trans = smooth_poses(40, 30.0, amp=0.8)
    clip = import_amass(write_smplh(tmp_path / "r.npz", poses, trans, 30.0), "r")
    assert clip.num_frames == 40
    assert_matches_fk(clip, poses, trans)
    np.testing.assert_allclose(clip.qpos[:, 7:][:, 3 * 17 : 3 * 18], 0)  # L_Hand hinges: zero
    np.testing.assert_allclose(clip.qpos[:, 7:][:, 3 * 22 :], 0)  # R_Hand hinges: zero
    assert clip.meta["amass_model"] == "smplh" and clip.meta["source_fps"] == 30.0


def test_smplx_keys(tmp_path):
    poses, trans = smooth_poses(20, 30.0, seed=3)
    path = tmp_path / "x.npz"
    np.savez(path, root_orient=poses[:, :3], pose_body=poses[:, 3:66], pose_hand=poses[:, 66:],
             trans=trans, mocap_frame_rate=np.array(30.0))  # fmt: skip
    clip = import_amass(path, "x")
    assert clip.meta["amass_model"] == "smplx"
    assert_matches_fk(clip, poses, trans)


# --------------------------------------------------------------------------------------------
# resampling and cropping


def test_integer_downsample_keeps_source_frames(tmp_path):
    poses, trans = smooth_poses(121, 120.0, seed=1)
    clip = import_amass(write_smplh(tmp_path / "d.npz", poses, trans, 120.0), "d", fps=30.0)
    assert clip.num_frames == 31 and clip.fps == 30.0
    assert_matches_fk(clip, poses[::4], trans[::4])


def test_resample_interpolates(tmp_path):
    T, src = 101, 100.0
    t = np.arange(T) / src
    poses = np.zeros((T, 156))
    poses[:, :3] = (
        Rotation.from_euler("z", 1.5 * t[:, None]) * Rotation.from_rotvec(STANDING)
    ).as_rotvec()
    poses[:, 3 * 4] = 0.9 * t  # L_Knee about SMPL x, linear in time
    trans = np.stack([t, -2 * t, np.zeros(T)], 1)
    clip = import_amass(write_smplh(tmp_path / "i.npz", poses, trans, src), "i", fps=30.0)
    assert clip.num_frames == 31
    times = np.arange(31) / 30.0
    np.testing.assert_allclose(clip.qpos[:, 0], times + PELVIS_TEMPLATE[0], atol=1e-12)
    np.testing.assert_allclose(clip.qpos[:, 1], -2 * times + PELVIS_TEMPLATE[1], atol=1e-12)
    yaw = Rotation.from_quat(clip.qpos[:, 3:7], scalar_first=True).as_euler("zyx")[:, 0]
    np.testing.assert_allclose(yaw, 1.5 * times - np.pi / 2, atol=1e-9)  # slerp: linear yaw
    knee = 7 + 3 * (humanoid.BODY_INDEX["L_Knee"] - 1)
    # SMPL x = our y: the knee's rotation vector lands on its y hinge
    np.testing.assert_allclose(clip.qpos[:, knee + 1], 0.9 * times, atol=1e-9)
    np.testing.assert_allclose(clip.qpos[:, [knee, knee + 2]], 0, atol=1e-9)


def test_crop(tmp_path):
    poses, trans = smooth_poses(241, 120.0, seed=2)
    path = write_smplh(tmp_path / "c.npz", poses, trans, 120.0)
    clip = import_amass(path, "c", fps=30.0, start_s=0.5, end_s=1.0)
    assert clip.num_frames == 16
    assert_matches_fk(clip, poses[60:121:4], trans[60:121:4])
    assert clip.meta["start_s"] == 0.5 and clip.meta["end_s"] == 1.0
    keep = import_amass(path, "k", fps=None)
    assert keep.fps == 120.0 and keep.num_frames == 241


def test_hinge_angles_stay_continuous(tmp_path):
    # An elbow spinning about its own axis past 180 deg: no 2 pi jump in the hinge track.
    T = 60
    poses = np.zeros((T, 156))
    poses[:, :3] = STANDING
    poses[:, 3 * 18] = np.linspace(0, 1.5 * np.pi, T)  # L_Elbow about SMPL x (the arm axis)
    clip = import_amass(write_smplh(tmp_path / "w.npz", poses, np.zeros((T, 3)), 30), "w")
    assert np.abs(np.diff(clip.qpos[:, 7:], axis=0)).max() < 0.2
    assert_matches_fk(clip, poses, np.zeros((T, 3)))


# --------------------------------------------------------------------------------------------
# export


def test_export_round_trip(tmp_path):
    poses, trans = smooth_poses(30, 30.0, seed=4, amp=0.6)
    clip = import_amass(write_smplh(tmp_path / "src.npz", poses, trans, 30.0), "rt")
    out = export_amass(clip, tmp_path / "out" / "rt_amass.npz")
    with np.load(out, allow_pickle=False) as z:
        assert z["poses"].shape == (30, 156) and z["trans"].shape == (30, 3)
        assert float(z["mocap_framerate"]) == 30.0
        np.testing.assert_array_equal(z["betas"], np.zeros(16))
        assert str(z["gender"]) == "neutral"
        np.testing.assert_array_equal(z["poses"][:, 66:], 0)
        exported = z["poses"].copy()
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["rt_amass.npz"]  # atomic
    again = import_amass(out, "rt")
    np.testing.assert_allclose(again.body_pos, clip.body_pos, atol=1e-5)
    np.testing.assert_allclose(again.qpos, clip.qpos, atol=1e-8)
    q0, q1 = again.body_quat, clip.body_quat
    np.testing.assert_allclose(np.abs(np.sum(q0 * q1, -1)), 1, atol=1e-9)
    # the exported pose is the same rotation as the source body pose (rotation vectors may
    # differ only by the 2 pi ambiguity, so compare rotations)
    a = Rotation.from_rotvec(exported[:, :66].reshape(-1, 3))
    b = Rotation.from_rotvec(poses[:, :66].reshape(-1, 3))
    assert (a.inv() * b).magnitude().max() < 1e-9


def test_export_of_a_qpos_clip(tmp_path):
    from polymimic.motion.clip import clip_from_qpos

    T = 20
    t = np.arange(T)[:, None] / 30.0
    qpos = np.zeros((T, humanoid.NQ))
    qpos[:, 0] = 0.5 * t[:, 0]
    qpos[:, 3:7] = Rotation.from_euler("zx", np.c_[0.7 * t, 0.1 + 0 * t]).as_quat(scalar_first=True)
    rng = np.random.default_rng(5)
    qpos[:, 7:] = 0.5 * np.sin(2 * np.pi * rng.uniform(0.5, 1, 69) * t + rng.uniform(0, 6, 69))
    clip = clip_from_qpos("q", qpos, 30.0)
    hands = [6 + 3 * humanoid.BODY_INDEX[h] - 2 + k for h in ("L_Hand", "R_Hand") for k in range(3)]
    assert np.abs(clip.qpos[:, hands]).max() > 0.3  # the hand hinges move, and survive export
    for fmt in ("amass", "amass-smplx"):
        again = import_amass(export_amass(clip, tmp_path / f"q_{fmt}.npz", fmt), "q")
        np.testing.assert_allclose(again.body_pos, clip.body_pos, atol=1e-5)
        np.testing.assert_allclose(again.qpos, clip.qpos, atol=1e-8)


# --------------------------------------------------------------------------------------------
# bad input


def _bad(tmp_path, name, **arrays):
    path = tmp_path / f"{name}.npz"
    np.savez(path, **arrays)
    return path


GOOD = dict(poses=np.zeros((5, 156)), trans=np.zeros((5, 3)), mocap_framerate=np.array(30.0))


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(poses=None), "missing pose keys"),
        (dict(trans=None), "missing key 'trans'"),
        (dict(mocap_framerate=None), "missing frame rate"),
        (dict(poses=np.zeros((5, 30))), "poses has shape"),
        (dict(poses=np.zeros(156)), "poses has shape"),
        (dict(trans=np.zeros((5, 2))), "trans has shape"),
        (dict(trans=np.zeros((4, 3))), "frames but trans has 4"),
        (dict(poses=np.zeros((1, 156)), trans=np.zeros((1, 3))), "at least 2 frames"),
        (dict(mocap_framerate=np.array(0.0)), "must be 1 to 1000 Hz, got 0"),
        (dict(mocap_framerate=np.array(-120.0)), "must be 1 to 1000 Hz"),
        (dict(mocap_framerate=np.array(1e-3)), "must be 1 to 1000 Hz, got 0.001"),
        (dict(mocap_framerate=np.array(1e-300)), "must be 1 to 1000 Hz"),
        (dict(mocap_framerate=np.array(1e5)), "must be 1 to 1000 Hz"),
        (dict(mocap_framerate=np.array(np.nan)), "must be 1 to 1000 Hz, got nan"),
        (dict(mocap_framerate=np.array([30.0, 60.0])), "must be one number"),
        (dict(mocap_framerate=np.array("fast")), "must be one number"),
        (dict(mocap_framerate=np.array(True)), "must be one number"),
        (dict(trans=np.full((5, 3), 1e6)), r"trans is 1e\+06 m from the origin .*more than 1 km"),
        (dict(trans=np.full((5, 3), -1e300)), "more than 1 km"),
        (dict(poses=np.full((5, 156), 1e300)), "is not a pose"),
        (dict(poses=np.zeros((5, 156), complex)), "dtype complex128"),
        (dict(poses=np.zeros((5, 156)).astype(str)), "dtype <U32"),
        (dict(poses=np.zeros((5, 156), bool)), "dtype bool"),
        (dict(poses=np.zeros((5, 156)).astype(object)), "pickles are never loaded"),
    ],
)
def test_bad_files_raise_user_error(tmp_path, change, words):
    arrays = {**GOOD, **change}
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = _bad(tmp_path, "bad", **arrays)
    with pytest.raises(UserError, match=words) as e:
        import_amass(path, "bad")
    assert str(e.value).startswith(str(path))


def test_nan_frames(tmp_path):
    poses = np.zeros((6, 156))
    poses[3, 10] = np.nan
    trans = np.zeros((6, 3))
    trans[4, 0] = np.inf
    path = _bad(tmp_path, "nan", poses=poses, trans=trans, mocap_framerate=np.array(30.0))
    with pytest.raises(UserError, match="2 frame.* NaN or inf, first at frame 3") as e:
        import_amass(path)
    assert str(e.value).startswith(str(path))
    # NaN in the ignored finger joints is not a problem
    poses = np.zeros((6, 156))
    poses[:, 100] = np.nan
    import_amass(_bad(tmp_path, "fingers", poses=poses, trans=np.zeros((6, 3)),
                      mocap_framerate=np.array(30.0)))  # fmt: skip


def test_smplx_shape_errors(tmp_path):
    path = _bad(tmp_path, "x", root_orient=np.zeros((5, 3)), pose_body=np.zeros((5, 60)),
                trans=np.zeros((5, 3)), mocap_frame_rate=np.array(30.0))  # fmt: skip
    with pytest.raises(UserError, match="pose_body has shape"):
        import_amass(path)


def test_unreadable_and_missing_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(UserError, match="not a readable npz") as e:
        import_amass(junk)
    assert str(e.value).startswith(str(junk))
    with pytest.raises(UserError, match="no such file"):
        import_amass(tmp_path / "missing.npz")
    single = tmp_path / "single.npy"
    np.save(single, np.zeros(3))
    with pytest.raises(UserError, match="not an npz archive"):
        import_amass(single)


def _damage(data: bytes, name: str) -> bytes:
    """A damaged copy of an uncompressed npz: cut, or one bit flipped in a member's header,
    in its .npy header or in its data."""
    first_data = 30 + len("poses.npy") + 128 + 64  # local header + name + .npy header, then data
    flip = {"zip_header": 1, "npy_header": 30 + len("poses.npy") + 20, "data": first_data}
    if name in flip:
        buf = bytearray(data)
        buf[flip[name]] ^= 0x10
        return bytes(buf)
    return {"half": data[: len(data) // 2], "tail": data[:-10], "head": data[:100]}[name]


@pytest.mark.parametrize("damage", ["half", "tail", "head", "zip_header", "npy_header", "data"])
def test_damaged_archive_gives_one_line(tmp_path, damage):
    good = write_smplh(tmp_path / "good.npz", *smooth_poses(10, 30.0), 30.0).read_bytes()
    path = tmp_path / "bad.npz"
    path.write_bytes(_damage(good, damage))
    with pytest.raises(UserError) as e:
        import_amass(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg


def _npy(shape: tuple, payload: bytes) -> bytes:
    """A .npy file whose header declares ``shape`` (float64) over ``payload``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + payload


@pytest.mark.parametrize("shape", [(10**12, 156), (10**9,), (2**62, 2**62), (-5, 156)])
def test_declared_sizes_are_checked_before_reading(tmp_path, shape):
    """A 16 KB file whose poses header claims up to 10^12 frames fails at once, allocating
    nothing of that size."""
    poses, trans = smooth_poses(12, 30.0)
    path = tmp_path / "liar.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("poses.npy", _npy(shape, poses.tobytes()))
        zf.writestr("trans.npy", _npy(trans.shape, trans.tobytes()))
        zf.writestr("mocap_framerate.npy", _npy((), np.float64(30).tobytes()))
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(UserError, match=r"poses' declares shape .* but the file holds 14976 bytes"):
        import_amass(path)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert seconds < 1.0 and peak < 2**20, (seconds, peak)


@pytest.mark.parametrize(
    "crop, words",
    [
        (dict(start_s=-0.1), "start_s must be >= 0"),
        (dict(end_s=5.0), "beyond the motion's end"),
        (dict(start_s=0.1, end_s=0.1), "empty crop"),
        (dict(start_s=0.1, end_s=0.11), "fewer than 2 frames"),
        (dict(fps=0.0), "output frame rate must be 1 to 1000 Hz"),
        (dict(fps=1e5), "output frame rate must be 1 to 1000 Hz"),
    ],
)
def test_bad_crop(tmp_path, crop, words):
    path = _bad(tmp_path, "crop", **GOOD)
    with pytest.raises(UserError, match=words) as e:
        import_amass(path, "crop", **crop)
    assert str(e.value).startswith(str(path))


# --------------------------------------------------------------------------------------------
# frame-rate keys, --fps-in, shape and licence fields, our hand pose key


def test_frame_rate_as_fps_or_given(tmp_path):
    poses, trans = smooth_poses(20, 60.0, seed=6)
    np.savez(tmp_path / "fps.npz", poses=poses, trans=trans, fps=np.array(60.0))
    assert import_amass(tmp_path / "fps.npz", fps=None).fps == 60.0
    np.savez(tmp_path / "none.npz", poses=poses, trans=trans)
    with pytest.raises(UserError, match="none.npz: missing frame rate key .*give --fps-in"):
        import_amass(tmp_path / "none.npz")
    clip = import_amass(tmp_path / "none.npz", fps=None, fps_in=60.0)
    assert clip.fps == 60.0 and clip.meta["source_fps"] == 60.0
    with pytest.raises(UserError, match="the file says 60 fps but --fps-in says 30"):
        import_amass(tmp_path / "fps.npz", fps_in=30.0)
    with pytest.raises(UserError, match="--fps-in: the source frame rate must be 1 to 1000 Hz"):
        import_amass(tmp_path / "none.npz", fps_in=-1.0)


def test_gender_betas_licence_and_hands_recorded(tmp_path):
    poses, trans = smooth_poses(10, 30.0, seed=7)
    path = write_smplh(tmp_path / "g.npz", poses, trans, 30.0, license=np.array(b"CC BY 4.0"))
    clip = import_amass(path)
    assert clip.meta["gender"] == "female" and clip.meta["betas"] == [0.0] * 16
    assert clip.meta["licence"] == "CC BY 4.0" and "not applied" in clip.meta["skeleton"]
    assert "trans + J0" in clip.meta["pelvis_convention"]
    hands = np.full((10, 6), 0.2)
    clip = import_amass(write_smplh(tmp_path / "h.npz", poses, trans, 30.0,
                                    pose_smpl_hands=hands))  # fmt: skip
    i = 7 + 3 * (humanoid.BODY_INDEX["L_Hand"] - 1)
    assert np.abs(clip.qpos[:, i : i + 3]).max() > 0.1  # read back onto the hand hinges
    bad = write_smplh(tmp_path / "b.npz", poses, trans, 30.0, pose_smpl_hands=np.zeros((9, 6)))
    with pytest.raises(UserError, match="b.npz: pose_smpl_hands has shape"):
        import_amass(bad)
    big = write_smplh(tmp_path / "big.npz", poses, trans, 30.0)
    with np.load(big) as z:
        arrays = dict(z, betas=np.zeros(100_000))  # larger than a small key may be: not read
    np.savez(big, **arrays)
    assert import_amass(big).meta["betas"] is None
