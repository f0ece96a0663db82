"""AMASS npz (SMPL-H or SMPL-X body pose) <-> the one clip format on our SMPL humanoid.

Our humanoid *is* the SMPL neutral mean-shape skeleton, so no IK is needed: each SMPL joint
rotation becomes the rotation of the MJCF body of the same joint. Betas are ignored (the
skeleton is the fixed mean shape), as are the 30 SMPL-H finger joints; the two SMPL hand joints
(L_Hand, R_Hand) are set to zero.

Frames (pinned by tests/test_amass.py):

- AMASS's world is z-up and is used as our world unchanged: ``trans`` is not rotated.
- SMPL's body rest frame is x left, y up, z forward; our body frames (all parallel to the world
  in the T-pose) are that frame permuted, ``v_mj = P v_smpl`` with ``(x, y, z)_mj =
  (z, x, y)_smpl`` (``P`` = 120 deg about (1, 1, 1), quaternion wxyz (0.5, 0.5, 0.5, 0.5)).
- A global rotation ``G_smpl`` (body rest frame -> world) becomes ``G_mj = G_smpl P^T``; a local
  (parent-relative) rotation becomes ``L_mj = P L_smpl P^T``, i.e. its rotation vector is
  permuted like any vector. ``L_mj`` is then split into the body's x, y, z hinge angles
  (``L = Rx(a) Ry(b) Rz(c)``).
- So ``root_orient = 0`` lies the body down (SMPL up = world y). The common AMASS standing
  ``root_orient = (pi/2, 0, 0)`` stands it upright facing world -y; ``root_orient = 2pi/3 *
  (1, 1, 1)/sqrt(3)`` stands it upright facing +x with an identity root quaternion.
- SMPL poses its root about the template pelvis joint ``J0`` and then adds ``trans``, so the
  pelvis is at ``trans + J0`` (``J0`` = the neutral template pelvis location, unrotated, in
  world axes). Import uses that, export writes ``trans = pelvis - J0``; the clip is then put on
  the floor by :func:`polymimic.motion.clip.clip_from_qpos`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from polymimic import humanoid
from polymimic import rotations as rot
from polymimic.errors import UserError
from polymimic.motion.clip import MAX_FRAMES, MAX_POSITION_M, Clip, check_fps, clip_from_qpos
from polymimic.motion.npz import NpzArchive, one_line

# v_mj = P @ v_smpl: (x_mj, y_mj, z_mj) = (z_smpl, x_smpl, y_smpl).
from polymimic.utils import atomic_write

P_SMPL_TO_MJ = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# The neutral SMPL template pelvis joint J0 (the root "offset" of humanoid.BODIES).
PELVIS_TEMPLATE = np.array(humanoid.BODIES[0].offset_smpl, dtype=np.float64)

NUM_SMPL_BODY_JOINTS = 22  # root + 21 body joints; 22, 23 are the SMPL hands
SMPLH_POSE_DIM = 156
FRAME_RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")
MAX_ROTATION_RAD = 1000.0  # |axis-angle component|; recordings stay within a few turns
_NUMERIC = "iuf"  # dtype kinds accepted for poses, translations and frame rates

# For MJCF body b = 1..23, the index (0..22) of its SMPL joint among the non-root joints.
_MJ_HINGE_FROM_SMPL = np.array([humanoid.MJCF_TO_SMPL[b] - 1 for b in range(1, 24)])
# For SMPL joint j = 1..23, the index (0..22) of its MJCF body among the non-root bodies.
_SMPL_FROM_MJ_HINGE = np.array([humanoid.SMPL_TO_MJCF[j] - 1 for j in range(1, 24)])


def _fail(path, problem: str):
    raise UserError(f"{path}: {problem}")


def _read(path: Path):
    """-> (aa (T, 24, 3) SMPL order local rotation vectors, trans (T, 3), fps, model kind)."""
    with NpzArchive(path) as z:
        keys = set(z.keys)

        def get(key):
            return z.array(key, kinds=_NUMERIC)

        if "root_orient" in keys and "pose_body" in keys:
            kind = "smplx"
            root, body = get("root_orient"), get("pose_body")
            if root.ndim != 2 or root.shape[1] != 3:
                _fail(path, f"root_orient has shape {root.shape}, expected (T, 3)")
            if body.ndim != 2 or body.shape[1] != 63:
                _fail(path, f"pose_body has shape {body.shape}, expected (T, 63)")
            if len(root) != len(body):
                _fail(path, f"root_orient has {len(root)} frames but pose_body {len(body)}")
            pose = np.concatenate([root, body], axis=1)
            pose_key = "root_orient/pose_body"
        elif "poses" in keys:
            kind = "smplh"
            pose = get("poses")
            if pose.ndim != 2 or pose.shape[1] < 3 * NUM_SMPL_BODY_JOINTS:
                _fail(path, f"poses has shape {pose.shape}, expected (T, 156) axis-angle")
            pose_key = "poses"
        else:
            _fail(
                path,
                "missing pose keys: expected 'poses' (SMPL-H) or 'root_orient' + 'pose_body' "
                f"(SMPL-X); the file has {z.describe_keys()}",
            )
        if "trans" not in keys:
            _fail(path, f"missing key 'trans'; the file has {z.describe_keys()}")
        trans = get("trans")
        rate_key = next((k for k in FRAME_RATE_KEYS if k in keys), None)
        if rate_key is None:
            _fail(path, "missing frame rate key 'mocap_framerate' (or 'mocap_frame_rate')")
        rate = z.array(rate_key)
    if trans.ndim != 2 or trans.shape[1] != 3:
        _fail(path, f"trans has shape {trans.shape}, expected (T, 3)")
    if len(trans) != len(pose):
        _fail(path, f"{pose_key} has {len(pose)} frames but trans has {len(trans)}")
    if len(pose) < 2:
        _fail(path, f"needs at least 2 frames, got {len(pose)}")
    fps = _source_rate(path, rate_key, rate)
    pose = pose[:, : 3 * NUM_SMPL_BODY_JOINTS].astype(np.float64)
    trans = trans.astype(np.float64)
    bad = ~(np.isfinite(pose).all(axis=1) & np.isfinite(trans).all(axis=1))
    if bad.any():
        frames = np.flatnonzero(bad)
        _fail(path, f"{len(frames)} frame(s) hold NaN or inf, first at frame {frames[0]}")
    _check_ranges(path, pose, trans)
    aa = np.zeros((len(pose), 24, 3))
    aa[:, :NUM_SMPL_BODY_JOINTS] = pose.reshape(len(pose), NUM_SMPL_BODY_JOINTS, 3)
    return aa, trans, fps, kind


def _source_rate(path, key: str, rate: np.ndarray) -> float:
    """The file's frame rate: one real number in clip.py's [MIN_FPS, MAX_FPS] Hz."""
    if rate.size != 1 or rate.dtype.kind not in _NUMERIC:
        _fail(path, f"{key} must be one number, got {one_line(repr(rate), 60)}")
    return check_fps(float(rate.reshape(-1)[0]), str(path), key)


def _check_ranges(path, pose: np.ndarray, trans: np.ndarray) -> None:
    """Refuse translations beyond 1 km and rotation vectors no recording holds."""
    far = np.abs(trans).max(axis=1)
    if (far > MAX_POSITION_M).any():
        t = int(np.argmax(far))
        _fail(path, f"trans is {far[t]:.4g} m from the origin at frame {t} (more than 1 km)")
    angle = np.abs(pose).max(axis=1)
    if (angle > MAX_ROTATION_RAD).any():
        t = int(np.argmax(angle))
        _fail(path, f"a rotation of {angle[t]:.4g} rad at frame {t} is not a pose")


def _sample_times(path, num_frames: int, src_fps: float, fps: float, start_s, end_s):
    duration = (num_frames - 1) / src_fps
    start = 0.0 if start_s is None else float(start_s)
    end = duration if end_s is None else float(end_s)
    if not (np.isfinite(start) and np.isfinite(end)):
        _fail(path, f"crop times must be finite, got start_s={start_s}, end_s={end_s}")
    if start < 0:
        _fail(path, f"start_s must be >= 0, got {start}")
    if end > duration + 0.5 / src_fps:
        _fail(path, f"end_s={end} is beyond the motion's end at {duration:.4f} s")
    end = min(end, duration)
    if end <= start:
        _fail(path, f"empty crop: start_s={start} is not before end_s={end}")
    count = int(np.floor((end - start) * fps + 1e-6)) + 1
    if count < 2:
        _fail(path, f"crop {start}..{end} s holds fewer than 2 frames at {fps} fps")
    if count > MAX_FRAMES:
        _fail(path, f"{count} frames at {fps:g} fps is more than a clip holds ({MAX_FRAMES})")
    return start + np.arange(count) / fps


def _resample(aa: np.ndarray, trans: np.ndarray, src_fps: float, times: np.ndarray):
    """Slerp joint rotations, lerp translation at `times` (s) -> (quats (T', 24, 4), trans)."""
    q = rot.quat_from_axis_angle(torch.from_numpy(aa))
    u = times * src_fps
    i0 = np.clip(np.floor(u + 1e-6).astype(np.int64), 0, len(aa) - 2)
    w = np.clip(u - i0, 0.0, 1.0)
    w[w < 1e-9] = 0.0
    wt = torch.from_numpy(w)[:, None, None]
    q = rot.quat_slerp(q[i0], q[i0 + 1], wt)
    trans = trans[i0] + w[:, None] * (trans[i0 + 1] - trans[i0])
    return q, trans


def smpl_to_qpos(quats: torch.Tensor, trans: np.ndarray) -> np.ndarray:
    """SMPL local joint quaternions (T, 24, 4) wxyz, SMPL order + AMASS trans -> qpos (T, 76)."""
    P = torch.from_numpy(P_SMPL_TO_MJ)
    m = rot.quat_to_matrix(quats.to(torch.float64))
    root = m[:, 0] @ P.T  # G_mj = G_smpl P^T
    local = P @ m[:, 1:] @ P.T  # L_mj = P L_smpl P^T
    euler = rot.matrix_to_euler_xyz(local).numpy()[:, _MJ_HINGE_FROM_SMPL]
    hinges = rot.continuous_euler_xyz(euler)
    qpos = np.zeros((len(trans), humanoid.NQ))
    qpos[:, :3] = trans + PELVIS_TEMPLATE
    qpos[:, 3:7] = rot.matrix_to_quat(root).numpy()
    qpos[:, 7:] = hinges.reshape(len(trans), -1)
    return qpos


def qpos_to_smpl(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """qpos (T, 76) -> (SMPL axis-angle (T, 24, 3) in SMPL order, AMASS trans (T, 3))."""
    qpos = np.asarray(qpos, dtype=np.float64)
    P = torch.from_numpy(P_SMPL_TO_MJ)
    qp = torch.from_numpy(qpos)
    root = rot.quat_to_matrix(qp[:, 3:7]) @ P  # G_smpl = G_mj P
    hinges = qp[:, 7:].reshape(len(qpos), 23, 3)
    local = P.T @ rot.euler_xyz_to_matrix(hinges) @ P
    aa = torch.zeros(len(qpos), 24, 3, dtype=torch.float64)
    aa[:, 0] = rot.quat_to_axis_angle(rot.matrix_to_quat(root))
    aa[:, 1:] = rot.quat_to_axis_angle(rot.matrix_to_quat(local))[:, _SMPL_FROM_MJ_HINGE]
    return aa.numpy(), qpos[:, :3] - PELVIS_TEMPLATE


def import_amass(
    path: str | Path,
    name: str | None = None,
    fps: float | None = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
) -> Clip:
    """Read an AMASS SMPL-H or SMPL-X npz and return it as a clip on our humanoid.

    ``fps`` is the output frame rate (None keeps the source rate); ``start_s``/``end_s`` crop
    the source timeline (seconds). The clip is shifted so its lowest point touches the floor.
    """
    path = Path(path)
    aa, trans, src_fps, kind = _read(path)
    out_fps = check_fps(src_fps if fps is None else fps, str(path), "output frame rate")
    times = _sample_times(path, len(aa), src_fps, out_fps, start_s, end_s)
    quats, trans = _resample(aa, trans, src_fps, times)
    qpos = smpl_to_qpos(quats, trans)
    meta = {
        "importer": "amass",
        "amass_model": kind,
        "source_fps": src_fps,
        "start_s": float(times[0]),
        "end_s": float(times[-1]),
        "amass_frame": "z-up world unchanged; body frames G_mj = G_smpl P^T, P=(z,x,y)",
        "betas": "ignored (neutral mean-shape skeleton)",
    }
    return clip_from_qpos(name or path.stem, qpos, out_fps, source=str(path), meta=meta)


def export_amass(clip: Clip, path: str | Path) -> Path:
    """Write a clip as an AMASS-style SMPL-H npz (zero hands, neutral gender, zero betas).

    The humanoid's L_Hand/R_Hand hinges have no SMPL-H body-pose slot and are dropped.
    """
    path = Path(path)
    aa, trans = qpos_to_smpl(clip.qpos)
    poses = np.zeros((clip.num_frames, SMPLH_POSE_DIM))
    poses[:, : 3 * NUM_SMPL_BODY_JOINTS] = aa[:, :NUM_SMPL_BODY_JOINTS].reshape(clip.num_frames, -1)
    arrays = {
        "poses": poses,
        "trans": trans,
        "mocap_framerate": np.array(float(clip.fps)),
        "betas": np.zeros(16),
        "gender": np.array("neutral"),
    }

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path, write)
    return path
